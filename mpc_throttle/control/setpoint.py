"""The setpoint limit of the throttle task: α_ref rate-limited at the control period.

An ECU without torque-rate shaping moves α_ref by tens of degrees within one 10 ms period at
tip-ins and gear shifts (104 jumps over 20° in a WLTC, up to 54°).  No throttle follows that (the
10→80° time-optimal move takes 80 ms), so production throttle tasks limit the setpoint gradient.
The recursion, at the throttle-task period h:

    r_k = r_{k−1} + clip(α_k − r_{k−1}, ±rate·h),   r_0 = α_0

:func:`shape_step` is one period of it (pure, for ``jax.numpy`` or plain floats: the drive chain
and the Pi loop run it inside their loops), :func:`shape_reference` the whole trace (one compiled
scan per array shape, the limit an argument).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["DEFAULT_REF_RATE_DEG_S", "shape_step", "shape_step_py", "shape_reference"]

#: Setpoint gradient limit of the throttle task [°/s].  Every preset holds 400 °/s at wide open
#: with 50–61 % duty (a third of its top speed), which leaves the rest for acceleration and
#: feedback; an ECU's α_ref jumps by up to 54° in one 10 ms period.
DEFAULT_REF_RATE_DEG_S = 400.0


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
