"""The setpoint limit of the throttle task: α_ref rate-limited at the control period.

An ECU without torque-rate shaping moves α_ref by tens of degrees within one 10 ms period at
tip-ins and gear shifts (104 jumps over 20° in a WLTC, up to 54°).  No throttle follows that (the
10→80° time-optimal move takes 80 ms), so production throttle tasks limit the setpoint gradient.
The recursion, at the throttle-task period h:

    r_k = r_{k−1} + clip(α_k − r_{k−1}, ±rate·h),   r_0 = α_0

:func:`shape_step` is one period of it (pure, for ``jax.numpy`` or plain floats: the drive chain
and the Pi loop run it inside their loops), :func:`shape_reference` the whole trace (one compiled
scan per array shape, the limit an argument).

**The trend of α_ref** (:class:`TrendSettings`, :func:`trend_init`, :func:`trend_step`,
:func:`trend_preview`).  The ECU computes α_ref in its own task, every P = ``ecu_periods``
throttle periods (10 ms: P = 5 at 500 Hz), so the throttle task sees a staircase.  The predictor
is causal: it knows the values seen so far and the ECU's period, nothing else.

* *Ticks.*  A change of α marks an ECU tick (the ECU's phase is re-synchronised there); P
  periods without a change are a tick with a zero increment.  c counts the periods since the
  last tick.
* *Rate.*  At each tick the increment Δ = α − α_tick, clipped to ±Δ_max (with ``confirm``:
  minmod of the last two), updates the rate estimate, v ← v + g·(Δ − v) (an α–β filter's rate at
  the ECU's rate; g = 1: the last increment), and |v| ≤ ρ_lim·P·h, the setpoint limit over one
  ECU period.
* *Prediction.*  The m-th future tick adds φ^m·v (a damped trend: φ = 1 linear extrapolation,
  φ = 0 hold), α̂ within the travel [lo, hi]; the predicted shaped reference is the setpoint limit
  applied to α̂ from the current r:  r̂_{k+i} = r̂_{k+i−1} + clip(α̂_{k+i} − r̂_{k+i−1}, ±ρ_lim·h),
  r̂_k = r_k.  With v = 0 (or φ = 0) it is the held-target preview of the laws
  (:mod:`mpc_throttle.control.mpc.preview`).

Every function takes an array namespace (``jax.numpy`` inside the loops, :data:`~.compensation.PY`
on the Pi) and runs the same code for both (tests/test_setpoint_trend.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

__all__ = ["DEFAULT_REF_RATE_DEG_S", "ECU_PERIOD_S", "shape_step", "shape_step_py", "shape_reference",
           "ecu_periods", "TrendSettings", "TrendState", "trend_init", "trend_step", "trend_preview"]

#: Setpoint gradient limit of the throttle task [°/s].  Every preset holds 400 °/s at wide open
#: with 50–61 % duty (a third of its top speed), which leaves the rest for acceleration and
#: feedback; an ECU's α_ref jumps by up to 54° in one 10 ms period.
DEFAULT_REF_RATE_DEG_S = 400.0

#: The ECU's α_ref task period [s] (a production engine ECU's torque structure runs at 10 ms; the
#: benchmark's ECU model, ``benchmarks.vehicle``, at 100 Hz).
ECU_PERIOD_S = 0.01


def shape_step(r_prev: Any, alpha: Any, max_step: Any) -> Any:
    """One period of the setpoint limit: r_prev + clip(α − r_prev, ±max_step) [rad] (JAX)."""
    from mpc_throttle._jax import jnp

    return r_prev + jnp.clip(alpha - r_prev, -max_step, max_step)


def shape_step_py(r_prev: float, alpha: float, max_step: float) -> float:
    """:func:`shape_step` on plain floats (the Pi loop; no JAX)."""
    return r_prev + min(max(alpha - r_prev, -max_step), max_step)


def shape_reference(alpha: np.ndarray, rate_deg_s: float | None, dt: float) -> np.ndarray:
    """α_ref [rad] rate-limited to ``rate_deg_s`` [°/s] at the period dt [s] (None or 0:
    unchanged), along the last axis of a 1-D (n,) or 2-D (lanes, n) array."""
    alpha = np.asarray(alpha, dtype=float)
    if rate_deg_s is None or rate_deg_s == 0:
        return alpha
    if not (np.isfinite(rate_deg_s) and rate_deg_s > 0):
        raise ValueError(f"the setpoint rate limit must be > 0 °/s (or 0 for none), got {rate_deg_s!r}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be the control period in seconds (> 0), got {dt!r}")
    if alpha.ndim not in (1, 2) or alpha.shape[-1] == 0:
        raise ValueError(f"alpha must be a non-empty (n,) or (lanes, n) array, got shape {alpha.shape}")
    from mpc_throttle._jax import jnp

    if not _SHAPE:
        _SHAPE.append(_shape_fn())
    a2 = alpha if alpha.ndim == 2 else alpha[None]
    out = np.asarray(_SHAPE[0](jnp.asarray(a2), float(math.radians(rate_deg_s) * dt)))
    return out if alpha.ndim == 2 else out[0]


_SHAPE: list = []


def _shape_fn():
    """shape_reference's compiled scan, (lanes, n) and the step limit as arguments (one compile
    per shape, not per call)."""
    from mpc_throttle._jax import jax, jnp

    def run(a, lim):
        def body(prev, x):
            y = shape_step(prev, x, lim)
            return y, y

        _, ys = jax.lax.scan(body, a[0], a[1:])
        return jnp.concatenate([a[:1], ys])

    return jax.jit(jax.vmap(run, in_axes=(0, None)))


def ecu_periods(dt: float, ecu_period_s: float = ECU_PERIOD_S) -> int:
    """The ECU's α_ref period in throttle periods of dt [s] (≥ 1; 10 ms at 500 Hz: 5)."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be the control period in seconds (> 0), got {dt!r}")
    return max(1, int(round(ecu_period_s / dt)))


