"""Driveability: the vehicle chain driven through a real throttle loop, many lanes under ``vmap``.

:func:`benchmarks.vehicle.drive_sim.simulate` runs one cycle with one throttle loop; the benchmark needs
every (cycle × throttle) for every controller.  Here the chain step of :mod:`.drive_sim` runs
vmapped over lanes, with the plant's parameters in the loop's carry (not closed over), so one
compiled chunk serves all lanes and all cycles of a controller.  The throttle loop is the same as
the benchmark's (:mod:`.closed_loop`): controller law, exact plant, ADS1115 chain with its
1.2 ms conversion age and seeded noise.

Driveability (spec §1.1: "like driving a normal car") compares each coupled run with the
ideal-throttle run (θ = α_ref) of the same cycle: RMS of the vehicle-speed and engine-torque
differences, and the share of time inside the cycle's ±2 km/h, ±1 s tolerance band.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from benchmarks.loop.closed_loop import LoopSettings, _has_block_form
from benchmarks.vehicle.cycles import DriveCycle, tolerance_band
from benchmarks.vehicle.drive_sim import (
    ChainSettings,
    ThrottleLoop,
    _chain_step,
    _initial_state,
    _inputs,
    ideal_throttle,
    idle_point,
)
from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.setpoint import shape_step
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.plant import PlantState, pack, step_packed
from mpc_throttle.model.sensors import measure_angle

__all__ = ["coupled_runs", "drive_figures"]

_CHUNK_S = 60.0


def _loop_step(law, ls: LoopSettings, noise: jax.Array, adapt: Any = None, block: bool = False,
               ref_rate_deg_s: float | None = None):
    """The throttle loop of :mod:`.closed_loop` as a drive-chain ThrottleLoop step.

    ``noise`` (n, 2) is one standard-normal table shared by all lanes (common random numbers),
    indexed by the control period (a table lookup costs far less than a counter-based draw).

    ``block``: the estimator's block form (as :func:`.closed_loop._block_step`): each period runs
    ``adapt.sample`` and stores its row in the carry (est is then ``(estimator state, BlockRows of
    one period each)``); :func:`_close_block` finishes the block after its last period.

    ``ref_rate_deg_s``: the throttle task's setpoint gradient limit on α_ref, as in the benchmark
    matrix (:func:`mpc_throttle.control.setpoint.shape_reference`); None or 0: the raw α_ref.
    """
    age, h = ls.age_substeps, ls.dt / ls.substeps
    n = noise.shape[0]
    B = int(adapt.period) if block else 0
    lim = math.radians(ref_rate_deg_s) * ls.dt if ref_rate_deg_s else None

    def loop_step(carry, alpha_ref):
        cs, x, y, c, k, est, r_prev = carry
        r = alpha_ref if lim is None else shape_step(r_prev, alpha_ref, lim)
        cs, u = law.step(cs, r, y)
        if block:
            e, rows = est
            e, row = adapt.sample(e, u, y)
            i = k % B
            rows = jax.tree.map(lambda buf, v: jax.lax.dynamic_update_index_in_dim(buf, v, i, 0), rows, row)
            est = (e, rows)
        elif adapt is not None:
            est, p_new, publish = adapt.step(est, u, y)
            cs = jax.lax.cond(publish, lambda s: law.set_params(s, p_new), lambda s: s, cs)
        x_mid = step_packed(c, x, u, h * (ls.substeps - age), ls.substeps - age)
        nz = jax.lax.dynamic_index_in_dim(noise, k % n, keepdims=False) if ls.noise else 0.0
        y1 = measure_angle(x_mid.theta, nz, ls.sensors, ls.adc, xp=jnp)
        x1 = step_packed(c, x_mid, u, h * age, age) if age > 0 else x_mid
        return (cs, x1, y1, c, k + 1, est, r), x1.theta

    return loop_step


def _close_block(law, adapt):
    """After a block of ``adapt.period`` periods: the estimator's RLS and offer, one ``set_params``."""

    def close(carry):
        cs, x, y, c, k, (e, rows), r = carry
        e, p_new, publish = adapt.close(e, rows)
        cs = jax.lax.cond(publish, lambda s: law.set_params(s, p_new), lambda s: s, cs)
        return (cs, x, y, c, k, (e, rows), r)

    return close


