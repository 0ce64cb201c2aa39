"""Self-tuning regulator: RLS on the compensated throttle + pole placement with integral action.

Indirect STR (Åström & Wittenmark, *Adaptive Control* 2nd ed., ch. 3, Algorithm 3.3; spec §5.3,
Figure 13).  After the static compensation (:mod:`.compensation`) the throttle is, at the
sampling instants, the ZOH image of K/(s·(J·s + K_fv)):

    A(q)·y = B(q)·u_fb,   A = q² + a1·q + a2,   B = b0·q + b1                           (1)

nominally a1 = −(1 + a), a2 = a, b0 = g·(h − τ(1 − a)), b1 = g·(τ(1 − a) − a·h), a = e^(−h/τ),
τ = J/K_fv, g = K/K_fv — the **safe start**: the estimate starts there, with a small covariance.

* **Estimation**: RLS (:mod:`.rls`) on the velocity form of (1) with the plant's integrator
  known from the physics (A = (q − 1)(q − a)) and a term for the friction the compensation
  misses (aging raises T_c):  Δy_k = a·Δy_{k−1} + b0·u_{k−1} + b1·u_{k−2} + d·sgn(Δy_{k−1}),
  θ = (a, b0/β, b1/β, d).  Regressors are scaled to O(1) (angles by 1°, u by β = nominal b0).
  **Dead zone on small excitation**: the update runs only while the plate slides toward the
  reference over the last three periods (there the friction compensation has the sign of the
  real friction, so (1) holds) and the regressor is large enough; forgetting λ < 1 only acts on
  updates, and the covariance trace is bounded.
* **Design**: A·R + B·S = A_c·A_o with R = (q − 1)·(q + r1) (integral action), S = s0·q² + s1·q
  + s2, T = t0·A_o, t0 = A_c(1)/B(1).  The four coefficients of this Diophantine equation are
  solved in closed form each period (elimination of the 4×4 Sylvester system below).  A_c has the
  ZOH images of the pair (ω_c, ``zeta``), ω_c = ``speed``·ω0 (ω0 of :class:`.tuning.PoleSpec`); A_o a double
  pole at ``observer``·ω_c.
* **Adaptive friction**: d·sgn(Δy) is the friction the static compensation misses (aging:
  T_c up 25 %); it is added back in the shape of eq. 11 (:meth:`STR.friction_correction`).
* **Saturation** (A&W, *Computer-Controlled Systems* §9.4): the law runs in observer form
  A_o·v = T·r − S·y + (A_o − R)·u with u the duty actually applied, so neither saturation nor the
  large-signal mode winds it up.
* **Large errors**: outside the linear band ±e_l the PTOS term of :mod:`.tuning` drives the plate
  (as in :class:`.PID`), since no linear law brakes a 70° step on time at |u| ≤ 100 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

from mpc_throttle.model.timing import CONTROL_PERIOD_S

from ..model.params import ThrottleParams
from ..model.sensors import ADS1115, conversion_age
from .base import U_MAX
from .compensation import PY, Compensation, compensation, friction_compensation
from .rls import RLSState, motion_threshold, rls_init, rls_update
from .tuning import (
    PoleSpec,
    bandwidth,
    braking_accel,
    linear_band,
    pid_pole_placement,
    ptos_proportional,
    zoh_plant,
)

__all__ = ["STR", "STRState", "STRError", "nominal_model", "read_model", "diophantine"]

_DEG = math.pi / 180.0
_BIAS = 0.1  # regressor of the constant term d (its scale only sets how fast d adapts)


class STRError(ValueError):
    """STR settings that cannot work."""


class STRState(NamedTuple):
    """Explicit STR state (a pytree).

    params; rls: estimate of (a, b0/β, b1/β, d) and its covariance; beta: input scale β =
    nominal b0; y1..y3: past angles [rad]; u1..u3: past applied feedback duty [%]; v1, v2: past
    observer-form outputs [%]; rp1, rp2: past references [rad]; yd: filtered velocity [rad/s].
    """

    params: ThrottleParams
    rls: RLSState
    beta: Any
    y1: Any
    y2: Any
    y3: Any
    u1: Any
    u2: Any
    u3: Any
    v1: Any
    v2: Any
    rp1: Any
    rp2: Any
    yd: Any


def nominal_model(p: ThrottleParams, h: float, xp: Any = PY) -> tuple[Any, Any, Any, Any]:
    """(a1, a2, b0, b1) of (1): the exact ZOH image of K/(s(Js + K_fv)) at period h [s], the
    transfer function of :func:`.tuning.zoh_plant` (b1 = φ12·γ2 − φ22·γ1)."""
    f12, a, g1, g2 = zoh_plant(p, h, xp)
    return -(1.0 + a), a, g1, f12 * g2 - a * g1


def read_model(p: ThrottleParams, h: float, tau: float, xp: Any = PY) -> tuple[Any, Any, Any]:
    """(b0τ, b1τ, b2τ): the input coefficients of the velocity form of (1) for a reading taken τ
    [s] before each control instant (0 ≤ τ < h; the ADS1115's conversion age),

        Δy_k = a·Δy_{k−1} + b0τ·u_{k−1} + b1τ·u_{k−2} + b2τ·u_{k−3},

    from y_k = θ(t_k − τ) = θ_{k−1} + φ12(h − τ)·ω_{k−1} + γ1(h − τ)·u_{k−1} on the ZOH plant
    (the modified z-transform, Åström & Wittenmark, *Computer-Controlled Systems* §2.6).  At
    τ = 0 it is (b0, b1, 0) of :func:`nominal_model`; b0τ + b1τ + b2τ = b0 + b1 for any τ."""
    f12, a, g1, g2 = zoh_plant(p, h, xp)
    if tau == 0.0:
        return g1, f12 * g2 - a * g1, 0.0 * g1
    m12, _, d1, _ = zoh_plant(p, h - tau, xp)
    return d1, g1 + m12 * g2 - d1 * (1.0 + a), f12 * g2 - a * g1 - m12 * g2 + d1 * a


def _pair(w: Any, zeta: float, h: float, xp: Any) -> tuple[Any, Any]:
    """(c1, c2) of q² + c1·q + c2 with the ZOH images of s² + 2ζω·s + ω²."""
    r = xp.exp(-zeta * w * h)
    if zeta < 1.0:
        c = xp.cos(w * h * math.sqrt(1.0 - zeta * zeta))
    else:
        c = xp.cosh(w * h * math.sqrt(zeta * zeta - 1.0))
    return -2.0 * r * c, r * r


def diophantine(a1, a2, b0, b1, c, xp: Any = PY) -> tuple[Any, Any, Any, Any]:
    """(r1, s0, s1, s2) solving A·(q − 1)·(q + r1) + B·S = q⁴ + c1·q³ + c2·q² + c3·q + c4.

    With A·(q − 1) = q³ + α1·q² + α2·q + α3 the coefficient equations are
        q³: α1 + r1 + b0·s0 = c1          q¹: α3 + α2·r1 + b0·s2 + b1·s1 = c3
        q²: α2 + α1·r1 + b0·s1 + b1·s0 = c2   q⁰: α3·r1 + b1·s2 = c4
    s0, s1, s2 are affine in r1 from the first, second and last; the third then gives r1.  The
    system is singular only when A·(q − 1) and B share a root (B has its zero at −b1/b0).
    """
    c1, c2, c3, c4 = c
    al1, al2, al3 = a1 - 1.0, a2 - a1, -a2
    b0 = _away_from_zero(b0, xp)
    b1 = _away_from_zero(b1, xp)
    sg0, tg0 = (c1 - al1) / b0, -1.0 / b0
    sg2, tg2 = c4 / b1, -al3 / b1
    sg1, tg1 = (c2 - al2 - b1 * sg0) / b0, (-al1 - b1 * tg0) / b0
    den = _away_from_zero(al2 + b0 * tg2 + b1 * tg1, xp)
    r1 = (c3 - al3 - b0 * sg2 - b1 * sg1) / den
    return r1, sg0 + tg0 * r1, sg1 + tg1 * r1, sg2 + tg2 * r1


def _away_from_zero(x: Any, xp: Any, eps: float = 1e-12) -> Any:
    return xp.where(xp.abs(x) < eps, xp.where(x < 0.0, -eps, eps), x)


@dataclass(frozen=True)
class STR:
    """Self-tuning regulator (indirect, pole placement with integral action).

    Attributes:
        dt: control period [s].
        poles: ω0 rule and damping of A_c (and the gains of the large-signal mode).
        speed: A_c at ``speed``·ω0 (dimensionless).  The default 2.25 puts ω_c·h at 0.45 (with the
            PID's cap ω0·h = 0.2), inside Åström & Wittenmark's ω·h ≈ 0.1–0.6, which holds for a
            design made in discrete time (the PID's continuous design stops at 0.2).
        zeta: damping of the pair of A_c (dimensionless).  0.8 rather than the PID's 1: the
            response to r is t0·B/A_c, with no controller zeros to hasten it (a PID's K_P·e and
            K_I·∫e add them), so critical damping would make the small steps slower than the PID's
            (9→11°: 24 against 14 ms); at 0.8 the overshoot of A_c alone is 1.5 %.
        observer: observer poles at ``observer``·ω_c (dimensionless, > 0).
        lam: forgetting factor λ (dimensionless, 0.9–1).
        p0: initial covariance of the scaled estimate (dimensionless: the safe start is trusted).
        trace_max: bound on the covariance trace (dimensionless).
        dy_min: smallest motion per period for an update [rad] (excitation dead zone).  Default:
            3σ of the change of two readings of the default sensor chain
            (:func:`.rls.motion_threshold`, ≈ 0.0126°); the former 0.002° lay below the reading's
            noise and let a stuck plate's noise through as motion.
        phi_min: smallest norm of the scaled regressor for an update (dimensionless).
        adapt: False freezes the estimate at the safe start (a fixed pole-placement RST): the RLS
            never updates, so its estimate and covariance stay bit for bit what :meth:`init`
            made (tests/test_adaptive_freeze.py); the fleet benchmark's "fixed" STR.
        comp: static compensation; ptos_alpha: margin of the large-signal braking curve.
        far_band: the large-signal mode acts beyond ``far_band``·e_l (dimensionless, ≥ 1).
        error_feedback: T = S (the law sees only r − y, like a PID) instead of T = t0·A_o.
        sample_age: age τ [s] of the angle sample at the control instant (0 ≤ τ < dt).  The
            reading lags the plate by τ, which spreads each input over three readings
            (:func:`read_model`); the RLS regresses (1) on the readings with that known spread
            taken out (from the parameters in use), so that it estimates the model the design is
            made for.  Without it, on the very throttle the law was built for, b0 fell 22 % and
            b1 rose 16 % in 20 s of WLTC (the lag learnt as a slower input).  Default: the mean
            conversion age of the ADS1115 in continuous mode at its data rate (1/860 s).
        name: label.
    """

    dt: float = CONTROL_PERIOD_S
    poles: PoleSpec = PoleSpec()
    observer: float = 2.0
    lam: float = 0.995
    p0: float = 0.1
    trace_max: float = 10.0
    dy_min: float = motion_threshold()
    phi_min: float = 0.05
    adapt: bool = True
    comp: Compensation = Compensation()
    ptos_alpha: float = 0.9
    far_band: float = 1.0
    speed: float = 2.25
    zeta: float = 0.8
    error_feedback: bool = False
    sample_age: float = conversion_age(ADS1115().rate_sps)[1]
    name: str = "STR"

    def __post_init__(self) -> None:
        if not (isinstance(self.dt, (int, float)) and 0 < self.dt < 0.1):
            raise STRError(f"dt must be a control period in (0, 0.1) s, got {self.dt!r}")
        if not (0.9 <= self.lam <= 1.0):
            raise STRError(f"lam (forgetting factor) must lie in [0.9, 1], got {self.lam!r}")
        for name in ("observer", "p0", "trace_max", "phi_min"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise STRError(f"{name} must be > 0, got {v!r}")
        if not (math.isfinite(self.dy_min) and 0 <= self.dy_min < 0.01):
            raise STRError(f"dy_min must be a small angle in rad (≥ 0, < 0.01), got {self.dy_min!r}")
        if not (math.isfinite(self.far_band) and self.far_band >= 1.0):
            raise STRError(f"far_band must be ≥ 1 (a multiple of the linear band), got {self.far_band!r}")
        if not (math.isfinite(self.speed) and 0 < self.speed * self.poles.max_omega_dt <= 1.0):
            raise STRError(
                f"speed·max_omega_dt = {self.speed * self.poles.max_omega_dt:.3g} must lie in (0, 1]: "
                "closed-loop poles faster than ω·h = 1 ask for more than the sampling can give"
            )
        if not (math.isfinite(self.zeta) and 0.3 <= self.zeta <= 2.0):
            raise STRError(f"zeta (damping of A_c) must lie in [0.3, 2], got {self.zeta!r}")
        if not (isinstance(self.sample_age, (int, float)) and 0.0 <= self.sample_age < self.dt):
            raise STRError(f"sample_age must be an age in [0, dt) s, got {self.sample_age!r} (dt = {self.dt!r})")
        if not (0 < self.ptos_alpha <= 1):
            raise STRError(f"ptos_alpha must be in (0, 1], got {self.ptos_alpha!r}")

    # ------------------------------------------------------------------ design
    def design_polynomial(self, p: ThrottleParams, xp: Any = PY) -> tuple[Any, tuple, tuple]:
        """(ω0, (c1..c4) of A_c·A_o, (o1, o2) of A_o)."""
        w0 = self.speed * bandwidth(p, self.dt, self.poles, xp)
        ac1, ac2 = _pair(w0, self.zeta, self.dt, xp)
        po = xp.exp(-self.observer * w0 * self.dt)
        o1, o2 = -2.0 * po, po * po
        c = (ac1 + o1, ac2 + ac1 * o1 + o2, ac1 * o2 + ac2 * o1, ac2 * o2)
        return w0, c, (o1, o2)

    def controller(self, state: STRState, xp: Any = PY) -> tuple[Any, ...]:
        """(r1, s0, s1, s2, t0, o1, o2) from the current estimate."""
        a, b0n, b1n, _ = state.rls.theta
        a1, a2 = -(1.0 + a), a
        b0, b1 = b0n * state.beta, b1n * state.beta
        w0, c, (o1, o2) = self.design_polynomial(state.params, xp)
        r1, s0, s1, s2 = diophantine(a1, a2, b0, b1, c, xp)
        # t0 = A_c(1)/B(1) with A_c(1) = (A_c·A_o)(1)/A_o(1)
        acao1 = 1.0 + c[0] + c[1] + c[2] + c[3]
        t0 = acao1 / ((1.0 + o1 + o2) * _away_from_zero(b0 + b1, xp))
        return r1, s0, s1, s2, t0, o1, o2

    def friction_correction(self, state: STRState, e: Any, xp: Any = PY) -> Any:
        """The estimated residual friction, added in the shape of eq. 11 [%].

        d·sgn(Δy) is what the compensation leaves against the motion; as an input it is
        u_d = d·0.1°/(b0 + b1) per period, projected onto ±T_c/K (at most doubling or cancelling
        the nominal friction compensation)."""
        p = state.params
        _, b0n, b1n, d = state.rls.theta
        ud = d * _BIAS * _DEG / (state.beta * (b0n + b1n))
        lim = p.T_c / p.K
        ud = xp.clip(ud, -lim, lim)
        fc = self.comp.friction
        full = fc.k_if * p.T_c / p.K
        shape = friction_compensation(p, e, fc, xp) / full if fc.enabled else xp.sign(e)
        return -ud * shape

    # ------------------------------------------------------------------ interface
    def init(self, params: ThrottleParams, y0: Any, r0: Any, xp: Any = None) -> STRState:
        """Safe start: the nominal model of ``params`` with covariance p0, signals at rest."""
        xp = _jnp() if xp is None else xp
        y0 = xp.asarray(y0, dtype=float)
        r0 = xp.asarray(r0, dtype=float)
        a1, a2, b0, b1 = nominal_model(params, self.dt, xp)
        zero = 0.0 * y0
        rls = rls_init((a2 + zero, 1.0 + zero, b1 / b0 + zero, zero), (self.p0,) * 4)
        return STRState(params, rls, b0 + zero, y0, y0, y0, zero, zero, zero, zero, zero, r0, r0, zero)

    def init_py(self, params: ThrottleParams, y0: float, r0: float) -> STRState:
        return self.init(params, y0, r0, xp=PY)

    def resume(self, state: STRState, y0: Any, r0: Any, xp: Any = None) -> STRState:
        """A new run's start at rest at y0 with reference r0 [rad] that keeps what ``state`` learnt:
        the parameters in use, the RLS estimate and covariance and its input scale β (signals reset
        as in :meth:`init`).  With ``adapt=False`` the estimate of a frozen law is the safe start."""
        fresh = self.init(state.params, y0, r0, xp)
        return fresh._replace(rls=state.rls, beta=state.beta)

    def step(self, state: STRState, r: Any, y: Any, xp: Any = None) -> tuple[STRState, Any]:
        xp = _jnp() if xp is None else xp
        s, p, h = state, state.params, self.dt
        e = r - y

        # --- estimation on the velocity form of (1), gated by the excitation dead zone
        dy0, dy1, dy2 = y - s.y1, s.y1 - s.y2, s.y2 - s.y3
        phi = (dy1 / _DEG, s.beta * s.u1 / _DEG, s.beta * s.u2 / _DEG, _BIAS * xp.sign(dy1))
        moving = xp.logical_and(
            xp.logical_and(xp.abs(dy0) > self.dy_min, xp.abs(dy2) > self.dy_min),
            xp.logical_and(dy0 * dy1 > 0.0, dy1 * dy2 > 0.0),
        )
        toward = e * dy0 > 0.0
        rich = sum(f * f for f in phi[:3]) > self.phi_min * self.phi_min
        active = xp.logical_and(xp.logical_and(moving, toward), rich) if self.adapt else False
        # the reading's known lag taken out of the target: what (1) leaves to the u_{k−3} term and
        # moves between b0 and b1 (from the parameters in use; exact when they are the plant's)
        _, _, b0, b1 = nominal_model(p, h, xp)
        b0t, b1t, b2t = read_model(p, h, self.sample_age, xp)
        lag = (b0t - b0) * s.u1 + (b1t - b1) * s.u2 + b2t * s.u3
        rls, _ = rls_update(s.rls, phi, (dy0 - lag) / _DEG, self.lam, self.trace_max, active, xp)
        a, b0n, b1n, d = rls.theta
        # projection onto a physically possible model: 0 ≤ a < 1, both input coefficients > 0
        a = xp.clip(a, 0.0, 0.9999)
        b0n = xp.clip(b0n, 0.1, 10.0)
        b1n = xp.clip(b1n, 0.05, 10.0)
        rls = RLSState((a, b0n, b1n, d), rls.P)
        s = s._replace(rls=rls)

        # --- pole placement and the observer-form law
        r1, s0, s1, s2, t0, o1, o2 = self.controller(s, xp)
        if self.error_feedback:  # T = S: u acts on the error only, as a PID does
            tr = s0 * r + s1 * s.rp1 + s2 * s.rp2
        else:  # T = t0·A_o: the response to r is t0·B/A_c, without the zeros of S
            tr = t0 * (r + o1 * s.rp1 + o2 * s.rp2)
        v = (-o1 * s.v1 - o2 * s.v2 + tr - (s0 * y + s1 * s.y1 + s2 * s.y2)
             + (o1 - r1 + 1.0) * s.u1 + (o2 + r1) * s.u2)

        # --- large-signal mode (PTOS) outside the linear band
        w0 = bandwidth(p, h, self.poles, xp)
        kp, _, kd = pid_pole_placement(p, w0, self.poles, 0.0, xp)
        acc = braking_accel(p, self.comp, self.ptos_alpha)
        tf = kd / (xp.maximum(kp, 1e-12) * 10.0)
        af = tf / (tf + h)
        yd = af * s.yd + (1.0 - af) * dy0 / h
        far = xp.abs(e) > self.far_band * linear_band(kp, kd, acc, xp)
        # inside the friction dead zone the plate sticks: hold the feedback instead of integrating
        # against it (the PID freezes its integrator there for the same reason, spec §5.2)
        v = xp.where(xp.abs(e) <= self.comp.friction.theta_d, s.u1, v)
        u_fb = xp.where(far, ptos_proportional(e, kp, kd, acc, xp) - kd * yd, v)

        uc = compensation(p, r, y, self.comp, xp) + self.friction_correction(s, e, xp)
        u = xp.clip(u_fb + uc, -U_MAX, U_MAX)
        ua = u - uc  # the feedback duty actually applied
        new = STRState(p, rls, s.beta, y, s.y1, s.y2, ua, s.u1, s.u2, v, s.v1, r, s.rp1, yd)
        return new, u

    def step_py(self, state: STRState, r: float, y: float) -> tuple[STRState, float]:
        return self.step(state, r, y, xp=PY)

    def set_params(self, state: STRState, params: ThrottleParams, xp: Any = None) -> STRState:
        """New parameters: compensation, ω0 and the large-signal gains follow; the estimate stays.
        The change of the compensation at the last (r, y) is moved into the feedback memory
        (u and v histories shifted by it), so the next u continues without a bump."""
        xp = _jnp() if xp is None else xp
        s = state
        d = compensation(s.params, s.rp1, s.y1, self.comp, xp) - compensation(params, s.rp1, s.y1, self.comp, xp)
        return s._replace(params=params, u1=s.u1 + d, u2=s.u2 + d, u3=s.u3 + d, v1=s.v1 + d, v2=s.v2 + d)

    def set_params_py(self, state: STRState, params: ThrottleParams) -> STRState:
        return self.set_params(state, params, xp=PY)


def _jnp() -> Any:
    from .._jax import jnp

    return jnp