@dataclass(frozen=True)
class TrendSettings:
    """Settings of the α_ref trend predictor (module docstring).

    Attributes:
        ecu_periods: P, the ECU's α_ref period in throttle periods (integer ≥ 1; 10 ms / 2 ms = 5).
        gain: g ∈ (0, 1], the rate estimate's gain per ECU tick (dimensionless).
        damping: φ ∈ [0, 1], the factor on each further predicted increment (0: hold, 1: linear).
        max_increment: Δ_max [rad] > 0, the increment a tick may feed to the rate (default ∞:
            none; the rate stays within the setpoint limit over one ECU period in any case).
        confirm: feed the rate minmod(Δ_k, Δ_k−1) (the smaller of the last two increments when
            they have the same sign, else 0: the slope limiter of TVD schemes) instead of Δ_k, so
            that an isolated step of α_ref (a setpoint step, the first step of a run) is not
            extrapolated; a run of steps is, from its second step on (default False).
        Non-concrete values (JAX tracers, while the tuner differentiates) are not checked.
    """

    ecu_periods: int = 5
    gain: Any = 0.8
    damping: Any = 0.8
    max_increment: Any = math.inf
    confirm: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.ecu_periods, int) and self.ecu_periods >= 1):
            raise ValueError(f"ecu_periods must be a whole number of throttle periods ≥ 1 (10 ms at 500 Hz: 5), "
                             f"got {self.ecu_periods!r}")
        checks = (("gain", lambda v: 0.0 < v <= 1.0, "in (0, 1]"), ("damping", lambda v: 0.0 <= v <= 1.0, "in [0, 1]"),
                  ("max_increment", lambda v: v > 0.0, "> 0 rad (inf: none)"))
        for name, ok, what in checks:
            v = getattr(self, name)
            if _concrete(v) and not (not math.isnan(v) and ok(v) and (math.isfinite(v) or name == "max_increment")):
                raise ValueError(f"TrendSettings.{name} must be {what}, got {v!r}")


class TrendState(NamedTuple):
    """The predictor's state: alpha [rad], α at the last tick; rate [rad per ECU tick], v;
    count: periods since the last tick (a float, 0 … P − 1); last: the last tick's increment [rad]."""

    alpha: Any
    rate: Any
    count: Any
    last: Any = 0.0


def trend_init(alpha0: Any, xp: Any) -> TrendState:
    """State of a target α0 [rad] held: no trend, a tick just passed."""
    a = xp.asarray(alpha0, dtype=float)
    return TrendState(a, 0.0 * a, 0.0 * a, 0.0 * a)


def trend_step(st: TrendState, alpha: Any, s: TrendSettings, max_step: Any, xp: Any) -> TrendState:
    """One throttle period with the target α [rad]; max_step = ρ_lim·h [rad], the setpoint limit
    per period (bounds the rate)."""
    d = alpha - st.alpha
    c1 = st.count + 1.0
    tick = xp.logical_or(d != 0.0, c1 >= s.ecu_periods)
    v_max = max_step * s.ecu_periods
    dc = xp.clip(d, -s.max_increment, s.max_increment)
    feed = dc
    if s.confirm:  # minmod(Δ_k, Δ_k−1)
        feed = xp.where(dc * st.last > 0.0, xp.sign(dc) * xp.minimum(xp.abs(dc), xp.abs(st.last)), 0.0 * dc)
    v1 = xp.clip(st.rate + s.gain * (feed - st.rate), -v_max, v_max)
    return TrendState(xp.where(tick, alpha, st.alpha), xp.where(tick, v1, st.rate), xp.where(tick, 0.0 * c1, c1),
                      xp.where(tick, dc, st.last))


def trend_preview(st: TrendState, r: Any, n: int, s: TrendSettings, max_step: Any, lo: Any, hi: Any,
                  xp: Any) -> list[Any]:
    """[r̂_{k+1}, …, r̂_{k+n}] [rad]: the shaped reference predicted from the state after
    :func:`trend_step` of period k and the shaped r_k; α̂ within [lo, hi]."""
    c, inc, a, rh = st.count, st.rate, st.alpha, r
    out = []
    for _ in range(n):
        c = c + 1.0
        tick = c >= s.ecu_periods
        c = xp.where(tick, 0.0 * c, c)
        inc = xp.where(tick, inc * s.damping, inc)
        a = xp.where(tick, xp.clip(a + inc, lo, hi), a)
        rh = rh + xp.clip(a - rh, -max_step, max_step)
        out.append(rh)
    return out


def _concrete(v: Any) -> bool:
    """A Python/NumPy number (checked), not a JAX tracer."""
    return isinstance(v, (int, float)) or (type(v).__module__ == "numpy" and getattr(v, "ndim", 1) == 0)
