"""Driveability runs: the vehicle chain driven through a real throttle loop, many lanes under ``vmap``.

:func:`benchmarks.vehicle.drive_sim.simulate` runs one cycle with one throttle loop; the benchmark
needs every (cycle × throttle) for every controller.  Here the chain step of the drive model runs
vmapped over lanes on the kernel's chunked scan (:func:`.kernel.run_chunked`), with the plant's
parameters in the loop's carry and the noise table an argument (not constants of the compiled
chunk), so one compile serves all lanes and all cycles of a controller.  The throttle task is the
kernel's control period (:func:`.kernel.control_period`: controller law, exact plant, ADS1115 chain
with its 1.2 ms conversion age and seeded noise) behind the task's setpoint gradient limit.

The figures (:func:`benchmarks.vehicle.driveability.drive_figures`) compare each coupled run with
the ideal-throttle run (θ = α_ref) of the same cycle.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from benchmarks.loop.kernel import LoopSettings, close_block, control_period, has_block_form, run_chunked
from benchmarks.vehicle.cycles import DriveCycle
from benchmarks.vehicle.drive_sim import (
    ChainSettings,
    ThrottleLoop,
    chain_step,
    chunk_steps,
    cycle_inputs,
    ideal_throttle,
    idle_point,
    initial_state,
)
from benchmarks.vehicle.driveability import drive_figures
from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.setpoint import shape_step
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.plant import PlantState, pack

__all__ = ["coupled_runs", "throttle_task", "close_task_block", "run_lanes", "lane_inputs", "ideal_runs"]


def throttle_task(law, ls: LoopSettings, adapt: Any = None, block: bool = False,
                  ref_rate_deg_s: float | None = None, preview: bool = False) -> Callable[[Any], Callable]:
    """The throttle task inside the drive chain: ``make(noise) -> loop_step(carry, alpha_ref)``.

    ``loop_step`` is a drive-chain :class:`~benchmarks.vehicle.drive_sim.ThrottleLoop` step at the
    control rate: the setpoint limit on the ECU's α_ref, then one kernel control period.  ``noise``
    (n, 2) is one standard-normal table shared by all lanes (common random numbers), indexed by the
    control period (a table lookup costs far less than a counter-based draw); it comes in as an
    argument of the compiled chunk.

    ``block``: the estimator's block form: each period runs ``adapt.sample`` and stores its row in
    the carry (est is then ``(estimator state, rows of one block)``); :func:`close_task_block`
    finishes the block after its last period.  ``ref_rate_deg_s``: the setpoint gradient limit
    (:func:`mpc_throttle.control.setpoint.shape_reference`); None or 0: the raw α_ref.
    ``preview``: the law's step also gets ``target=`` the ECU's α_ref, the value the setpoint limit
    heads to (laws with the catalogue's ``preview``, as in the cycle runs).
    """
    period = control_period(law, ls, adapt, block=block)
    tgt: tuple = ()
    B = int(adapt.period) if block else 0
    lim = math.radians(ref_rate_deg_s) * ls.dt if ref_rate_deg_s else None

    def make(noise):
        n = noise.shape[0]

        def loop_step(carry, alpha_ref):
            cs, x, y, c, k, est, r_prev = carry
            r = alpha_ref if lim is None else shape_step(r_prev, alpha_ref, lim)
            nz = jax.lax.dynamic_index_in_dim(noise, k % n, keepdims=False)
            tk = (alpha_ref,) if preview else tgt
            if block:
                e, rows = est
                cs, e, x1, y1, _u, row = period(cs, e, x, y, c, r, nz, *tk)
                rows = jax.tree.map(lambda buf, v: jax.lax.dynamic_update_index_in_dim(buf, v, k % B, 0), rows, row)
                est = (e, rows)
            else:
                cs, est, x1, y1, _u, _ = period(cs, est, x, y, c, r, nz, *tk)
            return (cs, x1, y1, c, k + 1, est, r), x1.theta

        return loop_step

    return make


def close_task_block(law, adapt):
    """After a block of ``adapt.period`` periods: the estimator's RLS and offer, one ``set_params``."""
    close = close_block(law, adapt)

    def after(carry):
        cs, x, y, c, k, (e, rows), r = carry
        cs, e = close(cs, e, rows)
        return (cs, x, y, c, k, (e, rows), r)

    return after


def _block_chain_steps(s: ChainSettings, L: int, adapt: Any) -> int:
    """Chain steps per publication block, or 0 if the blocks do not tile the chunks of L steps."""
    if not has_block_form(adapt):
        return 0
    B = int(adapt.period)
    if B % s.substeps or L % (B // s.substeps):
        return 0
    return B // s.substeps


def run_lanes(s: ChainSettings, make_step: Callable[[Any], Callable], init_carries, inputs: tuple[np.ndarray, ...],
              noise: Any = None, progress: Callable | None = None,
              block: tuple[int, Callable] | None = None) -> dict[str, np.ndarray]:
    """Vmapped chunked chain runs; inputs have shape (lanes, n); ``make_step(noise)`` builds the
    throttle loop's step inside the compiled chunk (``noise`` is its argument).

    ``block = (b, after)``: scan blocks of b chain steps and apply ``after`` to the throttle loop's
    carry after each (b must divide the chunk length).  Returns speed, T_e, v_ref (lanes, n).
    """
    keep = ("speed", "T_e", "v_ref")
    # the chain at rest in every lane, around each lane's throttle-loop carry (kept as given: leaves
    # shared by all lanes stay one copy)
    lanes = int(np.shape(jax.tree.leaves(init_carries)[0])[0])
    rest = initial_state(s, ThrottleLoop(None, None))._replace(loop=None)
    x0 = jax.tree.map(lambda a: jnp.broadcast_to(jnp.asarray(a), (lanes, *jnp.shape(a))), rest)._replace(
        loop=init_carries)

    def body(x, i, nz):
        x, out = chain_step(s, make_step(nz), x, i)
        return x, {k: out[k] for k in keep}

    blk = None
    if block is not None:
        b, after = block
        blk = (b, lambda x, out: (x._replace(loop=after(x.loop)), out))
    _, out = run_chunked(body, x0, tuple(inputs), noise, chunk=chunk_steps(s), block=blk,
                         progress=(lambda _k: progress()) if progress is not None else None)
    return out


def lane_inputs(cycles: list[DriveCycle], s: ChainSettings) -> tuple[list[np.ndarray], tuple[np.ndarray, ...]]:
    """(times per cycle, chain inputs (lanes, n) padded to the longest cycle by holding the last sample)."""
    per = [cycle_inputs(c, s) for c in cycles]
    n = max(len(t) for t, _ in per)

    def pad(a):
        return np.concatenate([a, np.repeat(a[-1:], n - len(a))])

    ts = [t for t, _ in per]
    cols = tuple(np.stack([pad(inp[i]) for _, inp in per]) for i in range(4))
    return ts, cols


def ideal_runs(cycles: list[DriveCycle], s: ChainSettings) -> dict[str, np.ndarray]:
    """The ideal-throttle runs (θ = α_ref) of the cycles, one lane each."""
    _, cols = lane_inputs(cycles, s)
    return run_lanes(s, lambda _nz: ideal_throttle().step, jnp.zeros(len(cycles)), cols)


def coupled_runs(
    law: Any,
    p_ctrl: ThrottleParams,
    cycles: list[DriveCycle],
    plants: dict[str, ThrottleParams],
    settings: ChainSettings,
    loop_settings: LoopSettings = LoopSettings(),
    seed: int = 0,
    ideal_cache: dict | None = None,
    progress: Callable | None = None,
    adapt: Any = None,
    per_step: bool = False,
    ref_rate_deg_s: float | None = None,
    preview: bool = False,
) -> dict[tuple[str, str], dict[str, float]]:
    """Driveability figures per (cycle name, throttle name) for one controller law.

    ``adapt`` (an object with ``init``/``step``, e.g. :func:`identification.online_jax.jax_adaptation`)
    runs the online estimator in the loop, as in :func:`.closed_loop.run_loops`: in publication
    blocks when it has the block form and its period is a whole number of chain steps dividing the
    chunk (the same numbers, faster), else (or with ``per_step``) its ``step`` every period.
    ``ref_rate_deg_s``: the throttle task's setpoint gradient limit (None/0: the raw α_ref); the
    ideal-throttle run it is compared with follows the raw α_ref, so the figures include what the
    limit costs the driver.  ``preview``: the law also gets the ECU's α_ref as ``target=`` (the
    value the setpoint limit heads to; laws with the catalogue's ``preview``, at the default limit).
    """
    ts, cols = lane_inputs(cycles, settings)
    if ideal_cache is None or "ideal" not in ideal_cache:
        ideal = ideal_runs(cycles, settings)
        if ideal_cache is not None:
            ideal_cache["ideal"] = ideal
    else:
        ideal = ideal_cache["ideal"]
    names = list(plants)
    lanes = [(i, th) for i in range(len(cycles)) for th in names]
    lane_cols = tuple(np.stack([col[i] for i, _ in lanes]) for col in cols)
    theta0 = idle_point(settings)[1]
    P = ThrottleParams.stack([plants[th] for _, th in lanes])
    n_ctrl = (lane_cols[0].shape[1] + 1) * settings.substeps
    noise = jnp.asarray(np.random.default_rng(seed).standard_normal((n_ctrl, 2)))

    b = 0 if per_step else _block_chain_steps(settings, chunk_steps(settings), adapt)
    if b:
        # one period's row, repeated: the layout of the block's row buffer
        row0 = adapt.sample(adapt.init, jnp.asarray(0.0), jnp.asarray(theta0))[1]
        rows0 = jax.tree.map(lambda v: jnp.zeros((int(adapt.period), *jnp.shape(v)), jnp.result_type(v)), row0)

    def init(p):
        cs = law.init(p_ctrl, theta0, theta0)
        est = adapt.init if adapt is not None else jnp.asarray(0.0)
        if b:
            est = (est, rows0)
        return (cs, PlantState(jnp.asarray(theta0), jnp.asarray(0.0)), jnp.asarray(theta0), pack(p),
                jnp.asarray(0, dtype=jnp.int32), est, jnp.asarray(theta0))

    carries = jax.vmap(init)(P)
    make = throttle_task(law, loop_settings, adapt, block=bool(b), ref_rate_deg_s=ref_rate_deg_s, preview=preview)
    res = run_lanes(settings, make, carries, lane_cols, noise, progress,
                    block=(b, close_task_block(law, adapt)) if b else None)
    out = {}
    for j, (i, th) in enumerate(lanes):
        m = len(ts[i])
        run = {k: v[j, :m] for k, v in res.items()}
        ide = {k: v[i, :m] for k, v in ideal.items()}
        out[(cycles[i].name, th)] = drive_figures(cycles[i], ts[i], ide, run, settings.rate_hz)
    return out

