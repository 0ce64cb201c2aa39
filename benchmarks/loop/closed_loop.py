"""The benchmark closed loop in JAX: any controller law, the exact plant, the sensor chain.

One control period k (500 Hz by default):

    y_k = measure(θ(t_k − age))            both potentiometers → ADS1115 codes + noise → calibrated mean
    (state, u_k) = law.step(state, r_k, y_k)              (or step(state, r_k, y_k, target=α_k): the
                                                          preview of the shaped reference, LoopInputs.target)
    plant: u_k held over [t_k, t_k+1] (ZOH), ``substeps`` exact substeps, with the *true*
           parameters p(t) = p_a + w_k·(p_b − p_a)   (drift scenarios: aging, a friction step, heat)

The sensor sample is taken ``age_substeps`` substeps before the next control instant, so it is
1.2 ms old by default: the mean conversion age of an ADS1115 in continuous mode at 860 SPS
(:func:`mpc_throttle.model.sensors.conversion_age`).  Noise is standard normal per sensor, drawn
once per reference and shared by every controller (common random numbers: differences between
controllers are not noise).

The scan runs in fixed-length chunks, so one compiled function serves every cycle length (padded)
and the progress bar advances per chunk; batches (cycles × throttles) run under ``vmap``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from mpc_throttle._jax import jax, jnp
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.plant import PlantState, step
from mpc_throttle.model.sensors import ADS1115, DEFAULT_SENSORS, SensorPair, measure_angle
from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["LoopSettings", "LoopInputs", "LoopResult", "run_loops", "interpolate_params", "Adaptation"]


@dataclass(frozen=True)
class LoopSettings:
    """Settings of the benchmark loop.

    Attributes:
        dt: control period [s].  substeps: exact-plant substeps per period (10 → 5 kHz).
        age_substeps: substeps between the sensor sample and the next control instant (6 of 10
            at 500 Hz = 1.2 ms, the ADS1115's mean conversion age at 860 SPS).
        noise: add the ADC's noise (seeded) to both sensors.
        adc, sensors: the sensor chain (mpc_throttle.model.sensors).
        chunk: control periods per compiled scan chunk.
    """

    dt: float = CONTROL_PERIOD_S
    substeps: int = 10
    age_substeps: int = 6
    noise: bool = True
    adc: ADS1115 = field(default_factory=ADS1115)
    sensors: SensorPair = DEFAULT_SENSORS
    chunk: int = 5000

    def __post_init__(self) -> None:
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be a positive int, got {self.substeps!r}")
        if not (isinstance(self.age_substeps, int) and 0 <= self.age_substeps < self.substeps):
            raise ValueError(f"age_substeps must be an int in [0, substeps), got {self.age_substeps!r}")
        if not (isinstance(self.chunk, int) and self.chunk >= 1):
            raise ValueError(f"chunk must be a positive int, got {self.chunk!r}")


class LoopInputs(NamedTuple):
    """Per-lane inputs (arrays with a leading batch axis when batched)."""

    r: Any  # (n,) reference [rad]
    w: Any  # (n,) drift weight in [0, 1]: p(t) = p_a + w·(p_b − p_a)
    noise: Any  # (n, 2) standard-normal sensor noise
    #: (n,) the target α_ref [rad] the setpoint limit heads to, passed as ``law.step(..., target=)``
    #: (the preview of the shaped reference); None: laws get (r, y) only
    target: Any = None


class Adaptation(NamedTuple):
    """An online estimator inside the loop: ``step(est, u, y) -> (est, params, publish)``.

    ``init`` is the estimator's state; ``step`` returns (new state, proposed ThrottleParams, a
    boolean "publish now"); the loop passes published parameters to ``law.set_params``.

    Optional block form (:class:`identification.online_jax.JaxEstimator` has it): the estimator
    publishes only at the last sample of every block of ``period`` samples counted from the start;
    ``sample(est, u, y) -> (est, row)`` is its per-sample part and ``close(est, rows) -> (est,
    params, publish)`` finishes a block (rows stacked over the block).  With it, and a chunk that
    is a multiple of ``period``, the loop runs blocks: ``period`` control periods, then one
    ``close`` and at most one ``law.set_params`` (see :func:`run_loops`).
    """

    init: Any
    step: Callable[[Any, Any, Any], tuple[Any, ThrottleParams, Any]]
    period: int | None = None
    sample: Callable[[Any, Any, Any], tuple[Any, Any]] | None = None
    close: Callable[[Any, Any], tuple[Any, ThrottleParams, Any]] | None = None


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


def _plant_period(s: LoopSettings, p, x, u, nz):
    """ZOH u over one period on the exact plant; the sensor sample ``age_substeps`` before its end."""
    age, h = s.age_substeps, s.dt / s.substeps
    x_mid = step(p, x, u, h * (s.substeps - age), s.substeps - age)
    y_next = measure_angle(x_mid.theta, nz if s.noise else 0.0, s.sensors, s.adc, xp=jnp)
    x1 = step(p, x_mid, u, h * age, age) if age > 0 else x_mid
    return x1, y_next


def _loop_step(law, s: LoopSettings, adapt: Adaptation | None):
    """One control period (scan body).  With ``adapt`` the estimator's ``step`` runs every period
    and its publications reach ``law.set_params`` at once (the per-step form; the block form of
    :func:`_block_step` is the same loop, cheaper)."""

    def body(carry, xs):
        x, cstate, est, y, p_a, p_b = carry
        r, w, nz, *a = xs
        cstate, u = law.step(cstate, r, y, target=a[0]) if a else law.step(cstate, r, y)
        if adapt is not None:
            est, p_new, publish = adapt.step(est, u, y)
            cstate = jax.lax.cond(publish, lambda c: law.set_params(c, p_new), lambda c: c, cstate)
        x1, y_next = _plant_period(s, interpolate_params(p_a, p_b, w), x, u, nz)
        return (x1, cstate, est, y_next, p_a, p_b), (x.theta, y, u)

    return body


def _block_step(law, s: LoopSettings, adapt: Adaptation):
    """One publication block of ``adapt.period`` control periods (scan body over blocks).

    The estimator publishes only at a block's last period, and there the per-step form applies the
    parameters after ``law.step`` — they first act at the next period, the first of the next
    block.  So running the block with ``adapt.sample`` and then ``adapt.close`` and one
    ``law.set_params`` gives the per-step form's numbers, while the costly parts (the estimator's
    RLS and offer, the law's re-tuning) run once per block instead of every period, which matters
    under ``vmap``, where ``lax.cond`` evaluates both branches.
    """

    def period(carry, xs):
        x, cstate, est, y, p_a, p_b = carry
        r, w, nz, *a = xs
        cstate, u = law.step(cstate, r, y, target=a[0]) if a else law.step(cstate, r, y)
        est, row = adapt.sample(est, u, y)
        x1, y_next = _plant_period(s, interpolate_params(p_a, p_b, w), x, u, nz)
        return (x1, cstate, est, y_next, p_a, p_b), ((x.theta, y, u), row)

    def block(carry, xs):
        carry, (out, rows) = jax.lax.scan(period, carry, xs)
        x, cstate, est, y, p_a, p_b = carry
        est, p_new, publish = adapt.close(est, rows)
        cstate = jax.lax.cond(publish, lambda c: law.set_params(c, p_new), lambda c: c, cstate)
        return (x, cstate, est, y, p_a, p_b), out

    return block


def _has_block_form(adapt: Any) -> bool:
    return (adapt is not None and getattr(adapt, "period", None) is not None
            and getattr(adapt, "sample", None) is not None and getattr(adapt, "close", None) is not None)


def run_loops(
    law: Any,
    p_ctrl: ThrottleParams,
    p_a: ThrottleParams,
    p_b: ThrottleParams,
    inputs: LoopInputs,
    settings: LoopSettings = LoopSettings(),
    adapt: Adaptation | None = None,
    progress: Callable[[int], None] | None = None,
    per_step: bool = False,
) -> LoopResult:
    """Run a batch of closed loops (leading axis of every input = lanes) for len(r) periods.

    The controller starts at rest on the first reference sample with the parameters ``p_ctrl``
    (batched or shared); the plant starts at rest at r[0].  ``progress(k)`` is called with the
    number of periods done in each lane after every chunk.

    With an ``adapt`` that has the block form (:class:`Adaptation`) and a chunk (``settings.chunk``,
    or the run's length if shorter) that is a multiple of its ``period``, the loop runs in
    publication blocks (:func:`_block_step`): the same numbers as the per-step form, several times
    faster.  Otherwise, or with ``per_step=True`` (the reference for tests and benchmarks), the
    estimator's ``step`` runs every period.
    """
    r = np.asarray(inputs.r, dtype=float)
    if r.ndim != 2:
        raise ValueError(f"inputs.r must have shape (lanes, n), got {r.shape}")
    lanes, n = r.shape
    w = np.broadcast_to(np.asarray(inputs.w, dtype=float), (lanes, n))
    noise = np.broadcast_to(np.asarray(inputs.noise, dtype=float), (lanes, n, 2))
    target = None if inputs.target is None else np.broadcast_to(np.asarray(inputs.target, dtype=float), (lanes, n))
    chunk = min(settings.chunk, n)
    n_pad = -(-n // chunk) * chunk
    pad = n_pad - n
    if pad:
        r = np.concatenate([r, np.repeat(r[:, -1:], pad, axis=1)], axis=1)
        if target is not None:
            target = np.concatenate([target, np.repeat(target[:, -1:], pad, axis=1)], axis=1)
        w = np.concatenate([w, np.repeat(w[:, -1:], pad, axis=1)], axis=1)
        noise = np.concatenate([noise, np.zeros((lanes, pad, 2))], axis=1)

    def _lane_batch(p):
        return p if np.shape(jax.tree.leaves(p)[0]) == (lanes,) else jax.tree.map(
            lambda v: jnp.full((lanes,), v, dtype=float), p)

    pc, pa, pb = _lane_batch(p_ctrl), _lane_batch(p_a), _lane_batch(p_b)
    B = int(adapt.period) if _has_block_form(adapt) else 0
    if B and chunk % B == 0 and not per_step:
        block = _block_step(law, settings, adapt)

        def scan_chunk(c, xs):  # (chunk, …) → (chunk/B, B, …): blocks of one publication period
            c, out = jax.lax.scan(block, c, jax.tree.map(lambda a: a.reshape(chunk // B, B, *a.shape[1:]), xs))
            return c, jax.tree.map(lambda a: a.reshape(chunk, *a.shape[2:]), out)
    else:
        body = _loop_step(law, settings, adapt)

        def scan_chunk(c, xs):
            return jax.lax.scan(body, c, xs)
    est0 = adapt.init if adapt is not None else jnp.asarray(0.0)

    def init_lane(pc_, pa_, pb_, r0):
        x0 = PlantState(jnp.asarray(r0, dtype=float), jnp.asarray(0.0))
        return (x0, law.init(pc_, r0, r0), est0, jnp.asarray(r0, dtype=float), pa_, pb_)

    carry = jax.jit(jax.vmap(init_lane))(pc, pa, pb, jnp.asarray(r[:, 0]))
    # Without weak types (law.init and the plant's ω₀ have some): the scan's output carry has none,
    # so with them the second chunk would compile the loop a second time.
    carry = jax.tree.map(lambda a: jnp.asarray(a, dtype=a.dtype), carry)
    run_chunk = jax.jit(jax.vmap(scan_chunk))
    out_th, out_y, out_u = (np.empty((lanes, n_pad)) for _ in range(3))
    published, published_k = [], []
    for k0 in range(0, n_pad, chunk):
        xs = (jnp.asarray(r[:, k0:k0 + chunk]), jnp.asarray(w[:, k0:k0 + chunk]),
              jnp.asarray(noise[:, k0:k0 + chunk]))
        if target is not None:
            xs = (*xs, jnp.asarray(target[:, k0:k0 + chunk]))
        carry, (th, yy, uu) = run_chunk(carry, xs)
        out_th[:, k0:k0 + chunk] = np.asarray(th)
        out_y[:, k0:k0 + chunk] = np.asarray(yy)
        out_u[:, k0:k0 + chunk] = np.asarray(uu)
        if adapt is not None and hasattr(carry[2], "published"):
            published.append(np.asarray(carry[2].published))
            published_k.append(min(k0 + chunk, n))
        if progress is not None:
            progress(min(k0 + chunk, n))
    pub = np.stack(published, axis=1) if published else None
    return LoopResult(out_th[:, :n], out_y[:, :n], out_u[:, :n], pub,
                      np.asarray(published_k) if published else None, law_state=carry[1],
                      est_state=carry[2] if adapt is not None else None)
