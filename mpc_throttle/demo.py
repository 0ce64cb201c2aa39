"""A step-response demo on the simulated plant: a PD law with static compensation, in JAX.

The law (a deliberately simple baseline, not one of the project's controllers):

    u = [T_s(r) + T_c·sat(e/e_f)]/K + K_p·e − K_d·ω̂

with the spring/limp-home feed-forward T_s(r)/K of spec eq. 6, a ramped friction feed-forward
(cf. spec eq. 11) and PD gains from pole placement on the compensated plant J·θ̈ + K_fv·θ̇ = K·v:
closed-loop poles at a double root −ω_n give K_p = J·ω_n²/K and K_d = (2·ω_n·J − K_fv)/K.
ω̂ is the backward-difference velocity of the measured angle, low-pass filtered.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from mpc_throttle.model.timing import CONTROL_PERIOD_S

from ._jax import jax, jnp
from .model.params import ThrottleParams
from .model.plant import PlantState, pack, packed_view, spring_packed, step_packed

__all__ = ["PDGains", "pd_gains", "pd_closed_loop", "step_reference", "step_metrics"]


class PDGains(NamedTuple):
    kp: float  # %/rad
    kd: float  # %·s/rad
    e_f: float  # rad, width of the friction feed-forward's sign
    tau_v: float  # s, velocity filter time constant


def pd_gains(p: ThrottleParams, omega_n: float = 70.0) -> PDGains:
    """Gains placing both closed-loop poles of the compensated plant at −ω_n [rad/s]."""
    kp = p.J * omega_n**2 / p.K
    kd = max((2.0 * omega_n * p.J - p.K_fv) / p.K, 0.0)
    return PDGains(kp=kp, kd=kd, e_f=math.radians(0.02), tau_v=0.004)


def pd_closed_loop(p: ThrottleParams, r, gains: PDGains, x0=None, dt: float = CONTROL_PERIOD_S, substeps: int = 10):
    """Closed loop over the reference samples r [rad]: returns (θ, u) arrays, one per period."""
    x0 = PlantState(p.theta_lh, 0.0) if x0 is None else x0
    alpha = dt / (gains.tau_v + dt)
    c = pack(p)  # one loop operand instead of twelve (see mpc_throttle.model.plant.pack)
    inv_K = 1.0 / p.K  # a division inside the loop body would split XLA's fused kernel

    def body(carry, rk):
        x, y_prev, w = carry
        q = packed_view(c)
        y = x.theta
        w = w + alpha * ((y - y_prev) / dt - w)
        e = rk - y
        u = (spring_packed(q, rk) + q.T_c * jnp.clip(e * (1.0 / gains.e_f), -1.0, 1.0)) * inv_K
        u = jnp.clip(u + gains.kp * e - gains.kd * w, -100.0, 100.0)
        x1 = step_packed(c, x, u, dt, substeps)
        return (x1, y, w), (x1.theta, u)

    init = (PlantState(jnp.asarray(x0[0], float), jnp.asarray(x0[1], float)), jnp.asarray(x0[0], float), 0.0)
    # unroll=2: two periods per loop iteration halve the while-loop overhead on XLA:CPU (≈1.6x)
    _, (theta, u) = jax.lax.scan(body, init, jnp.asarray(r, float), unroll=2)
    return theta, u


def step_reference(steps_deg: list[tuple[float, float]], hold: float = 0.6, dt: float = CONTROL_PERIOD_S) -> np.ndarray:
    """A reference [rad] of consecutive held steps: ``[(from_deg, to_deg), …]`` each as pre-hold + hold."""
    n = int(round(hold / dt))
    parts = [np.r_[np.full(n, math.radians(a)), np.full(n, math.radians(b))] for a, b in steps_deg]
    return np.concatenate(parts)


def step_metrics(theta: np.ndarray, target: float, start: float, dt: float = CONTROL_PERIOD_S,
                 band: float = math.radians(0.1)) -> dict[str, float]:
    """Settle time into ±band (and staying there), overshoot [°] and final error [°] of one step."""
    err = theta - target
    outside = np.nonzero(np.abs(err) > band)[0]
    settle = (outside[-1] + 1) * dt if outside.size else 0.0
    if outside.size and outside[-1] == len(theta) - 1:
        settle = float("inf")
    direction = math.copysign(1.0, target - start)
    overshoot = max(0.0, float(np.max(direction * err)))
    return {"settle_ms": settle * 1e3, "overshoot_deg": math.degrees(overshoot),
            "final_error_deg": math.degrees(float(abs(err[-1])))}
