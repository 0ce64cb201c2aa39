"""Cycle runs: a batch of closed loops over reference traces on the kernel of :mod:`.kernel`.

Each lane is a reference (a cycle's α_ref), a plant (the throttle under test) and the parameters
the controller is built from (its calibration); the true plant may drift during the run,
p(t) = p_a + w_k·(p_b − p_a) (aging, a friction step, heat).  Noise is standard normal per sensor,
drawn once per reference and shared by every controller (common random numbers: differences
between controllers are not noise).  Lanes run under ``vmap`` in fixed-length chunks
(:func:`.kernel.run_chunked`), so one compiled function serves every cycle length (padded).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from benchmarks.loop.kernel import (
    LoopSettings,
    close_block,
    control_period,
    has_block_form,
    init_lanes,
    run_chunked,
)
from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.base import Estimator
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.plant import PlantState, pack

__all__ = ["LoopSettings", "LoopInputs", "LoopResult", "run_loops", "interpolate_params"]


class LoopInputs(NamedTuple):
    """Per-lane inputs (arrays with a leading batch axis when batched)."""

    r: Any  # (n,) reference [rad]
    w: Any  # (n,) drift weight in [0, 1]: p(t) = p_a + w·(p_b − p_a)
    noise: Any  # (n, 2) standard-normal sensor noise
    #: (n,) the target α_ref [rad] the setpoint limit heads to, passed as ``law.step(..., target=)``
    #: (the preview of the shaped reference); None: laws get (r, y) only
    target: Any = None


class LoopResult(NamedTuple):
    theta: np.ndarray  # (batch, n) true plate angle at each control instant [rad]
    y: np.ndarray  # (batch, n) measured angle [rad]
    u: np.ndarray  # (batch, n) duty [%]
    published: np.ndarray | None = None  # (batch, chunks, 7) estimator's published figures after each chunk
    published_k: np.ndarray | None = None  # (chunks,) control periods done at those instants
    law_state: Any = None  # the law's state at the end of the run (leading lane axis): what it learnt
    est_state: Any = None  # the estimator's state at the end (leading lane axis), None without one


def interpolate_params(a: ThrottleParams, b: ThrottleParams, w: Any) -> ThrottleParams:
    """p = a + w·(b − a), field by field (w = 0: a, w = 1: b)."""
    return jax.tree.map(lambda x, y: x + w * (y - x), a, b)


def run_loops(
    law: Any,
    p_ctrl: ThrottleParams,
    p_a: ThrottleParams,
    p_b: ThrottleParams,
    inputs: LoopInputs,
    settings: LoopSettings = LoopSettings(),
    adapt: Estimator | None = None,
    progress: Callable[[int], None] | None = None,
    per_step: bool = False,
    theta0: Any = None,
    compiled: dict | None = None,
) -> LoopResult:
    """Run a batch of closed loops (leading axis of every input = lanes) for len(r) periods.

    The controller starts at rest on the first reference sample with the parameters ``p_ctrl``
    (batched or shared); the plant starts at rest at ``theta0`` [rad] (per lane or shared;
    default r[0]), and the first reading is that angle.  ``progress(k)`` is called with the number
    of periods done in each lane after every chunk.

    With an ``adapt`` (:class:`mpc_throttle.control.base.Estimator`) and a chunk (``settings.chunk``,
    or the run's length if shorter) that is a multiple of its ``period``, the loop runs in
    publication blocks (:func:`.kernel.close_block`): the same numbers as the per-step form, several times
    faster.  Otherwise, or with ``per_step=True`` (the reference for tests and benchmarks), the
    estimator's ``step`` runs every period.  ``compiled``: a dict keeping the compiled chunk for
    another run of the same law, settings and shapes (:func:`.kernel.run_chunked`).
    """
    r = np.asarray(inputs.r, dtype=float)
    if r.ndim != 2 or r.shape[1] == 0:
        raise ValueError(f"inputs.r must have shape (lanes, n) with n ≥ 1, got {r.shape}")
    lanes, n = r.shape
    w = np.broadcast_to(np.asarray(inputs.w, dtype=float), (lanes, n))
    noise = np.broadcast_to(np.asarray(inputs.noise, dtype=float), (lanes, n, 2))
    target = None if inputs.target is None else np.broadcast_to(np.asarray(inputs.target, dtype=float), (lanes, n))
    th0 = r[:, 0] if theta0 is None else np.broadcast_to(np.asarray(theta0, dtype=float), (lanes,))
    drift = bool(np.any(w != 0.0))

    def lane_batch(p):
        return p if np.shape(jax.tree.leaves(p)[0]) == (lanes,) else jax.tree.map(
            lambda v: jnp.full((lanes,), v, dtype=float), p)

    pc, pa, pb = lane_batch(p_ctrl), lane_batch(p_a), lane_batch(p_b)
    chunk = min(settings.chunk, n)
    B = int(adapt.period) if has_block_form(adapt) else 0
    use_blocks = bool(B) and chunk % B == 0 and not per_step
    period = control_period(law, settings, adapt, block=use_blocks)

    # carry: (plant state, law state, estimator state, last reading, plant parameters); the
    # parameters are packed once when they do not drift, else p(t) = p_a + w·(p_b − p_a) per period
    def body(carry, xs, _consts):
        x, cstate, est, y, prm = carry
        rk, wk, nz, *tk = xs
        c = pack(interpolate_params(prm[0], prm[1], wk)) if drift else prm
        cstate, est, x1, y1, u, row = period(cstate, est, x, y, c, rk, nz, *tk)
        out = (x.theta, y, u)
        return (x1, cstate, est, y1, prm), (out if row is None else (out, row))

    block = None
    if use_blocks:
        close = close_block(law, adapt)

        def after(carry, outs):
            x, cstate, est, y, prm = carry
            out, rows = outs
            cstate, est = close(cstate, est, rows)
            return (x, cstate, est, y, prm), out

        block = (B, after)
    est0 = adapt.init if adapt is not None else jnp.asarray(0.0)

    def init_lane(pc_, pa_, pb_, r0, t0):
        x0 = PlantState(jnp.asarray(t0, dtype=float), jnp.asarray(0.0))
        prm = (pa_, pb_) if drift else pack(pa_)
        return (x0, law.init(pc_, t0, r0), est0, jnp.asarray(t0, dtype=float), prm)

    carry = init_lanes(init_lane, pc, pa, pb, jnp.asarray(r[:, 0]), jnp.asarray(th0))
    published, published_k = [], []

    def watch(c, k):  # the estimator's published figures after each chunk
        if adapt is not None and hasattr(c[2], "published"):
            published.append(np.asarray(c[2].published))
            published_k.append(k)

    xs = (r, w, noise) if target is None else (r, w, noise, target)
    end, outs = run_chunked(body, carry, xs, chunk=chunk, block=block, progress=progress, watch=watch,
                            compiled=compiled)
    th, yy, uu = outs
    pub = np.stack(published, axis=1) if published else None
    return LoopResult(th, yy, uu, pub, np.asarray(published_k) if published else None, law_state=end[1],
                      est_state=end[2] if adapt is not None else None)
