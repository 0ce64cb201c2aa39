"""The closed-loop kernel: controller, plant, sensors, reference → trace, written once.

Every closed-loop run of the benchmarks stands on the two pieces here:

* :func:`control_period`: one control period k of the throttle loop,

      (state, u_k) = law.step(state, r_k, y_k)    (or step(..., target=α_k): the preview of laws
                                                   that take it, catalogue ``preview``)
      plant: u_k held over [t_k, t_k+1] (ZOH), ``substeps`` exact substeps (packed parameters)
      y_k+1 = measure(θ(t_k+1 − age))      both potentiometers → ADS1115 codes + noise → mean

  with an optional online estimator (:class:`mpc_throttle.control.base.Estimator`) whose publications reach the law's
  bumpless ``set_params``.  The sensor sample is taken ``age_substeps`` substeps before the next
  control instant (1.2 ms by default: the mean conversion age of an ADS1115 in continuous mode at
  860 SPS, :func:`mpc_throttle.model.sensors.conversion_age`); ``ideal_sensor`` reads the exact
  angle instead.
* :func:`run_chunked`: the chunked scan.  The time axis is cut into chunks of one fixed length (the
  last one padded), so one compiled function serves every run length; lanes (cycles × throttles ×
  controllers' calibrations) run under ``vmap``; optional publication blocks (the estimator's
  costly part once per block, not per period); per-chunk progress.

The cycle runs (:mod:`.closed_loop`), the coupled vehicle runs (:mod:`.coupled`, the period inside
the drive chain of :mod:`benchmarks.vehicle.drive_sim`), the step suite (:mod:`.steps`), the
sensitivity study and the fleet call these.  Parameters (the calibration the law is built from,
the plant's true parameters) are arguments (pytrees with a lane axis), never constants of the
compiled function, so one compile serves every throttle.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.base import Estimator
from mpc_throttle.model.plant import PlantState, step_packed
from mpc_throttle.model.sensors import ADS1115, DEFAULT_SENSORS, SensorPair, measure_angle
from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["LoopSettings", "has_block_form", "plant_period", "control_period", "run_chunked",
           "strong_types", "init_lanes", "SHARED_MIN_SIZE", "COMPILE_SECONDS"]


@dataclass(frozen=True)
class LoopSettings:
    """Settings of the throttle loop.

    Attributes:
        dt: control period [s].  substeps: exact-plant substeps per period (10 → 5 kHz).
        age_substeps: substeps between the sensor sample and the next control instant (6 of 10
            at 500 Hz = 1.2 ms, the ADS1115's mean conversion age at 860 SPS).
        noise: add the ADC's noise (seeded) to both sensors.
        ideal_sensor: the law reads the exact plate angle (no sensor chain, no noise).
        adc, sensors: the sensor chain (mpc_throttle.model.sensors).
        chunk: control periods per compiled scan chunk.
    """

    dt: float = CONTROL_PERIOD_S
    substeps: int = 10
    age_substeps: int = 6
    noise: bool = True
    ideal_sensor: bool = False
    adc: ADS1115 = field(default_factory=ADS1115)
    sensors: SensorPair = DEFAULT_SENSORS
    chunk: int = 5000

    @property
    def sample_age_s(self) -> float:
        """Age of the angle sample at the control instant [s] (what an online estimator corrects for)."""
        return self.dt * self.age_substeps / self.substeps

    def __post_init__(self) -> None:
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be a positive int, got {self.substeps!r}")
        if not (isinstance(self.age_substeps, int) and 0 <= self.age_substeps < self.substeps):
            raise ValueError(f"age_substeps must be an int in [0, substeps), got {self.age_substeps!r}")
        if not (isinstance(self.chunk, int) and self.chunk >= 1):
            raise ValueError(f"chunk must be a positive int, got {self.chunk!r}")
        if not (np.isfinite(self.dt) and 0 < self.dt <= 0.1):
            raise ValueError(f"dt must be a control period in (0, 0.1] s, got {self.dt!r}")


def has_block_form(adapt: Any) -> bool:
    """The estimator has ``period``, ``sample`` and ``close`` (see :class:`mpc_throttle.control.base.Estimator`)."""
    return (adapt is not None and getattr(adapt, "period", None) is not None
            and getattr(adapt, "sample", None) is not None and getattr(adapt, "close", None) is not None)


def plant_period(s: LoopSettings, c: jax.Array, x: PlantState, u: Any, nz: Any) -> tuple[PlantState, Any]:
    """ZOH u [%] over one period on the exact plant (packed parameters ``c``); returns the state at
    the next control instant and the sensor reading taken ``age_substeps`` before it [rad]."""
    age, h = s.age_substeps, s.dt / s.substeps
    x_mid = step_packed(c, x, u, h * (s.substeps - age), s.substeps - age)
    if s.ideal_sensor:
        y_next = x_mid.theta
    else:
        y_next = measure_angle(x_mid.theta, nz if s.noise else 0.0, s.sensors, s.adc, xp=jnp)
    x1 = step_packed(c, x_mid, u, h * age, age) if age > 0 else x_mid
    return x1, y_next


def control_period(law: Any, s: LoopSettings, adapt: Estimator | None = None, block: bool = False):
    """One control period: ``period(cstate, est, x, y, c, r, nz[, target]) -> (cstate, est, x1, y1, u, row)``.

    ``c``: the plant's packed parameters (:func:`mpc_throttle.model.plant.pack`) for this period;
    ``nz``: the two sensors' standard-normal noise; ``target``: the α_ref the setpoint limit heads
    to, for laws that take a preview (``law.step(..., target=)``).  Without ``adapt``, est passes through and row
    is None; with it, the estimator's ``step`` runs and its publications reach ``law.set_params``
    at once; with ``block=True`` its per-sample part runs and ``row`` is the sample's row for the
    block's ``close`` (see :func:`close_block`).
    """
    if block and not has_block_form(adapt):
        raise ValueError("block=True needs an estimator with the block form (period, sample, close)")

    def period(cstate, est, x, y, c, r, nz, target=None):
        cstate, u = law.step(cstate, r, y) if target is None else law.step(cstate, r, y, target=target)
        row = None
        if block:
            est, row = adapt.sample(est, u, y)
        elif adapt is not None:
            est, p_new, publish = adapt.step(est, u, y)
            cstate = jax.lax.cond(publish, lambda cs: law.set_params(cs, p_new), lambda cs: cs, cstate)
        x1, y1 = plant_period(s, c, x, u, nz)
        return cstate, est, x1, y1, u, row

    return period


def close_block(law: Any, adapt: Estimator):
    """After a block of ``adapt.period`` periods: ``close(cstate, est, rows) -> (cstate, est)``, the
    estimator's RLS and offer on the block's rows and at most one ``law.set_params``."""

    def close(cstate, est, rows):
        est, p_new, publish = adapt.close(est, rows)
        cstate = jax.lax.cond(publish, lambda cs: law.set_params(cs, p_new), lambda cs: cs, cstate)
        return cstate, est

    return close


def strong_types(tree: Any) -> Any:
    """The pytree without weak types: a scan's output carry has none, so an input carry with some
    (``law.init``'s Python floats, the plant's ω₀) would compile the chunk a second time."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype=jnp.result_type(a)), tree)


def _pad_time(a: np.ndarray, n_pad: int, axis: int) -> np.ndarray:
    """Pad the time axis to n_pad by repeating the last sample (a held reference, a held input)."""
    pad = n_pad - a.shape[axis]
    if pad == 0:
        return a
    last = np.take(a, [-1], axis=axis)
    return np.concatenate([a, np.repeat(last, pad, axis=axis)], axis=axis)


def run_chunked(
    body: Callable[[Any, Any, Any], tuple[Any, Any]],
    carry: Any,
    xs: Any,
    consts: Any = None,
    *,
    chunk: int,
    batched: bool = True,
    block: tuple[int, Callable[[Any, Any], tuple[Any, Any]]] | None = None,
    progress: Callable[[int], None] | None = None,
    watch: Callable[[Any, int], None] | None = None,
    compiled: dict | None = None,
    unroll: int = 1,
) -> tuple[Any, Any]:
    """The chunked scan of ``body(carry, x, consts) -> (carry, out)`` over the time axis of ``xs``.

    Args:
        body: one step (one control period, or one chain step of the drive model).
        carry: the initial carry (leading lane axis when ``batched``).
        xs: pytree of per-step inputs, arrays of shape (lanes, n, …) when batched, else (n, …).
        consts: pytree handed to every step unbatched and unscanned (e.g. a noise table shared by
            all lanes): an argument of the compiled function, not a constant folded into it.
        chunk: steps per compiled chunk; the time axis is padded (last sample held) to a multiple.
        block: ``(b, after)``: scan blocks of b steps and then ``after(carry, outs) -> (carry,
            outs)`` (outs stacked over the block); b must divide ``chunk``.
        progress: called with the number of steps done (≤ n) after each chunk.
        watch: called with the carry and the number of steps done after each chunk.
        unroll: scan unroll factor of the per-step scan (XLA's loop overhead against compile time).
        compiled: a dict in which the compiled chunk is kept under ``"run"`` (callers that run the
            same body again, e.g. an ideal-throttle run per cycle set, pass the same dict).

    Returns:
        (final carry, outputs cut to n steps: arrays (lanes, n, …) when batched, else (n, …)).
    """
    if not (isinstance(unroll, int) and unroll >= 1):
        raise ValueError(f"unroll must be a positive integer, got {unroll!r}")
    axis = 1 if batched else 0
    leaves = jax.tree.leaves(xs)
    if not leaves:
        raise ValueError("xs must hold at least one array with a time axis")
    n = int(np.shape(leaves[0])[axis])
    if n == 0:
        raise ValueError("xs has no time steps")
    chunk = int(min(chunk, n)) if block is None else int(chunk)
    if block is not None and chunk % int(block[0]):
        raise ValueError(f"a block of {block[0]} steps does not divide the chunk of {chunk}")
    n_chunks = -(-n // chunk)
    n_pad = n_chunks * chunk
    xs = jax.tree.map(lambda a: _pad_time(np.asarray(a), n_pad, axis), xs)

    run = (compiled or {}).get("run")
    shared = (compiled or {}).get("shared")
    if run is None:
        if block is None:
            def scan_chunk(c, x, k):
                return jax.lax.scan(lambda cc, xx: body(cc, xx, k), c, x, unroll=unroll)
        else:
            b, after = int(block[0]), block[1]

            def one_block(c, x, k):
                c, out = jax.lax.scan(lambda cc, xx: body(cc, xx, k), c, x, unroll=unroll)
                return after(c, out)

            def scan_chunk(c, x, k):
                xb = jax.tree.map(lambda a: a.reshape(chunk // b, b, *a.shape[1:]), x)
                c, out = jax.lax.scan(lambda cc, xx: one_block(cc, xx, k), c, xb)
                return c, jax.tree.map(lambda a: a.reshape(chunk, *a.shape[2:]), out)

        def make(shared):
            if shared is None:
                return jax.jit(jax.vmap(scan_chunk, in_axes=(0, 0, None)) if batched else scan_chunk)
            axes = jax.tree.unflatten(jax.tree.structure(carry), [None if s_ else 0 for s_ in shared])
            return jax.jit(jax.vmap(scan_chunk, in_axes=(axes, 0, None), out_axes=(axes, 0)))

        shared = _shared_leaves(carry) if batched else None
        run = make(shared)

    lanes = int(np.shape(leaves[0])[0]) if batched else 0
    full_carry = carry
    if shared is not None:  # one copy of the lane-invariant leaves (e.g. an explicit MPC table)
        flat, tdef = jax.tree.flatten(carry)
        carry = jax.tree.unflatten(tdef, [a[0] if s_ else a for a, s_ in zip(flat, shared)])
    carry = strong_types(carry)
    exe = (compiled or {}).get("exe")
    if exe is None:  # trace and compile (or load from the persistent cache) ahead of the first chunk, timed
        t0 = time.perf_counter()
        x0 = jax.tree.map(lambda a: jnp.asarray(a[:, :chunk] if batched else a[:chunk]), xs)
        try:
            exe = run.lower(carry, x0, consts).compile()
        except ValueError:
            if shared is None:
                raise
            # a candidate leaf the step changes lane by lane: every leaf batched after all
            shared, run = None, make(None)
            carry = strong_types(jax.tree.map(jnp.asarray, full_carry))
            exe = run.lower(carry, x0, consts).compile()
        COMPILE_SECONDS[0] += time.perf_counter() - t0
        if compiled is not None:
            compiled["run"], compiled["shared"], compiled["exe"] = run, shared, exe
    outs: Any = None
    for j in range(n_chunks):
        sl = slice(j * chunk, (j + 1) * chunk)
        x = jax.tree.map(lambda a, sl=sl: jnp.asarray(a[:, sl] if batched else a[sl]), xs)
        carry, out = exe(carry, x, consts)
        out = jax.tree.map(np.asarray, out)
        if outs is None:
            outs = jax.tree.map(lambda a: np.empty((*a.shape[:axis], n_pad, *a.shape[axis + 1:]), a.dtype), out)

        def put(dst, src, sl=sl):
            if batched:
                dst[:, sl] = src
            else:
                dst[sl] = src

        jax.tree.map(put, outs, out)
        if watch is not None:
            watch(carry, min((j + 1) * chunk, n))
        if progress is not None:
            progress(min((j + 1) * chunk, n))
    outs = jax.tree.map(lambda a: a[:, :n] if batched else a[:n], outs)
    if shared is not None:  # the lane axis back, as a view (no copies)
        flat, tdef = jax.tree.flatten(carry)
        carry = jax.tree.unflatten(tdef, [np.broadcast_to(np.asarray(a), (lanes, *np.shape(a))) if s_ else a
                                          for a, s_ in zip(flat, shared)])
    return carry, outs


def init_lanes(fn: Callable[..., Any], *args: Any) -> Any:
    """``jax.vmap(fn)(*args)`` (lane axis first), with every large output leaf that does not depend
    on the lane (e.g. the explicit MPC table a law's ``init`` puts in its state) computed once and
    returned as a broadcast NumPy view, not copied into every lane (:func:`run_chunked` keeps such
    leaves once, too).  Input leaves that are such views go in unbatched."""
    flat_a, tdef_a = jax.tree.flatten(args)
    view = [isinstance(a, np.ndarray) and a.ndim >= 1 and a.strides[0] == 0 and a.shape[0] > 1 for a in flat_a]
    in_axes = tuple(jax.tree.unflatten(tdef_a, [None if v else 0 for v in view]))
    args = tuple(jax.tree.unflatten(tdef_a, [a[0] if v else a for a, v in zip(flat_a, view)]))
    flat_s, tdef = jax.tree.flatten(jax.eval_shape(jax.vmap(fn, in_axes=in_axes), *args))
    cand = [int(np.prod(a.shape[1:])) >= SHARED_MIN_SIZE for a in flat_s]
    if any(cand):
        axes = jax.tree.unflatten(tdef, [None if c else 0 for c in cand])
        try:
            out = jax.jit(jax.vmap(fn, in_axes=in_axes, out_axes=axes))(*args)
        except ValueError:
            out = None
        if out is not None:
            lanes = flat_s[0].shape[0]
            return jax.tree.unflatten(tdef, [np.broadcast_to(np.asarray(a), (lanes, *np.shape(a))) if c else a
                                             for a, c in zip(jax.tree.leaves(out), cand)])
    return jax.jit(jax.vmap(fn, in_axes=in_axes))(*args)


#: seconds spent tracing and compiling the chunked scans (or loading the compiled code from JAX's
#: persistent cache: tracing happens either way) in this process, accumulated by
#: :func:`run_chunked` (what ``throttle-bench run`` reports as compile_s)
COMPILE_SECONDS = [0.0]


#: a carry leaf this large per lane (elements) is kept once for all lanes when it is the same in
#: every lane and the step passes it through (an explicit MPC table is ~10⁵ elements, a law's
#: dynamic state tens)
SHARED_MIN_SIZE = 4096


def _shared_leaves(carry) -> list[bool] | None:
    """Which carry leaves to keep unbatched: large ones, equal in every lane (a broadcast view, or
    equal values); None if there are none.  A table of thousands of numbers copied into each of
    hundreds of lanes costs memory and time for nothing.  Whether the step leaves them unbatched
    shows when the chunk is lowered: if it does not, :func:`run_chunked` batches every leaf."""
    shared = []
    for a in jax.tree.leaves(carry):
        big = np.ndim(a) >= 1 and int(np.prod(np.shape(a)[1:])) >= SHARED_MIN_SIZE
        if big and isinstance(a, np.ndarray) and a.strides[0] == 0:
            shared.append(True)  # a broadcast view (:func:`init_lanes`): one copy by construction
        else:
            shared.append(bool(big and np.all(np.asarray(a) == np.asarray(a)[:1])))
    return shared if any(shared) else None

