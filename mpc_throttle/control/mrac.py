"""Model-reference adaptive control: the MIT rule adapts PID gains toward a reference model.

Spec §5.3 (Figure 14); Åström & Wittenmark, *Adaptive Control* 2nd ed., §5.2 (MIT rule),
§5.3 (normalisation), §5.4 (Lyapunov rule), §6.9 (projection).

**Reference model** = the loop the throttle *should* have: the nominal pole-placement PID of
:mod:`.tuning` around the compensated nominal plant K/(s·(J·s + K_fv)) (spec eq. 5), designed in
continuous time (triple pole at −ω0) but run as it really runs — sampled at h with the PID's
derivative filter and forward-Euler integrator, the plant under ZOH (:func:`model_step`, exact).
When the real throttle differs (aging: K −5 %, friction +25 %, J +5 % …) the same gains give
another loop; the MIT rule moves them until the plant follows the model.

**Controller**: the :class:`.PID` of this package (compensation, PTOS for large errors,
anti-windup, bumpless gain changes) with gains (K_P, K_I, K_D) = (ρ_P·K_P°, ρ_I·K_I°, ρ_D·K_D°)
and friction compensation ρ_F·u_f (eq. 11; aging raises T_c, which no gain can stand in for).

**MIT rule** (gradient of ½e², e = y − y_m).  For a PID on this plant the output sensitivities
are the signals e = r − y, z = ∫e and ẏ filtered by H(s) = K·s/(J·s³ + (K_fv + K·K_D)·s² +
K·K_P·s + K·K_I) (evaluated at the nominal gains, A&W eq. 5.8–5.10):

    ∂y/∂K_P = H·e,   ∂y/∂K_I = H·z,   ∂y/∂K_D = −H·ẏ
    dρ_j/dt = −γ·ε·φ_j/(1 + φᵀφ),    ε = e/e_s,   φ_j = K_j°·(∂y/∂K_j)/e_s

(normalised; e_s is an angle scale), and for the friction ratio φ_F = H·u_f/e_s.
``rule="lyapunov"`` replaces the filtered sensitivities by the signals themselves (A&W §5.4),
which needs no filters.  After every step each gain ratio is **projected** onto [lo, hi] (default
[0.5, 1.5]) and ρ_F onto ``friction_bounds`` (default [0.5, 2]): no excitation pattern, or its
absence, can drive them out of that set.  The upper bound is a stability bound, not a
convenience: the nominal gains already use the loop's delay margin (:mod:`.tuning`, ω0·h ≤ 0.2
for the ZOH and the ADS1115 conversion age).

**When it adapts.**  The gradient is only valid where the model is: the adaptation waits while the
PID is in its large-signal (PTOS) or saturated mode, while the plate is stuck (|Δy| ≤ ``dy_min``
per period: stiction, spec eq. 7–8, holds the plate while the model moves on) and inside the ramp
of the friction compensation (|e| ≤ θ_d + θ_r); meanwhile the model is re-seeded on the plant
(angle, velocity from the last three samples, the PID's integrator and filter memory) and the
sensitivity filters restart from rest.  With a continuous-time model and without these gates
the MIT rule "learnt" sampling lag and stiction on a perfectly nominal throttle (10 s of random
steps on `new`: ρ_I at its bound of 1.5, ρ_D at 0.6 — and a slower loop); now ρ stays within 3 %
of 1 there (tests/test_mrac.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from mpc_throttle.model.timing import CONTROL_PERIOD_S

from ..model.params import ThrottleParams
from ..model.sensors import ADS1115, conversion_age
from .base import U_MAX
from .compensation import PY, Compensation, compensation, friction_compensation
from .pid import PID, PIDState
from .rls import motion_threshold, reading_noise_rms
from .tuning import PoleSpec, bandwidth, linear_band, zoh_plant

__all__ = ["MRAC", "MRACState", "MRACError", "mit_update", "model_derivative", "model_step", "discretise"]


class MRACError(ValueError):
    """MRAC settings that cannot work."""


class MRACState(NamedTuple):
    """pid: the inner PID state; rho: ratios (ρ_P, ρ_I, ρ_D, ρ_F) of the gains and the friction
    compensation; xm: reference model (θ_m, ω_m, I_m, ẏ_f,m, y_prev,m, y_m) of :func:`model_step`;
    sp, si, sd, sf: sensitivity-filter states (3 each) for e, z, ẏ, u_f; y2: the angle two samples
    back (for the re-seeding velocity); mats: the one-period maps
    (M_m, N_m, M_f, N_f) of model and filters, x⁺ = M·x + N·w (from :func:`discretise`);
    nom: the nominal gains (K_P°, K_I°, K_D°) of the parameters in use; u_fb: the duty the
    compensated plant got two periods back [%] (applied duty less the compensation)."""

    pid: PIDState
    rho: tuple
    xm: tuple
    sp: tuple
    si: tuple
    sd: tuple
    sf: tuple
    y2: Any
    mats: tuple
    nom: tuple
    u_fb: Any = 0.0

    @property
    def params(self) -> ThrottleParams:
        return self.pid.params


def mit_update(theta: tuple, e: Any, grad: tuple, gamma: tuple, h: float, normalised: bool = True,
               xp: Any = PY) -> tuple:
    """One Euler step of the MIT rule dθ_j/dt = −γ_j·e·φ_j (/(1 + φᵀφ) when normalised)."""
    n = 1.0 + sum(g * g for g in grad) if normalised else 1.0
    return tuple(t - h * gm * e * g / n for t, gm, g in zip(theta, gamma, grad))


def model_derivative(p: ThrottleParams, gains: tuple, x: tuple, r: Any) -> tuple:
    """d/dt of the *continuous* nominal loop (z, y, ẏ) for reference r — the design target of
    :mod:`.tuning` (triple pole at −ω0), kept for reference and tests; the reference model that
    the MIT rule follows is its sampled form :func:`model_step`."""
    kp, ki, kd = gains
    z, y, v = x
    acc = (-p.K_fv * v + p.K * (kp * (r - y) + ki * z - kd * v)) / p.J
    return (r - y, v, acc)


def model_step(p: ThrottleParams, gains: tuple, x: tuple, r: Any, h: float, derivative_n: float = 10.0,
               xp: Any = PY, sample_age: float = 0.0) -> tuple:
    """One period of the reference model: the nominal **sampled** loop, read as the sensor reads it.

    x = (θ, ω, I, ẏ_f, y_prev, y): the compensated nominal plant J·θ'' + K_fv·θ' = K·u under ZOH
    (exact, :func:`zoh_plant`) closed by the linear part of :class:`.PID` exactly as it runs —
    derivative on the measurement filtered with T_f = T_d/N, forward-Euler integrator in % — on
    the reading y = θ(t − τ) of a sensor whose sample is ``sample_age`` τ [s] old at the control
    instant (0 ≤ τ < h; the ADS1115's conversion age, :func:`mpc_throttle.model.sensors.conversion_age`):

        ẏ_f⁺ = a·ẏ_f + (1 − a)·(y − y_prev)/h,   u = K_P·(r − y) + I − K_D·ẏ_f⁺,
        I⁺ = I + K_I·h·(r − y),   (θ, ω)⁺ = ZOH_h(θ, ω, u),   y⁺ = θ(t + h − τ) = ZOH_{h−τ}(θ, ω, u)₁,
        y_prev⁺ = y.

    The continuous design it comes from (:func:`model_derivative`) is not what a 500 Hz loop
    does at ω0·h = 0.2: the sampled loop lags it by about one period, and the MIT rule, asked to
    remove that lag, drove K_I to its upper bound and K_D to its lower one on a perfectly nominal
    throttle (10 s of random steps on `new`: ρ = (0.63, 1.5, 0.60)).  The sensor's age is lag of
    the same kind (0.6 of a period at 500 Hz): without it in the model, the MIT rule on the very
    throttle the law was built for lowered ρ_P and ρ_D by 5 % and raised ρ_I by 5 % in 20 s of
    WLTC ramps.  Against this loop the only mismatch left is the throttle's.
    """
    kp, ki, kd = gains
    th, om, integ, ydf, yprev, y = x
    tf = kd / xp.maximum(kp, 1e-12) / derivative_n
    a = tf / (tf + h)
    yd = a * ydf + (1.0 - a) * (y - yprev) / h
    e = r - y
    u = kp * e + integ - kd * yd
    f12, f22, g1, g2 = zoh_plant(p, h, xp)
    th1 = th + f12 * om + g1 * u
    if sample_age == 0.0:
        y1 = th1
    else:
        m12, _, m1, _ = zoh_plant(p, h - sample_age, xp)
        y1 = th + m12 * om + m1 * u
    return (th1, f22 * om + g2 * u, integ + ki * h * e, yd, y, y1)


def _filter_derivative(p: ThrottleParams, gains: tuple, q: tuple, w: Any) -> tuple:
    """States (q, q', q'') of 1/(J s³ + (K_fv + K K_D) s² + K K_P s + K K_I), scaled by J."""
    kp, ki, kd = gains
    a2 = (p.K_fv + p.K * kd) / p.J
    a1 = p.K * kp / p.J
    a0 = p.K * ki / p.J
    return (q[1], q[2], w - a2 * q[2] - a1 * q[1] - a0 * q[0])


def discretise(p: ThrottleParams, gains: tuple, h: float, substeps: int = 3, derivative_n: float = 10.0,
               xp: Any = PY, sample_age: float = 0.0) -> tuple:
    """One-period linear maps (M_m, N_m, M_f, N_f) of the reference model (6 states,
    :func:`model_step`) and of the sensitivity filter (3 states, RK4 with ``substeps`` per
    period), x⁺ = M·x + N·w: the maps applied to the unit vectors, computed once per parameter
    set so that each control period costs matrix-vector products only.  ``xp``: the array
    namespace of the caller (jax.numpy when any parameter may be traced)."""
    zero = 0.0 * p.K

    def cols(run: Any, n: int) -> tuple:
        basis = [tuple(1.0 + zero if i == j else zero for i in range(n)) for j in range(n)]
        M = [run(b, zero) for b in basis]  # columns
        N = run(tuple(zero for _ in range(n)), 1.0 + zero)
        return tuple(tuple(M[j][i] for j in range(n)) for i in range(n)), N

    def run_filter(x: tuple, w: Any) -> tuple:
        for _ in range(substeps):
            x = _rk4(lambda xx: _filter_derivative(p, gains, xx, w), x, h / substeps)
        return x

    Mm, Nm = cols(lambda x, r: model_step(p, gains, x, r, h, derivative_n, xp, sample_age), 6)
    Mf, Nf = cols(run_filter, 3)
    return Mm, Nm, Mf, Nf


def _apply(M: tuple, N: tuple, x: tuple, w: Any) -> tuple:
    n = len(x)
    return tuple(sum(M[i][j] * x[j] for j in range(n)) + N[i] * w for i in range(n))


def _rk4(f: Any, x: tuple, h: float) -> tuple:
    k1 = f(x)
    k2 = f(tuple(a + 0.5 * h * b for a, b in zip(x, k1)))
    k3 = f(tuple(a + 0.5 * h * b for a, b in zip(x, k2)))
    k4 = f(tuple(a + h * b for a, b in zip(x, k3)))
    return tuple(a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4))


@dataclass(frozen=True)
class MRAC:
    """MIT-rule MRAC of the PID gains toward the nominal closed loop.

    Attributes:
        dt: control period [s].
        poles: the pole specification of the nominal PID (and so of the reference model).
        gamma: adaptation rate [1/s] of the gain ratios ρ.
        bounds: projection set (lo, hi) of every ratio ρ_j (dimensionless, lo ≤ 1 ≤ hi).
        rule: ``"mit"`` (model-filtered sensitivities) or ``"lyapunov"`` (the signals).
        e_scale: angle scale of the normalisation [rad].
        dy_min: least motion per period [rad] for the plate to count as sliding; while it does
            not, the adaptation waits and the model is re-seeded on the plant (as outside the
            linear mode).  Default: 3σ of the change of two readings of the default sensor chain
            (:func:`.rls.motion_threshold`, ≈ 0.0126°), so that the noise of a stuck plate does
            not count as motion.
        sample_age: age τ [s] of the angle sample at the control instant, 0 ≤ τ < dt, which the
            reference model reads as the sensor does (:func:`model_step`).  Default: the mean
            conversion age of the ADS1115 in continuous mode at its data rate (1/860 s).
        dead_zone: half-width g0 [rad] of the dead zone on the model error y − y_m: 3σ of the
            reading's noise (:func:`.rls.reading_noise_rms`, ≈ 0.009°), what noise alone makes.
        sigma: σ-modification rate [1/s]: ρ leaks toward 1 at this rate whether adapting or not
            (a 20 s time constant, the order of one urban trip segment: what the estimate misses
            is learnt within it, a bias the model cannot see does not build up over a drive).
        toward_only: adapt only while the plate moves toward the reference (e·Δy > 0), where the
            friction compensation k_if·T_c·sgn(e) (eq. 11) acts against the real friction
            T_c·sgn(ω) as the model assumes; moving away, both push the same way and the loop is
            not the model's.
        adapt: False freezes ρ = 1 (the nominal PID with the nominal friction compensation): ρ stays
            bit for bit at 1 whatever the plant (tests/test_adaptive_freeze.py); the fleet
            benchmark's "fixed" MRAC.
        adapt_friction: adapt ρ_F of the friction compensation too (False keeps ρ_F = 1).
        friction_bounds: projection set (lo, hi) of ρ_F (dimensionless, lo ≤ 1 ≤ hi).
        gamma_friction: adaptation rate of ρ_F [1/s] (None: ``gamma``).
        comp, ptos_alpha: as in :class:`.PID`.
        name: label.
    """

    dt: float = CONTROL_PERIOD_S
    poles: PoleSpec = PoleSpec()
    gamma: float = 5.0
    bounds: tuple[float, float] = (0.5, 1.5)
    rule: str = "mit"
    e_scale: float = math.radians(0.1)
    dy_min: float = motion_threshold()
    sample_age: float = conversion_age(ADS1115().rate_sps)[1]
    adapt_friction: bool = True
    gamma_friction: float | None = None
    friction_bounds: tuple[float, float] = (0.5, 2.0)
    adapt: bool = True
    toward_only: bool = True
    dead_zone: float = 3.0 * reading_noise_rms()
    sigma: float = 0.05
    comp: Compensation = Compensation()
    ptos_alpha: float = 0.9
    name: str = "MRAC"
    _pid: PID = field(init=False, repr=False, compare=False, hash=False, default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if not (isinstance(self.dt, (int, float)) and 0 < self.dt < 0.1):
            raise MRACError(f"dt must be a control period in (0, 0.1) s, got {self.dt!r}")
        if self.gamma_friction is not None and not (math.isfinite(self.gamma_friction) and self.gamma_friction >= 0):
            raise MRACError(f"gamma_friction must be ≥ 0 per second (or None), got {self.gamma_friction!r}")
        if not (math.isfinite(self.gamma) and self.gamma >= 0):
            raise MRACError(f"gamma must be ≥ 0 per second, got {self.gamma!r}")
        lo, hi = self.bounds
        if not (0 < lo <= 1 <= hi and math.isfinite(hi)):
            raise MRACError(f"bounds must be (lo, hi) with 0 < lo ≤ 1 ≤ hi, got {self.bounds!r}")
        flo, fhi = self.friction_bounds
        if not (0 <= flo <= 1 <= fhi and math.isfinite(fhi)):
            raise MRACError(f"friction_bounds must be (lo, hi) with 0 ≤ lo ≤ 1 ≤ hi, got {self.friction_bounds!r}")
        if not (math.isfinite(self.dy_min) and 0 <= self.dy_min < 0.01):
            raise MRACError(f"dy_min must be a small angle in rad (≥ 0, < 0.01), got {self.dy_min!r}")
        if self.rule not in ("mit", "lyapunov"):
            raise MRACError(f"rule must be 'mit' or 'lyapunov', got {self.rule!r}")
        if not (isinstance(self.sample_age, (int, float)) and 0.0 <= self.sample_age < self.dt):
            raise MRACError(f"sample_age must be an age in [0, dt) s, got {self.sample_age!r} (dt = {self.dt!r})")
        if not (math.isfinite(self.dead_zone) and self.dead_zone >= 0):
            raise MRACError(f"dead_zone must be ≥ 0 rad, got {self.dead_zone!r}")
        if not (math.isfinite(self.sigma) and 0 <= self.sigma * self.dt < 1):
            raise MRACError(f"sigma must be ≥ 0 per second and sigma·dt < 1, got {self.sigma!r}")
        if not (math.isfinite(self.e_scale) and self.e_scale > 0):
            raise MRACError(f"e_scale must be > 0 rad, got {self.e_scale!r}")
        pid = PID(dt=self.dt, poles=self.poles, comp=self.comp, ptos_alpha=self.ptos_alpha, schedule=False,
                  name=self.name)
        object.__setattr__(self, "_pid", pid)

    def nominal(self, p: ThrottleParams, xp: Any = PY) -> tuple[Any, Any, Any]:
        """(K_P°, K_I°, K_D°): the nominal PID gains, which make the loop equal the model."""
        return self._pid.gains(p, xp)[2]

    def _discretise(self, params: ThrottleParams, nom: tuple, xp: Any) -> tuple:
        return discretise(params, nom, self.dt, derivative_n=self._pid.derivative_n, xp=xp,
                          sample_age=self.sample_age)

    def _plate_now(self, p: ThrottleParams, y: Any, y1: Any, u1: Any, u2: Any, xp: Any) -> tuple[Any, Any]:
        """(θ, ω) at this instant on the compensated nominal plant, from the readings y (now) and
        y1 (a period back), each τ = ``sample_age`` old, and the duties u1 (last period) and u2
        (the one before) it got: over [t − h − τ, t − τ] it ran τ on u2, then h − τ on u1."""
        h, tau = self.dt, self.sample_age
        f12, _, _, _ = zoh_plant(p, h, xp)
        b12, b22, c1, c2 = zoh_plant(p, h - tau, xp)
        if tau == 0.0:
            a12, a22, d1, d2 = 0.0, 1.0, 0.0, 0.0
        else:
            a12, a22, d1, d2 = zoh_plant(p, tau, xp)
        # y = y1 + a12·ω_a + d1·u2 + b12·(a22·ω_a + d2·u2) + c1·u1, and a12 + b12·a22 = φ12(h)
        w_a = (y - y1 - d1 * u2 - b12 * d2 * u2 - c1 * u1) / f12
        w_s = b22 * (a22 * w_a + d2 * u2) + c2 * u1  # at the reading y
        return y + a12 * w_s + d1 * u1, a22 * w_s + d2 * u1

    # ------------------------------------------------------------------ interface
    def init(self, params: ThrottleParams, y0: Any, r0: Any, xp: Any = None) -> MRACState:
        xp = _jnp() if xp is None else xp
        pid = self._pid.init(params, y0, r0, xp=xp)
        zero = pid.integ
        one = 1.0 + zero
        z3 = (zero, zero, zero)
        nom = self.nominal(params, xp)
        mats = self._discretise(params, nom, xp)
        xm = (pid.y_prev, zero, pid.integ, zero, pid.y_prev, pid.y_prev)
        return MRACState(pid, (one, one, one, one), xm, z3, z3, z3, z3, pid.y_prev, mats, nom, zero)

    def init_py(self, params: ThrottleParams, y0: float, r0: float) -> MRACState:
        return self.init(params, y0, r0, xp=PY)

    def resume(self, state: MRACState, y0: Any, r0: Any, xp: Any = None) -> MRACState:
        """A new run's start at rest at y0 with reference r0 [rad] that keeps what ``state`` learnt:
        the parameters in use and the ratios ρ (model, filters and PID memory reset as in :meth:`init`)."""
        return self.init(state.params, y0, r0, xp)._replace(rho=state.rho)

    def step(self, state: MRACState, r: Any, y: Any, xp: Any = None) -> tuple[MRACState, Any]:
        xp = _jnp() if xp is None else xp
        s, h = state, self.dt
        p = s.pid.params
        nom = s.nom
        kp0, ki0, kd0 = nom
        e = r - y
        fc = self.comp.friction

        # --- adaptation (uses the sensitivities and model propagated up to this sample)
        linear = xp.logical_and(xp.abs(e) <= linear_band(kp0, kd0, self._pid.braking_accel(p), xp),
                                xp.abs(s.pid.u_prev) < U_MAX)
        # the linear model holds only while the plate slides: stuck (stiction, spec eq. 7–8) it
        # waits for the integrator while the model moves on, and adapting to that gap would only
        # teach the gains the friction (on `new`, ρ_I went to its upper bound within 1 s)
        linear = xp.logical_and(linear, xp.abs(y - s.pid.y_prev) > self.dy_min)
        # ... and while the PID's last step integrated as the model does (I⁺ = I + K_I·h·e): not
        # frozen in the friction dead zone, not held at its cap (spec §5.4).  At the cap the loop
        # is slower than the model, and the gradient "learnt" that lag as a gain error: on the
        # very throttle the law was built for, 20 s of WLTC ramps sent ρ_I up 19 % and ρ_D down
        # 29 %, in the linear range above limp-home, friction, noise and delay all removed.
        e_prev = s.pid.r_prev - s.pid.y_prev
        i_max = self._pid.integral_limit(p)
        linear = xp.logical_and(linear, xp.logical_and(xp.abs(e_prev) > fc.theta_d, xp.abs(s.pid.integ) < i_max))
        # ... and outside the ramp of the friction compensation (|e| ≤ θ_d + θ_r), where the plant
        # behind it is not the linear one of the model either
        live = xp.logical_and(linear, xp.abs(e) > fc.theta_d + fc.theta_r)
        if self.toward_only:
            live = xp.logical_and(live, e * (y - s.pid.y_prev) > 0.0)
        eps = (y - s.xm[5]) / self.e_scale  # the reading against the model's reading
        uf0 = friction_compensation(p, e, self.comp.friction, xp)  # nominal eq. 11 term [%]
        if self.rule == "mit":
            # H·e, H·z, −H·ẏ, H·u_f  (H = K·s/den: the q' state)
            sens = (s.sp[1], s.si[1], -s.sd[1], s.sf[1])
            grad = tuple(g * nj * p.K / p.J / self.e_scale for g, nj in zip(sens, nom + (1.0,)))
        else:  # the signals themselves, scaled like H at ω0: (K/J)/ω0²
            z = s.pid.integ / xp.maximum(ki0 * s.rho[1], 1e-12)
            w0 = bandwidth(p, h, self.poles, xp)
            c = p.K / p.J / (w0 * w0 * self.e_scale)
            grad = (c * kp0 * e, c * ki0 * z, -c * kd0 * s.pid.yd, c * uf0)
        if not self.adapt_friction:
            grad = grad[:3] + (0.0 * grad[3],)
        rho = s.rho
        if self.adapt:
            gf = self.gamma if self.gamma_friction is None else self.gamma_friction
            # dead zone on the model error (Ioannou & Sun, *Robust Adaptive Control*, §8.5.4): an
            # error the reading's noise can make alone teaches nothing; beyond it the error counts
            # by what exceeds it (continuous in ε)
            g0 = self.dead_zone / self.e_scale
            eps_dz = xp.where(xp.abs(eps) > g0, eps - g0 * xp.sign(eps), 0.0 * eps)
            upd = mit_update(rho, eps_dz, grad, (self.gamma,) * 3 + (gf,), h, True, xp)
            rho = tuple(xp.where(live, un, ro) for un, ro in zip(upd, rho))
            # σ-modification toward the nominal ρ = 1 (ibid. §8.5.2, leakage to a prior θ₀): the
            # nominal gains already follow the estimator's parameters (set_params), so ρ only
            # carries what they miss, and without leakage a bias the gradient cannot see through
            # (friction, limp-home residuals the model does not have) integrates over a drive
            rho = tuple(ro - h * self.sigma * (ro - 1.0) for ro in rho)
        lo, hi = self.bounds
        flo, fhi = self.friction_bounds
        rho = tuple(xp.clip(v, lo, hi) for v in rho[:3]) + (xp.clip(rho[3], flo, fhi),)

        # --- the PID with the adapted gains (its bumpless transfer absorbs the gain change) and
        # the adapted friction compensation ρ_F·u_f (the correction rides inside its saturation)
        g = (rho[0] * kp0, rho[1] * ki0, rho[2] * kd0)
        pid, u = self._pid.step_with(s.pid._replace(gains=(g, g, g)), r, y, (rho[3] - 1.0) * uf0, xp=xp)

        # --- advance the model (re-seeded outside the linear mode with the state this PID step
        # started from: angle, velocity estimate, integrator, filter memory) and the filters
        z_now = pid.integ / xp.maximum(g[1], 1e-12)
        # the re-seeding state: the plate at this instant from the last two readings and the
        # duties the compensated plant was given since (the model's own ZOH maps; the reading is
        # τ old, so the plate moved on under the last duty — at the 10⁴ rad/s² of hard braking
        # τ²·a/2 is 0.4°, and a constant-acceleration guess fails where the duty switched)
        u1 = s.pid.u_prev - (compensation(p, s.pid.r_prev, s.pid.y_prev, self.comp, xp)
                             + (s.rho[3] - 1.0) * friction_compensation(p, e_prev, fc, xp))
        seed = (*self._plate_now(p, y, s.pid.y_prev, u1, s.u_fb, xp), s.pid.integ, s.pid.yd, s.pid.y_prev, y)
        xm = tuple(xp.where(linear, a, b) for a, b in zip(s.xm, seed))
        Mm, Nm, Mf, Nf = s.mats
        xm = _apply(Mm, Nm, xm, r)
        sp = _apply(Mf, Nf, s.sp, e)
        si = _apply(Mf, Nf, s.si, z_now)
        sd = _apply(Mf, Nf, s.sd, pid.yd)
        sf = _apply(Mf, Nf, s.sf, uf0)
        # outside the linear mode (or stuck) the sensitivities restart from rest with the model
        sp, si, sd, sf = (tuple(xp.where(linear, v, 0.0 * v) for v in f) for f in (sp, si, sd, sf))
        return MRACState(pid, rho, xm, sp, si, sd, sf, s.pid.y_prev, s.mats, nom, u1), u

    def step_py(self, state: MRACState, r: float, y: float) -> tuple[MRACState, float]:
        return self.step(state, r, y, xp=PY)

    def set_params(self, state: MRACState, params: ThrottleParams, xp: Any = None) -> MRACState:
        """New parameters: compensation and nominal gains follow (bumpless, as in PID); the learnt
        ratios ρ are kept."""
        xp = _jnp() if xp is None else xp
        nom = self.nominal(params, xp)
        mats = self._discretise(params, nom, xp)
        return state._replace(pid=self._pid.set_params(state.pid, params, xp=xp), mats=mats, nom=nom)

    def set_params_py(self, state: MRACState, params: ThrottleParams) -> MRACState:
        return self.set_params(state, params, xp=PY)


def _jnp() -> Any:
    from .._jax import jnp

    return jnp
