"""PID with friction and limp-home compensation, anti-windup, bumpless gain changes and scheduling.

The law (one control period h = ``dt``; angles in rad, u in % duty):

    e_k   = r_k − y_k
    ẏ_k   = a·ẏ_{k−1} + (1 − a)·(y_k − y_{k−1})/h,   a = T_f/(T_f + h)     derivative on the
                                                                          measurement, filtered
    v_k   = K_P·e_k + I_k − K_D·ẏ_k + u_s + u_f                           (u_s, u_f: compensation.py,
    u_k   = sat(v_k) ∈ [−100, 100]                                         spring eq. 6, friction eq. 11)

* **Integrator** I (kept in %, so a change of K_I alone never bumps u), forward Euler
  I_{k+1} = I_k + K_I·h·e_k, frozen inside the friction dead zone |e| ≤ θ_d (the plate sticks
  there; integrating would only make it hunt, spec §5.2), and capped to ±100 % (spec §5.4).
* **Anti-windup** (spec §5.4): ``"backcalc"`` adds (h/T_t)·(u_k − v_k) with T_t = T_d = K_D/K_P,
  the fast end of Åström & Hägglund's range T_d ≤ T_t ≤ T_i (*Advanced PID Control* §3.5): with the
  plate blocked and a small error the integrator then rests close to where u saturates;
  ``"clamp"`` stops integrating while the output is saturated and the error would drive it
  further.  Both integrate only inside the linear band |e| ≤ e_l (conditional integration, same
  section): outside it the loop is saturated or braking, and K_I·e would only charge I (with
  ``ptos=False``: only while the output is unsaturated).
* **Large errors** (``ptos``, default on): outside the linear band ±e_l the proportional term
  K_P·e becomes Workman's proximate time-optimal term K_D·f(e) (:mod:`.tuning`), so that a 70°
  step brakes on the braking parabola instead of the PD switching line; inside the band the law
  is exactly the pole-placement PID.
* **Gain scheduling** below / inside / above the limp-home region [θ_lh-, θ_lh+], by the measured
  angle, with the three gain sets of :func:`.tuning.pid_schedule`.
* **Bumpless transfer** (spec eq. 12–13): when the gains in use change (region change or new
  parameters), the integrator absorbs the difference,
      I ← I + (K_P,old − K_P,new)·e − (K_D,old − K_D,new)·ẏ
  which is eq. 13 multiplied by K_I,new (our I is K_I·∫e).  It is applied only while the old
  output is unsaturated: a saturated u shows no bump either way, and correcting there would
  charge the integrator with K_P·e of a large error.  New parameters change u_s and u_f as well;
  ``set_params`` moves that difference into I at the last (r, y).

The same :meth:`PID.step` runs with ``jax.numpy`` (``jit``/``lax.scan``/``vmap``) and, as
:meth:`PID.step_py`, on plain floats for the Pi (tests/test_pid.py shows both agree).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

from mpc_throttle.model.timing import CONTROL_PERIOD_S

from ..model.params import ThrottleParams
from .base import U_MAX
from .compensation import PY, Compensation, compensation
from .setpoint import DEFAULT_REF_RATE_DEG_S, TrendSettings, ecu_periods, trend_init, trend_preview, trend_step
from .tuning import PoleSpec, braking_accel, linear_band, pid_schedule, ptos_proportional

__all__ = ["PID", "PIDState", "PIDError", "REF_LEAD_MAX_S", "TREND_RATE_LEAD_S"]

#: bound on |ref_lead|, |rate_lead| [s]: 50 ms is 20° of a ramp at the setpoint limit, longer than
#: the plate's own lag behind a ramp (≈ 10 ms, the time to reach the setpoint rate); a lead beyond
#: it would brake a ramp before it has begun
REF_LEAD_MAX_S = 0.05

#: the rate lead τ_D [s] of the hand rule with the α_ref trend (``PID(trend=…)``): the loop's own
#: delays, the reading's age (1.2 ms, the ADS1115's mean conversion age at 860 SPS) plus the
#: zero-order hold's half period
TREND_RATE_LEAD_S = 1.2e-3 + 0.5 * CONTROL_PERIOD_S


class PIDError(ValueError):
    """PID settings that cannot work (the message says which and how to fix it)."""


class PIDState(NamedTuple):
    """Explicit PID state (a pytree).

    params: parameters in use; gains: ((K_P, K_I, K_D) below, inside, above limp-home);
    kp, ki, kd: the gains used at the last step; integ: I [%]; y_prev [rad]; yd: filtered ẏ
    [rad/s]; r_prev [rad]; u_prev [%].
    """

    params: ThrottleParams
    gains: Any
    kp: Any
    ki: Any
    kd: Any
    integ: Any
    y_prev: Any
    yd: Any
    r_prev: Any
    u_prev: Any
    trend: Any = None


@dataclass(frozen=True)
class PID:
    """A PID throttle controller; the default tuning comes from the parameters (:mod:`.tuning`).

    Attributes:
        dt: control period [s] (500 Hz: 0.002).
        poles: closed-loop pole specification of the pole-placement tuning.
        comp: static compensation (spring feed-forward and eq. 11 friction compensator).
        anti_windup: ``"backcalc"``, ``"clamp"`` or ``"none"``.
        schedule: separate gains below/inside/above limp-home (False: the "above" set everywhere).
        derivative_n: N of the derivative filter T_f = T_d/N, T_d = K_D/K_P (dimensionless;
            Åström & Hägglund's usual range 8–20).
        ptos: replace K_P·e by the proximate time-optimal term outside the linear band (large
            steps approach the time-optimal move without overshoot; inside it, plain PID).
        ptos_alpha: fraction of the braking deceleration the PTOS curve uses (dimensionless, < 1
            leaves margin for sampling and parameter error).
        integrate_in_deadzone: keep integrating while |e| ≤ θ_d (default False).
        integral_cap: bound on |I| [%]; None derives it from the parameters
            (:meth:`integral_limit`), at most 100.
        gain_scale: factors (s_P, s_I, s_D) on the pole-placement gains of every region,
            (K_P, K_I, K_D) = (s_P·K_P⁰, s_I·K_I⁰, s_D·K_D⁰) (dimensionless, > 0; default 1: the
            hand rule).  The fleet tuner (``benchmarks.tune``) writes these and ``derivative_n``;
            the gains still follow each throttle's parameters through the pole placement.
            Non-concrete values (JAX tracers, while the tuner differentiates) are not checked.
        ref_rate: the throttle task's setpoint limit [rad/s] (:mod:`.setpoint`).  When a step gets
            the target α_ref (``target=``), the reference's next move is known,
            ṙ = clip(α − r, ±ref_rate·dt)/dt, and the law feeds it forward: the derivative acts on
            ẏ − ṙ and the viscous torque of ṙ is added, (K_fv/K)·ṙ (the same preview the MPC gets).
        ref_lead, rate_lead: reference leads τ_P, τ_D [s] (a two-degree-of-freedom PID: the
            reference enters the proportional and the derivative paths each through its own
            setpoint filter, as the setpoint weights b, c of Åström & Hägglund's 2-DOF PID).  With
            the target α known (``target=``), the shaped reference's future is known: it moves at
            ±ref_rate until it reaches α, r(t + τ) = r + sgn(α − r)·min(|α − r|, ref_rate·τ).  The
            proportional (and PTOS) term acts on e_P = r(t + τ_P) − y, the derivative and the
            viscous feed-forward on the reference's rate at t + τ_D,
            ṙ_D = clip(α − r(t + τ_D), ±ref_rate·dt)/dt: τ_D > 0 brakes τ_D before a ramp ends,
            τ_P < 0 aims the proportional term at where the reference was one sample age ago (the
            reading is that old).  The integrator and the friction compensation keep e = r − y, and
            a plate at rest on its target (α = r) sees the same law as without leads.  For τ < 0
            the same rule, sgn(α − r)·clip(ref_rate·τ, ±|α − r|), lags instead: linear in τ through
            0, so a gradient sees it.  Default 0 (both): the hand rule, leads off; the fleet tuner
            (``benchmarks.tune``) sets them.  Without a target (``step(…, target=None)``, as the
            deployed C law runs) they do nothing.
        trend: the α_ref trend predictor (:class:`.setpoint.TrendSettings`, or the numbers (gain,
            damping[, max_increment]) of a tuning file with the ECU period of
            :func:`.setpoint.ecu_periods`; None: off, the default).
            With it, r(t + τ) of the leads (τ ≥ 0) is the *predicted* shaped reference
            (:func:`.setpoint.trend_preview`: the ECU's next α_ref steps extrapolated from its
            last ones, rate-limited), interpolated between periods, instead of the ramp to the
            held target; the derivative's ṙ is that prediction's at t + τ_D.  Needs the target
            (``step(…, target=α)``); without it the law is the law without leads.
        trend_horizon: periods of the predicted reference (≥ 1); leads reach at most
            (trend_horizon − 1) periods ahead with ``trend``.
        name: label.
    """

    dt: float = CONTROL_PERIOD_S
    poles: PoleSpec = PoleSpec()
    comp: Compensation = Compensation()
    anti_windup: str = "backcalc"
    schedule: bool = True
    derivative_n: float = 10.0
    ptos: bool = True
    ptos_alpha: float = 0.9
    integrate_in_deadzone: bool = False
    integral_cap: float | None = None
    ref_rate: float = math.radians(DEFAULT_REF_RATE_DEG_S)
    gain_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ref_lead: float = 0.0
    rate_lead: float = 0.0
    trend: TrendSettings | None = None
    trend_horizon: int = 6
    name: str = "PID"

    def __post_init__(self) -> None:
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and 0 < self.dt < 0.1):
            raise PIDError(f"dt must be a control period in (0, 0.1) s, got {self.dt!r} (500 Hz: 0.002)")
        if self.anti_windup not in ("backcalc", "clamp", "none"):
            raise PIDError(f"anti_windup must be 'backcalc', 'clamp' or 'none', got {self.anti_windup!r}")
        if _concrete(self.derivative_n) and not (math.isfinite(self.derivative_n) and self.derivative_n > 0):
            raise PIDError(f"derivative_n must be > 0 (typically 8–20), got {self.derivative_n!r}")
        if not (isinstance(self.gain_scale, (tuple, list)) and len(self.gain_scale) == 3):
            raise PIDError(f"gain_scale must be three factors (s_P, s_I, s_D), got {self.gain_scale!r}")
        for v in self.gain_scale:
            if _concrete(v) and not (math.isfinite(v) and v > 0):
                raise PIDError(f"gain_scale factors must be finite and > 0 (1: the hand rule), got {self.gain_scale!r}")
        for k in ("ref_lead", "rate_lead"):
            v = getattr(self, k)
            if _concrete(v) and not (math.isfinite(v) and abs(v) <= REF_LEAD_MAX_S):
                raise PIDError(f"{k} must be a lead time in [-{REF_LEAD_MAX_S:g}, {REF_LEAD_MAX_S:g}] s "
                               f"(0: none, the hand rule), got {v!r}")
        if isinstance(self.trend, (tuple, list)):  # a tuning file's numbers (gain, damping[, max_increment])
            if not 2 <= len(self.trend) <= 3:
                raise PIDError(f"trend as numbers must be (gain, damping[, max_increment]), got {self.trend!r}")
            try:
                object.__setattr__(self, "trend", TrendSettings(ecu_periods=ecu_periods(self.dt),
                                                                **dict(zip(("gain", "damping", "max_increment"),
                                                                           self.trend))))
            except ValueError as exc:
                raise PIDError(str(exc)) from None
        if self.trend is not None and not isinstance(self.trend, TrendSettings):
            raise PIDError(f"trend must be a TrendSettings (or None: off), got {type(self.trend).__name__}")
        if not (isinstance(self.trend_horizon, int) and self.trend_horizon >= 1):
            raise PIDError(f"trend_horizon must be a whole number of periods ≥ 1, got {self.trend_horizon!r}")
        if not (math.isfinite(self.ptos_alpha) and 0 < self.ptos_alpha <= 1):
            raise PIDError(f"ptos_alpha must be in (0, 1], got {self.ptos_alpha!r}")
        if self.integral_cap is not None and not (math.isfinite(self.integral_cap) and 0 < self.integral_cap <= 100):
            raise PIDError(f"integral_cap must be in (0, 100] % (or None), got {self.integral_cap!r}")
        if not isinstance(self.comp, Compensation):
            raise PIDError(f"comp must be a Compensation, got {type(self.comp).__name__}")
        if not isinstance(self.poles, PoleSpec):
            raise PIDError(f"poles must be a PoleSpec, got {type(self.poles).__name__}")

    # ------------------------------------------------------------------ tuning
    def gains(self, p: ThrottleParams, xp: Any = PY) -> Any:
        """The scheduled gains for parameters p: ((K_P, K_I, K_D) below, inside, above)."""
        g = pid_schedule(p, self.dt, self.poles, self.comp.spring_at == "measurement", xp)
        sp, si, sd = self.gain_scale
        if not (_concrete(sp) and _concrete(si) and _concrete(sd) and sp == si == sd == 1.0):
            g = tuple((kp * sp, ki * si, kd * sd) for kp, ki, kd in g)
        return g if self.schedule else (g[2], g[2], g[2])

    def _select(self, p: ThrottleParams, gains: Any, y: Any, xp: Any) -> tuple[Any, Any, Any]:
        below = y < p.theta_lh_minus
        above = y > p.theta_lh_plus
        return tuple(xp.where(above, gains[2][i], xp.where(below, gains[0][i], gains[1][i])) for i in range(3))

    def braking_accel(self, p: ThrottleParams) -> Any:
        """a [rad/s²] of the PTOS braking curve (:func:`.tuning.braking_accel`)."""
        return braking_accel(p, self.comp, self.ptos_alpha)

    def _linear_band(self, kp: Any, kd: Any, acc: Any, xp: Any) -> Any:
        return linear_band(kp, kd, acc, xp)

    def _proportional(self, e: Any, kp: Any, kd: Any, acc: Any, xp: Any) -> Any:
        return ptos_proportional(e, kp, kd, acc, xp) if self.ptos else kp * e

    # ------------------------------------------------------------------ interface
    def init(self, params: ThrottleParams, y0: Any, r0: Any, xp: Any = None) -> PIDState:
        """State for a plate at rest at y0 [rad] with reference r0 [rad]: the output starts at
        the compensation alone (no integral charge), as a plate at rest needs."""
        xp = _jnp() if xp is None else xp
        y0 = xp.asarray(y0, dtype=float)
        r0 = xp.asarray(r0, dtype=float)
        g = self.gains(params, xp)
        kp, ki, kd = self._select(params, g, y0, xp)
        zero = 0.0 * y0
        p0 = self._proportional(r0 - y0, kp, kd, self.braking_accel(params), xp)
        u0 = xp.clip(p0 + compensation(params, r0, y0, self.comp, xp), -U_MAX, U_MAX)
        tr = None if self.trend is None else trend_init(r0, xp)
        return PIDState(params, g, kp, ki, kd, zero, y0, zero, r0, u0, tr)

    def init_py(self, params: ThrottleParams, y0: float, r0: float) -> PIDState:
        """The Pi form of :meth:`init` (plain floats)."""
        return self.init(params, y0, r0, xp=PY)

    def step(self, state: PIDState, r: Any, y: Any, xp: Any = None, target: Any = None) -> tuple[PIDState, Any]:
        """One control period: (new state, u [%]); ``target``: the α_ref the setpoint limit heads
        to (feeds the reference's next move forward, see ``ref_rate``), None: none."""
        return self.step_with(state, r, y, 0.0, xp, target)

    def step_with(self, state: PIDState, r: Any, y: Any, u_extra: Any, xp: Any = None,
                  target: Any = None) -> tuple[PIDState, Any]:
        """:meth:`step` with ``u_extra`` [%] added to the static compensation (inside the
        saturation and the anti-windup, as part of u_s + u_f): the hook through which an adaptive
        law (:class:`.MRAC`) corrects the friction compensation."""
        xp = _jnp() if xp is None else xp
        p = state.params
        h = self.dt
        e = r - y
        e_p = e  # the proportional term's error (led by ref_lead)
        tr = state.trend
        if target is None:
            rd, u_rd = 0.0, 0.0
        elif self.trend is not None:
            step_max = self.ref_rate * h
            tr = trend_step(tr, target, self.trend, step_max, xp)
            path = [0.0 * r] + [v - r for v in trend_preview(tr, r, self.trend_horizon, self.trend, step_max,
                                                              p.theta_min, p.theta_max, xp)]
            n_p = len(path) - 1

            table = path if xp is PY else xp.stack(path)

            def at(x):  # R(x) = r̂(t + x·h) − r, linear between periods, x ∈ [0, n_p]
                x = xp.clip(x, 0.0, n_p - 1e-9)
                i = int(x) if xp is PY else xp.floor(x).astype(int)
                return table[i] + (x - i) * (table[i + 1] - table[i])

            d = target - r
            lead_p = self.ref_lead
            if not (_concrete(lead_p) and lead_p == 0.0):
                back = xp.sign(d) * xp.clip(self.ref_rate * lead_p, -xp.abs(d), xp.abs(d))  # τ < 0: as without trend
                e_p = e + xp.where(lead_p >= 0.0, at(lead_p / h), back)
            xd = xp.maximum(self.rate_lead / h, 0.0)
            rd = (at(xd + 1.0) - at(xd)) / h  # the predicted reference's rate at t + max(τ_D, 0)
            u_rd = p.K_fv / p.K * rd
        else:
            step_max = self.ref_rate * h
            rd = xp.clip(target - r, -step_max, step_max) / h  # the shaped reference's next move [rad/s]
            u_rd = p.K_fv / p.K * rd
            d = target - r  # what is left of the move

            def ahead(tau):  # r(t + τ) − r = sgn(d)·clip(rate·τ, ±|d|)
                return xp.sign(d) * xp.clip(self.ref_rate * tau, -xp.abs(d), xp.abs(d))

            if not (_concrete(self.ref_lead) and self.ref_lead == 0.0):
                e_p = e + ahead(self.ref_lead)
            if not (_concrete(self.rate_lead) and self.rate_lead == 0.0):
                rd = xp.clip(d - ahead(self.rate_lead), -step_max, step_max) / h  # ṙ at t + τ_D
                u_rd = p.K_fv / p.K * rd
        kp, ki, kd = self._select(p, state.gains, y, xp)
        # T_f = T_d/N of the gains in use until now: a gain switch must not change this step's
        # derivative estimate, or the switch itself would move u (eq. 12–13 keep only e and ∫e).
        tf = state.kd / (xp.maximum(state.kp, 1e-12) * self.derivative_n)
        a = tf / (tf + h)
        yd = a * state.yd + (1.0 - a) * (y - state.y_prev) / h
        uc = compensation(p, r, y, self.comp, xp) + u_extra
        acc = self.braking_accel(p)

        # Bumpless transfer (eq. 12–13), only where the old output was not saturated.
        p_old = self._proportional(e_p, state.kp, state.kd, acc, xp)
        p_new = self._proportional(e_p, kp, kd, acc, xp)
        v_old = p_old + state.integ - state.kd * (yd - rd) + uc + u_rd
        d_int = (p_old - p_new) - (state.kd - kd) * (yd - rd)
        integ = state.integ + xp.where(xp.abs(v_old) < U_MAX, d_int, 0.0)

        v = p_new + integ - kd * (yd - rd) + uc + u_rd
        u = xp.clip(v, -U_MAX, U_MAX)

        # Integrator update with anti-windup (spec §5.4).
        ae = xp.abs(e)
        if self.ptos:
            band = xp.where(ae <= self._linear_band(kp, kd, acc, xp), 1.0, 0.0)
        else:  # linear PID: conditional integration while the output is not saturated
            band = xp.where(xp.abs(v) < U_MAX, 1.0, 0.0)
        gate = band
        if not self.integrate_in_deadzone:
            gate = gate * xp.where(ae > self.comp.friction.theta_d, 1.0, 0.0)
        if self.anti_windup == "clamp":
            pushing = xp.logical_or(xp.logical_and(v > U_MAX, e > 0.0), xp.logical_and(v < -U_MAX, e < 0.0))
            gate = gate * xp.where(pushing, 0.0, 1.0)
        integ = integ + gate * ki * h * e
        if self.anti_windup == "backcalc":
            t_t = kd / xp.maximum(kp, 1e-12)  # T_t = T_d
            integ = integ + band * xp.minimum(h / xp.maximum(t_t, h), 1.0) * (u - v)
        i_max = self.integral_limit(p)
        integ = xp.clip(integ, -i_max, i_max)
        return PIDState(p, state.gains, kp, ki, kd, integ, y, yd, r, u, tr), u

    def integral_limit(self, p: ThrottleParams) -> Any:
        """Cap on |I| [%] (spec §5.4): ``integral_cap`` if set, else 2·k_if·T_c/K + 10 %.

        The integrator only has to carry what the static compensation gets wrong: a friction
        error up to the whole calibrated Coulomb term (aging, cold grease) plus 10 % of duty for
        spring and motor-gain mismatch (a hot winding lowers K by a third, so the spring
        feed-forward falls short by up to ≈ 10 % at wide open).  More than that is windup: a plate
        held against friction for a long time would otherwise leave with the integrator full.
        """
        if self.integral_cap is not None:
            return self.integral_cap
        return 2.0 * self.comp.friction.k_if * p.T_c / p.K + 10.0

    def step_py(self, state: PIDState, r: float, y: float, target: float | None = None) -> tuple[PIDState, float]:
        """The Pi form of :meth:`step`: the same code on plain floats."""
        return self.step(state, r, y, xp=PY, target=target)

    def set_params(self, state: PIDState, params: ThrottleParams, xp: Any = None) -> PIDState:
        """Take new parameters: new gains (bumpless at the next step, eq. 13) and the change of
        the compensation at the last (r, y) moved into the integrator."""
        xp = _jnp() if xp is None else xp
        old = compensation(state.params, state.r_prev, state.y_prev, self.comp, xp)
        new = compensation(params, state.r_prev, state.y_prev, self.comp, xp)
        return state._replace(params=params, gains=self.gains(params, xp), integ=state.integ + old - new)

    def set_params_py(self, state: PIDState, params: ThrottleParams) -> PIDState:
        return self.set_params(state, params, xp=PY)


def _concrete(v: Any) -> bool:
    """A Python/NumPy number (checked), not a JAX tracer (the tuner's traced settings)."""
    return isinstance(v, (int, float)) or (type(v).__module__ == "numpy" and getattr(v, "ndim", 1) == 0)


def _jnp() -> Any:
    from .._jax import jnp

    return jnp