def _block_chain_steps(s: ChainSettings, L: int, adapt: Any) -> int:
    """Chain steps per publication block, or 0 if the blocks do not tile the chunks of L steps."""
    if not _has_block_form(adapt):
        return 0
    B = int(adapt.period)
    if B % s.substeps or L % (B // s.substeps):
        return 0
    return B // s.substeps


def _run_lanes(s: ChainSettings, loop_step, init_carries, inputs: tuple[np.ndarray, ...], progress: Callable | None,
               block: tuple[int, Callable] | None = None):
    """Vmapped chunked scan of the chain; inputs have shape (lanes, n).

    ``block = (b, after)``: scan blocks of b chain steps and apply ``after`` to the throttle loop's
    carry after each (b must divide the chunk length).
    """
    lanes, n = inputs[0].shape
    L = int(round(_CHUNK_S * s.rate_hz))
    n_chunks = math.ceil(n / L)
    pad = n_chunks * L - n
    padded = [np.concatenate([a, np.repeat(a[:, -1:], pad, axis=1)], axis=1) for a in inputs]
    x0 = jax.vmap(lambda c: _initial_state(s, ThrottleLoop(c, loop_step)))(init_carries)
    # Without weak types: the scan's output carry has none, so chunks 2, 3, … would recompile.
    x0 = jax.tree.map(lambda a: jnp.asarray(a, dtype=a.dtype), x0)

    def chain(c, i):
        return _chain_step(s, loop_step, c, i)

    if block is None:
        def scan_chunk(x, xs):
            return jax.lax.scan(chain, x, xs)
    else:
        b, after = block
        if L % b:
            raise ValueError(f"a block of {b} chain steps does not divide the chunk of {L}")

        def one_block(x, xs):
            x, out = jax.lax.scan(chain, x, xs)
            return x._replace(loop=after(x.loop)), out

        def scan_chunk(x, xs):
            x, out = jax.lax.scan(one_block, x, jax.tree.map(lambda a: a.reshape(L // b, b, *a.shape[1:]), xs))
            return x, jax.tree.map(lambda a: a.reshape(L, *a.shape[2:]), out)

    run = jax.jit(jax.vmap(scan_chunk))
    keep = ("speed", "T_e", "v_ref")
    outs = {k: [] for k in keep}
    x = x0
    for j in range(n_chunks):
        xs = tuple(jnp.asarray(a[:, j * L:(j + 1) * L]) for a in padded)
        x, out = run(x, xs)
        for k in keep:
            outs[k].append(np.asarray(out[k]))
        if progress is not None:
            progress()
    return {k: np.concatenate(v, axis=1)[:, :n] for k, v in outs.items()}


def _lane_inputs(cycles: list[DriveCycle], s: ChainSettings) -> tuple[list[np.ndarray], tuple[np.ndarray, ...]]:
    per = [_inputs(c, s) for c in cycles]
    n = max(len(t) for t, _ in per)

    def pad(a):
        return np.concatenate([a, np.repeat(a[-1:], n - len(a))])

    ts = [t for t, _ in per]
    cols = tuple(np.stack([pad(inp[i]) for _, inp in per]) for i in range(4))
    return ts, cols


def drive_figures(c: DriveCycle, t: np.ndarray, ideal: dict[str, np.ndarray], run: dict[str, np.ndarray]) -> dict:
    """Driveability of one coupled run against the ideal-throttle run of the same cycle."""
    dv = (run["speed"] - ideal["speed"]) * 3.6
    dT = run["T_e"] - ideal["T_e"]
    lo, hi = tolerance_band(c, t)
    inside = lambda v: float(np.mean((v >= lo - 1e-9) & (v <= hi + 1e-9)))  # noqa: E731
    return {
        "speed_rms_kmh": float(np.sqrt(np.mean(dv**2))),
        "speed_max_kmh": float(np.max(np.abs(dv))),
        "torque_rms_nm": float(np.sqrt(np.mean(dT**2))),
        "band_ideal": inside(ideal["speed"]),
        "band_coupled": inside(run["speed"]),
    }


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
) -> dict[tuple[str, str], dict[str, float]]:
    """Driveability figures per (cycle name, throttle name) for one controller law.

    ``adapt`` (an object with ``init``/``step``, e.g. :func:`identification.online_jax.jax_adaptation`)
    runs the online estimator in the loop, as in :func:`.closed_loop.run_loops`: in publication
    blocks when it has the block form and its period is a whole number of chain steps dividing the
    chunk (the same numbers, faster), else (or with ``per_step``) its ``step`` every period.
    ``ref_rate_deg_s``: the throttle task's setpoint gradient limit (None/0: the raw α_ref); the
    ideal-throttle run it is compared with follows the raw α_ref, so the figures include what the
    limit costs the driver.
    """
    ts, cols = _lane_inputs(cycles, settings)
    if ideal_cache is None or "ideal" not in ideal_cache:
        ideal = _run_lanes(settings, ideal_throttle().step, jnp.zeros(len(cycles)), cols, None)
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

    b = 0 if per_step else _block_chain_steps(settings, int(round(_CHUNK_S * settings.rate_hz)), adapt)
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
    step_fn = _loop_step(law, loop_settings, noise, adapt, block=bool(b), ref_rate_deg_s=ref_rate_deg_s)
    res = _run_lanes(settings, step_fn, carries, lane_cols, progress,
                     block=(b, _close_block(law, adapt)) if b else None)
    out = {}
    for j, (i, th) in enumerate(lanes):
        m = len(ts[i])
        run = {k: v[j, :m] for k, v in res.items()}
        ide = {k: v[i, :m] for k, v in ideal.items()}
        out[(cycles[i].name, th)] = drive_figures(cycles[i], ts[i], ide, run)
    return out
