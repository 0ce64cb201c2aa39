"""The closed loop on the smooth model, differentiable in the law's settings.

One control period, as the kernel's (:func:`benchmarks.loop.kernel.control_period`) but on the
smooth model (:func:`mpc_throttle.model.smooth.smooth_step`, Coulomb friction as T_c·tanh(ω/ε_ω),
softplus spring kinks) so that ``jax.grad`` sees through it:

    (state, u_k) = law.step(state, r_k, y_k[, target=α_k])
    x(t_k + h·(m − a)) = RK4 substeps of the smooth model, u_k held;  y_k+1 = θ there
    x(t_k+1)           = the remaining a substeps

(m substeps per period, a of them between the sensor sample and the next control instant: the
ADS1115's conversion age, as in the kernel).  No sensor noise or quantisation: the gradient is of
the deterministic loop, the exact plant with the sensor chain validates it (:mod:`.tuner`).

The scan runs in chunks of ``chunk`` periods under ``jax.checkpoint``: reverse mode keeps the
carry at each chunk boundary and recomputes a chunk's inside on the way back, so memory grows with
n/chunk + chunk, not n (a 300 s window is 150,000 periods).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from benchmarks.loop.kernel import strong_types
from mpc_throttle._jax import jax, jnp
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.smooth import SmoothSettings, smooth_step
from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["SmoothLoop", "rollout", "pad_windows"]


class SmoothLoop(NamedTuple):
    """Settings of the smooth closed loop.

    dt: control period [s]; substeps: RK4 substeps per period (5 → 0.4 ms, inside RK4's stability
    for the friction's tanh slope T_c/(ε_ω·J) ≈ 2,700 1/s); age_substeps: substeps between the
    sample and the next control instant (3 of 5 at 500 Hz = 1.2 ms, the kernel's default age);
    smooth: the smoothing widths; chunk: periods per checkpointed chunk.
    """

    dt: float = CONTROL_PERIOD_S
    substeps: int = 5
    age_substeps: int = 3
    smooth: SmoothSettings = SmoothSettings()
    chunk: int = 250


def pad_windows(r: np.ndarray, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """Pad (lanes, n) to a multiple of chunk by holding the last sample; returns (padded, mask)."""
    r = np.asarray(r, dtype=float)
    n = r.shape[-1]
    n_pad = -(-n // chunk) * chunk
    mask = np.zeros(r.shape[:-1] + (n_pad,))
    mask[..., :n] = 1.0
    if n_pad > n:
        r = np.concatenate([r, np.repeat(r[..., -1:], n_pad - n, axis=-1)], axis=-1)
    return r, mask


def rollout(law: Any, p_ctrl: ThrottleParams, p_plant: ThrottleParams, r: Any, target: Any, s: SmoothLoop,
            theta0: Any = None) -> tuple[Any, Any]:
    """One lane: (θ at each control instant [rad], u [%]), each (n,); n a multiple of ``s.chunk``.

    The plant starts at rest at ``theta0`` (default r[0]), the law on (r[0], θ0).  ``target``:
    the α_ref the setpoint limit heads to (the law's preview), or None.
    """
    n = r.shape[0]
    if n % s.chunk:
        raise ValueError(f"the window of {n} periods is not a multiple of the chunk {s.chunk} (use pad_windows)")
    th0 = r[0] if theta0 is None else theta0
    h = s.dt / s.substeps
    m1, m2 = s.substeps - s.age_substeps, s.age_substeps
    cs0 = strong_types(law.init(p_ctrl, th0, r[0]))
    x0 = jnp.stack([jnp.asarray(th0, dtype=float), jnp.asarray(0.0)])

    def period(carry, xs):
        cs, x, y = carry
        if target is None:
            cs, u = law.step(cs, xs, y)
        else:
            cs, u = law.step(cs, xs[0], y, target=xs[1])
        x_mid = smooth_step(p_plant, x, u, h * m1, m1, s.smooth)
        x1 = smooth_step(p_plant, x_mid, u, h * m2, m2, s.smooth) if m2 else x_mid
        return (cs, x1, x_mid[0]), (x[0], u)

    @jax.checkpoint
    def chunk(carry, xs):
        return jax.lax.scan(period, carry, xs)

    xs = r if target is None else jnp.stack([r, target], axis=-1)
    xs = xs.reshape(n // s.chunk, s.chunk, *xs.shape[1:])
    _, (theta, u) = jax.lax.scan(chunk, (cs0, x0, jnp.asarray(th0, dtype=float)), xs)
    return theta.reshape(n), u.reshape(n)
