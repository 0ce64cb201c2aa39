"""Default tunings derived from the throttle parameters (no numbers per throttle).

After the static compensation of :mod:`.compensation` the plant seen by the feedback is, per
region of the spring (spec eq. 5–6),

    J·θ'' + K_fv·θ' + k_r·θ = K·u_fb,        k_r = 0 when the spring is cancelled at the
                                             measurement, else k-, k_lh or k+ of the region.

**PID by pole placement** (Thomasson & Eriksson 2011, the spec's ref. [1]; Åström & Hägglund,
*Advanced PID Control*, §4.7).  With u_fb = K_P·e + K_I·∫e − K_D·θ' the closed loop has the
characteristic polynomial

    J·s³ + (K_fv + K·K_D)·s² + (k_r + K·K_P)·s + K·K_I  =  J·(s + α·ω0)·(s² + 2ζ·ω0·s + ω0²)

so  K·K_D = J·(2ζ + α)·ω0 − K_fv,  K·K_P = J·(1 + 2ζα)·ω0² − k_r,  K·K_I = J·α·ω0³.

**Bandwidth rule.** ω0 = n·K_fv/J (a multiple n of the open-loop mechanical pole, so it scales
with the throttle) but at most ω0·dt ≤ 0.2, inside Åström & Wittenmark's rule of thumb
ω0·h ≈ 0.1–0.6 (*Computer-Controlled Systems*, §8.3) — at 500 Hz that is 100 rad/s.  The cap
leaves phase margin for the loop's delay, which the continuous design does not see: the ZOH's
half period (1 ms) plus the ADS1115's conversion age (≈ 1.2 ms on average at 860 SPS, see
:func:`mpc_throttle.model.sensors.conversion_age`), ≈ 2.2 ms, i.e. ω0·τ ≈ 0.22 rad (13°).  At
ω0·h = 0.3 (150 rad/s) the PID limit-cycles by ±0.9° on the `new` throttle through the real
sensor chain (tests/test_bench_loop.py), at 0.2 it holds within 0.01°.

**Large errors: proximate time-optimal servo** (Workman 1987; Franklin, Powell & Workman,
*Digital Control of Dynamic Systems* 3rd ed., §14.3).  A linear law with |u| ≤ 100 % brakes too
late on a 70° step (the switching line e = T_d·ω of a PD law is not the braking parabola).  Outside
a band ±e_l the proportional term K_P·e is replaced by K_D·f(e) with

    f(e) = sgn(e)·(√(2a|e|) − v_l),   e_l = a·(K_D/K_P)²/2,   v_l = √(2a·e_l) − e_l·K_P/K_D,

the braking curve for a deceleration a, joined to the linear law with continuous value and slope
at |e| = e_l.  a is the deceleration that the duty left over by the compensation gives at
standstill (viscous damping and friction only add to it while the plate moves), times α < 1 for
sampling and parameter error.  All laws of the package use it for their large-signal mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..model.params import ThrottleParams
from .compensation import PY, Compensation

U_MAX = 100.0

__all__ = [
    "TuningError",
    "PoleSpec",
    "bandwidth",
    "pid_pole_placement",
    "pid_schedule",
    "braking_accel",
    "linear_band",
    "ptos_proportional",
    "zoh_plant",
]


class TuningError(ValueError):
    """A tuning request that cannot be met (the message says why and what to change)."""


@dataclass(frozen=True)
class PoleSpec:
    """Closed-loop poles of the default tunings.

    Attributes:
        factor: n in ω0 = n·K_fv/J (dimensionless).
        max_omega_dt: cap on ω0·dt (dimensionless; 0.2 → 100 rad/s at 500 Hz, see the module
            docstring for the delay margin behind it).
        zeta: damping of the complex pair (dimensionless).
        alpha: the real pole at −α·ω0 (dimensionless; it is the integral action's pole).
    """

    factor: float = 3.0
    max_omega_dt: float = 0.2
    zeta: float = 1.0
    alpha: float = 1.0

    def __post_init__(self) -> None:
        for name in ("factor", "max_omega_dt", "zeta", "alpha"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise TuningError(f"PoleSpec.{name} must be a positive number, got {v!r}")
        if self.max_omega_dt > 1.0:
            raise TuningError(
                f"max_omega_dt = {self.max_omega_dt} is beyond the sampling rule ω0·h ≤ 0.6; "
                "a continuous pole-placement design does not hold there (use ≤ 0.6)"
            )


def bandwidth(p: ThrottleParams, dt: float, spec: PoleSpec = PoleSpec(), xp: Any = PY) -> Any:
    """ω0 [rad/s] = min(n·K_fv/J, max_omega_dt/dt)."""
    if not dt > 0:
        raise TuningError(f"the control period dt must be > 0 s, got {dt!r}")
    return xp.minimum(spec.factor * p.K_fv / p.J, spec.max_omega_dt / dt)


def pid_pole_placement(
    p: ThrottleParams, omega0: Any, spec: PoleSpec = PoleSpec(), k_r: Any = 0.0, xp: Any = PY
) -> tuple[Any, Any, Any]:
    """(K_P [%/rad], K_I [%/(rad·s)], K_D [%·s/rad]) placing the poles of the module docstring.

    K_D and K_P are floored at 0: a plant already faster/stiffer than the target needs none.
    """
    J, K = p.J, p.K
    kd = xp.maximum((J * (2.0 * spec.zeta + spec.alpha) * omega0 - p.K_fv) / K, 0.0)
    kp = xp.maximum((J * (1.0 + 2.0 * spec.zeta * spec.alpha) * omega0 * omega0 - k_r) / K, 0.0)
    ki = J * spec.alpha * omega0 * omega0 * omega0 / K
    return kp, ki, kd


def pid_schedule(
    p: ThrottleParams, dt: float, spec: PoleSpec = PoleSpec(), spring_cancelled: bool = True, xp: Any = PY
) -> tuple[tuple[Any, Any, Any], ...]:
    """Gains below, inside and above the limp-home region: ((K_P, K_I, K_D) × 3).

    With the spring cancelled at the measurement the three coincide up to the spring mismatch;
    with feed-forward at the reference, each region's spring rate k_r stays in the loop and the
    proportional gain is lowered by k_r/K (inside limp-home k_lh is ~100× k+).
    """
    w0 = bandwidth(p, dt, spec, xp)
    rates = (0.0, 0.0, 0.0) if spring_cancelled else (p.k_minus, p.k_lh, p.k_plus)
    return tuple(pid_pole_placement(p, w0, spec, k, xp) for k in rates)


def zoh_plant(p: ThrottleParams, h: float, xp: Any = PY) -> tuple[Any, Any, Any, Any]:
    """(φ12, φ22, γ1, γ2): exact ZOH over h [s] of the compensated plant J·θ'' + K_fv·θ' = K·u
    (u in %), θ⁺ = θ + φ12·ω + γ1·u,  ω⁺ = φ22·ω + γ2·u."""
    tau = p.J / p.K_fv
    g = p.K / p.K_fv
    a = xp.exp(-h / tau)
    return tau * (1.0 - a), a, g * (h - tau * (1.0 - a)), g * (1.0 - a)


def braking_accel(p: ThrottleParams, comp: Compensation, alpha: float) -> Any:
    """a [rad/s²] = α·(100·K − max|T_s| − k_if·T_c)/J: the braking deceleration of the PTOS curve."""
    ts_max = p.m_lh_plus + p.k_plus * (p.theta_max - p.theta_lh_plus)
    ts_min = p.m_lh_minus + p.k_minus * (p.theta_lh_minus - p.theta_min)
    ts = ts_max + 0.5 * ((ts_min - ts_max) + ((ts_min - ts_max) ** 2) ** 0.5)  # max(ts_max, ts_min)
    spare = U_MAX * p.K - ts * comp.spring - comp.friction.k_if * p.T_c * comp.friction.enabled
    return alpha * spare / p.J


def linear_band(kp: Any, kd: Any, acc: Any, xp: Any = PY) -> Any:
    """e_l [rad]: half-width of the linear band, a·(K_D/K_P)²/2 (also the band of conditional
    integration, Åström & Hägglund, *Advanced PID Control* §3.5)."""
    td = kd / xp.maximum(kp, 1e-12)
    return 0.5 * acc * td * td


def ptos_proportional(e: Any, kp: Any, kd: Any, acc: Any, xp: Any = PY) -> Any:
    """K_P·e inside ±e_l, K_D·f(e) outside (see the module docstring) [%]."""
    kd_safe = xp.maximum(kd, 1e-9)
    ratio = kp / kd_safe
    e_l = linear_band(kp, kd, acc, xp)
    v_l = xp.sqrt(2.0 * acc * e_l) - e_l * ratio
    ae = xp.abs(e)
    far = kd_safe * xp.sign(e) * (xp.sqrt(2.0 * acc * xp.maximum(ae, e_l)) - v_l)
    return xp.where(xp.logical_and(ae > e_l, kd > 1e-9), far, kp * e)
