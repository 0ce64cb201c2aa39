"""Model-reference adaptive control: MIT rule, normalised, with parameter projection.

Spec §5.3 (Figure 14); Åström & Wittenmark, *Adaptive Control* 2nd ed., §5.2 (MIT rule),
§5.3 (normalisation), §5.4 (Lyapunov rule), §6.9 (projection).

**Reference model.** Critically damped at the bandwidth ω_m = ω0 of :mod:`.tuning`:
G_m(s) = ω_m²/(s + ω_m)², discretised exactly (ZOH) at the control period.

**Controller** on the compensated throttle (:mod:`.compensation`), which is K/(s·(J·s + K_fv)):

    u_fb = θ_p·(r − y) − θ_d·ẏ + θ_b + θ_f·σ(e),    σ = the eq. 11 shape in [−1, 1]

Perfect model following needs θ_p° = J·ω_m²/K and θ_d° = (2·J·ω_m − K_fv)/K (match the closed
loop K·θ_p/(J·s² + (K_fv + K·θ_d)·s + K·θ_p) to G_m); θ_b (a constant: spring mismatch) and θ_f
(friction the eq. 11 compensator misses, acting with the sign of the error: aging raises T_c) are
0 when the parameters are right.  The adaptation starts at these values from ``params``.

**MIT rule** (gradient of ½e², e = y − y_m).  With the sensitivities approximated through the
reference model (A&W eq. 5.8–5.10; the unknown gain K/J is absorbed into γ):

    ∂y/∂θ_p ≈ G_m(r − y)/θ_p°,  ∂y/∂θ_d ≈ −G_m(ẏ)/θ_p°,  ∂y/∂θ_b ≈ G_m(1)/θ_p°,  ∂y/∂θ_f ≈ G_m(σ)/θ_p°

    dθ/dt = −γ·e·φ/(1 + φᵀφ)       (normalised MIT rule; φ in scaled units)

and each θ is projected onto a stated box [lo, hi]·θ° (θ_b onto ±T_c/K) after every step, so no
excitation pattern (or its absence) can drive the gains out of the set.  ``rule="lyapunov"``
uses the Lyapunov variant of §5.4 instead: φ is the regressor itself (r − y, −ẏ, 1, σ) rather than
its model-filtered version, which is what a Lyapunov function proves stable for a model with a
strictly positive real error transfer function.

**Large errors**: as the other laws, outside the linear band the PTOS term of :mod:`.tuning`
drives the plate; meanwhile the reference model is re-seeded with the measured state and the
adaptation waits (its gradient is not valid under saturation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

from ..model.params import ThrottleParams
from .base import U_MAX
from .compensation import PY, Compensation, compensation, friction_compensation
from .tuning import PoleSpec, bandwidth, braking_accel, linear_band, pid_pole_placement, ptos_proportional

__all__ = ["MRAC", "MRACState", "MRACError", "mit_update", "reference_model"]

_DEG = math.pi / 180.0


class MRACError(ValueError):
    """MRAC settings that cannot work."""


class MRACState(NamedTuple):
    """params; theta: (θ_p [%/rad], θ_d [%·s/rad], θ_b [%], θ_f [%]); xm: model state (y_m, ẏ_m);
    fp, fd, fb, ff: model-filter states of r − y, ẏ, 1, σ; y_prev; yd: filtered ẏ; r_prev; u_prev."""

    params: ThrottleParams
    theta: tuple
    xm: tuple
    fp: tuple
    fd: tuple
    fb: tuple
    ff: tuple
    y_prev: Any
    yd: Any
    r_prev: Any
    u_prev: Any


def reference_model(w: Any, h: float, xp: Any = PY) -> tuple[tuple, tuple]:
    """(Φ, Γ) of ω²/(s + ω)² with state (y, ẏ), exact ZOH over h [s].

    Φ = e^(−ωh)·[[1 + ωh, h], [−ω²h, 1 − ωh]],  Γ = [1 − e^(−ωh)(1 + ωh), ω²·h·e^(−ωh)].
    """
    e = xp.exp(-w * h)
    phi = ((e * (1.0 + w * h), e * h), (-w * w * h * e, e * (1.0 - w * h)))
    gam = (1.0 - e * (1.0 + w * h), w * w * h * e)
    return phi, gam


def _filt(x: tuple, u: Any, phi: tuple, gam: tuple) -> tuple:
    return (phi[0][0] * x[0] + phi[0][1] * x[1] + gam[0] * u, phi[1][0] * x[0] + phi[1][1] * x[1] + gam[1] * u)


def mit_update(theta: tuple, e: Any, grad: tuple, gamma: tuple, h: float, normalised: bool = True,
               xp: Any = PY) -> tuple:
    """One Euler step of the MIT rule dθ_j/dt = −γ_j·e·φ_j (/(1 + φᵀφ) when normalised)."""
    n = 1.0 + sum(g * g for g in grad) if normalised else 1.0
    return tuple(t - h * gm * e * g / n for t, gm, g in zip(theta, gamma, grad))


@dataclass(frozen=True)
class MRAC:
    """MIT-rule MRAC on the compensated throttle.

    Attributes:
        dt: control period [s].
        poles: the bandwidth rule (ω_m = ω0) and the gains of the large-signal mode.
        gamma: adaptation rate [1/s] (relative: θ_j moves by about γ·θ_j° per second at unit
            normalised error × regressor).
        gamma_bias: adaptation rate of θ_b and θ_f [1/s] (relative to T_c/K).
        bounds: projection box for θ_p and θ_d as multiples (lo, hi) of their nominal values.
        rule: ``"mit"`` (gradient, model-filtered sensitivities) or ``"lyapunov"``.
        e_scale: angle scale of the normalisation [rad] (errors and regressors in these units).
        adapt: False freezes θ at the nominal values (a fixed model-following PD + bias).
        comp, ptos_alpha: static compensation; margin of the large-signal braking curve.
        name: label.
    """

    dt: float = 0.002
    poles: PoleSpec = PoleSpec()
    gamma: float = 20.0
    gamma_bias: float = 100.0
    bounds: tuple[float, float] = (0.25, 4.0)
    rule: str = "mit"
    e_scale: float = 0.1 * _DEG
    adapt: bool = True
    comp: Compensation = Compensation()
    ptos_alpha: float = 0.9
    speed: float = 1.0
    name: str = "MRAC"

    def __post_init__(self) -> None:
        if not (isinstance(self.dt, (int, float)) and 0 < self.dt < 0.1):
            raise MRACError(f"dt must be a control period in (0, 0.1) s, got {self.dt!r}")
        for name in ("gamma", "gamma_bias"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise MRACError(f"{name} must be ≥ 0 per second, got {v!r}")
        lo, hi = self.bounds
        if not (0 < lo <= 1 <= hi and math.isfinite(hi)):
            raise MRACError(f"bounds must be (lo, hi) with 0 < lo ≤ 1 ≤ hi, got {self.bounds!r}")
        if self.rule not in ("mit", "lyapunov"):
            raise MRACError(f"rule must be 'mit' or 'lyapunov', got {self.rule!r}")
        if not (math.isfinite(self.e_scale) and self.e_scale > 0):
            raise MRACError(f"e_scale must be > 0 rad, got {self.e_scale!r}")

    def nominal(self, p: ThrottleParams, xp: Any = PY) -> tuple[Any, Any, Any, Any]:
        """(θ_p°, θ_d°, θ_b°, θ_f°) for perfect model following of the compensated plant."""
        w = self.speed * bandwidth(p, self.dt, self.poles, xp)
        return p.J * w * w / p.K, xp.maximum((2.0 * p.J * w - p.K_fv) / p.K, 0.0), 0.0 * w, 0.0 * w

    def box(self, p: ThrottleParams, xp: Any = PY) -> tuple[tuple, tuple]:
        """The projection set: (lo, hi) tuples for (θ_p, θ_d, θ_b, θ_f); θ_b and θ_f within ±T_c/K."""
        tp, td, _, _ = self.nominal(p, xp)
        lo, hi = self.bounds
        tb = p.T_c / p.K
        return (lo * tp, lo * td, -tb, -tb), (hi * tp, hi * td, tb, tb)

    # ------------------------------------------------------------------ interface
    def init(self, params: ThrottleParams, y0: Any, r0: Any, xp: Any = None) -> MRACState:
        xp = _jnp() if xp is None else xp
        y0 = xp.asarray(y0, dtype=float)
        r0 = xp.asarray(r0, dtype=float)
        zero = 0.0 * y0
        th = tuple(t + zero for t in self.nominal(params, xp))
        u0 = compensation(params, r0, y0, self.comp, xp) + zero
        z2 = (zero, zero)
        return MRACState(params, th, (y0, zero), z2, z2, z2, z2, y0, zero, r0, u0)

    def init_py(self, params: ThrottleParams, y0: float, r0: float) -> MRACState:
        return self.init(params, y0, r0, xp=PY)

    def step(self, state: MRACState, r: Any, y: Any, xp: Any = None) -> tuple[MRACState, Any]:
        xp = _jnp() if xp is None else xp
        s, p, h = state, state.params, self.dt
        e = r - y
        w0 = bandwidth(p, h, self.poles, xp)
        w = self.speed * w0
        Phi, Gam = reference_model(w, h, xp)

        # velocity estimate and the large-signal test (as in PID)
        kp, _, kd = pid_pole_placement(p, w0, self.poles, 0.0, xp)
        tf = kd / (xp.maximum(kp, 1e-12) * 10.0)
        af = tf / (tf + h)
        yd = af * s.yd + (1.0 - af) * (y - s.y_prev) / h
        acc = braking_accel(p, self.comp, self.ptos_alpha)
        far = xp.abs(e) > linear_band(kp, kd, acc, xp)

        # reference model (re-seeded on the plant while far) and the MIT/Lyapunov update
        xm = (xp.where(far, y, s.xm[0]), xp.where(far, yd, s.xm[1]))
        em = (y - xm[0]) / self.e_scale
        fc = self.comp.friction
        sigma = friction_compensation(p, e, fc, xp) / (fc.k_if * p.T_c / p.K) if fc.enabled else xp.sign(e)
        fp, fd, fb, ff = s.fp, s.fd, s.fb, s.ff
        if self.rule == "mit":
            grad = (fp[0] / self.e_scale, -fd[0] / self.e_scale / xp.maximum(w, 1e-9), fb[0], ff[0])
        else:
            grad = (e / self.e_scale, -yd / self.e_scale / xp.maximum(w, 1e-9), 1.0 + 0.0 * e, sigma)
        nom = self.nominal(p, xp)
        tb_scale = p.T_c / p.K
        gb = self.gamma_bias * tb_scale
        gam = (self.gamma * nom[0], self.gamma * nom[1], gb, gb)
        theta = s.theta
        if self.adapt:
            upd = mit_update(theta, em, grad, gam, h, True, xp)
            theta = tuple(xp.where(far, t, tn) for t, tn in zip(theta, upd))
        lo, hi = self.box(p, xp)
        theta = tuple(xp.clip(t, a, b) for t, a, b in zip(theta, lo, hi))

        # control
        tp, td, tb, tf_ = theta
        v = tp * e - td * yd + tb + tf_ * sigma
        u_fb = xp.where(far, ptos_proportional(e, kp, kd, acc, xp) - kd * yd, v)
        uc = compensation(p, r, y, self.comp, xp)
        u = xp.clip(u_fb + uc, -U_MAX, U_MAX)

        # advance the model and the sensitivity filters to the next sample
        xm_next = _filt(xm, r, Phi, Gam)
        fp = _filt(fp, e, Phi, Gam)
        fd = _filt(fd, yd, Phi, Gam)
        fb = _filt(fb, 1.0 + 0.0 * e, Phi, Gam)
        ff = _filt(ff, sigma, Phi, Gam)
        return MRACState(p, theta, xm_next, fp, fd, fb, ff, y, yd, r, u), u

    def step_py(self, state: MRACState, r: float, y: float) -> tuple[MRACState, float]:
        return self.step(state, r, y, xp=PY)

    def set_params(self, state: MRACState, params: ThrottleParams, xp: Any = None) -> MRACState:
        """New parameters: compensation and bounds follow; the change of the compensation at the
        last (r, y) goes into θ_b (projected), so u does not bump."""
        xp = _jnp() if xp is None else xp
        s = state
        d = compensation(s.params, s.r_prev, s.y_prev, self.comp, xp) - compensation(
            params, s.r_prev, s.y_prev, self.comp, xp)
        tp, td, tb, tf_ = s.theta
        return s._replace(params=params, theta=(tp, td, tb + d, tf_))

    def set_params_py(self, state: MRACState, params: ThrottleParams) -> MRACState:
        return self.set_params(state, params, xp=PY)


def _jnp() -> Any:
    from .._jax import jnp

    return jnp
