"""Time the default benchmark matrix, cold and warm, stage by stage.

    python -m benchmarks.bench_matrix [--cache-dir DIR] [-- extra throttle-bench run options]
    python -m benchmarks.bench_matrix --loop-cost NAME [--lanes 256] [--periods 5000]

Runs ``throttle-bench run`` (defaults: 5 cycles × 5 controllers × 2 throttles, driveability and the
step suite on) twice in fresh processes: *cold* with an empty JAX compilation cache (in a new
temporary directory unless ``--cache-dir`` is given) and *warm* with the cache the cold run filled.
Prints each run's stages (load, closed loop, Pi compute, driveability, steps, plots, report, and
compile: the part of them spent tracing and compiling the scans or loading them from the cache; a cold run's load
includes computing the cycles' α_ref traces, also cached) and each controller's
real-time factor as results.json reports it (its simulated seconds over its wall seconds, compile
and cache load included), with the machine's load average before and after: other processes on
the machine change the wall times, the ratios less.

``--loop-cost NAME`` instead measures one controller's vmapped closed loop alone: ``--lanes``
windows of ``--periods`` control periods of WLTC (seeded starts, the shaped α_ref and its preview
target, throttles new and aged_350k alternating, sensor noise), compiled once, then the compiled
chunk run again and only it timed (no tracing, compiling or set-up in the figure): CPU seconds
(``time.process_time``: on a shared machine the wall time is mostly waiting) per lane-period, the
figure that sets the split matrix's time.  Its loops are compiled as ``throttle-bench run``
compiles them (one kernel each, :func:`benchmarks.cache.use_loop_kernels`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _run(cache: Path, out: Path, extra: list[str]) -> tuple[float, dict]:
    env = {**os.environ, "MPC_THROTTLE_CACHE": str(cache)}  # the α_ref traces and the compiled loops
    cmd = [sys.executable, "-m", "benchmarks.cli", "run", "--quiet", "--out", str(out), *extra]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"bench_matrix: throttle-bench run failed ({r.returncode}): {r.stderr.strip()[-400:]}")
    return wall, json.loads((out / "results.json").read_text())


def _show(label: str, wall: float, doc: dict) -> None:
    st = doc.get("stages_s", {})
    print(f"\n{label}: {wall:.1f} s wall (process), {doc['total_wall_s']:.1f} s inside the command")
    for k, v in st.items():
        note = (" (tracing and compiling the scans, or loading them from the cache: inside the stages above)"
                if k == "compile_s" else "")
        print(f"  {k[:-2]:<14} {v:7.1f} s{note}")
    print(f"  {'controller':<10} {'loop':<6} {'wall s':>8} {'simulated s':>12} {'real-time ×':>12}  split in time")
    for name, d in doc["controllers"].items():
        sp = d.get("split")
        how = (f"{sp['lanes']} segments of {sp['segment_s']:.0f} s (+{sp['warmup_s']:.0f} s warm-up)" if sp
               else "no (one sequential run per lane)")
        print(f"  {name:<10} {d['loop']:<6} {d['wall_s']:8.1f} {d['simulated_s']:12.0f} {d['real_time_factor']:12,.0f}"
              f"  {how}")


def loop_cost(name: str, lanes: int, periods: int) -> tuple[float, float]:
    """(CPU µs per lane-period, wall µs per lane-period) of controller ``name``'s loop, run a second
    time after its compile (see the module doc)."""
    import numpy as np

    from benchmarks.cache import use_table_cache
    from benchmarks.loop.closed_loop import LoopInputs, run_loops
    from benchmarks.loop.kernel import LoopSettings
    from benchmarks.vehicle.reference import reference_trace
    from mpc_throttle.control.catalog import controller, jax_law
    from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S, shape_reference
    from mpc_throttle.model.params import ThrottleParams
    from mpc_throttle.model.presets import load_throttle
    from mpc_throttle.model.timing import CONTROL_PERIOD_S

    use_table_cache(True)
    calib = load_throttle("new")
    law = jax_law(name, calib)
    raw = np.asarray(reference_trace("wltc3b").alpha_ref)
    if periods >= len(raw):
        raise SystemExit(f"bench_matrix: --periods must be < {len(raw)} (the WLTC's length), got {periods}")
    ref = shape_reference(raw, DEFAULT_REF_RATE_DEG_S, CONTROL_PERIOD_S)
    rng = np.random.default_rng(0)
    starts = rng.integers(0, len(ref) - periods, lanes)
    R = np.stack([ref[a:a + periods] for a in starts])
    target = np.stack([raw[a:a + periods] for a in starts]) if controller(name).preview else None
    inputs = LoopInputs(R, np.zeros((lanes, periods)), rng.standard_normal((lanes, periods, 2)), target)
    plants = [load_throttle("new"), load_throttle("aged_350k")]
    p_a = ThrottleParams.stack([plants[i % 2] for i in range(lanes)])
    p_c = ThrottleParams.stack([calib] * lanes)
    s = LoopSettings(chunk=periods)
    compiled: dict = {}
    run_loops(law, p_c, p_a, p_a, inputs, s, compiled=compiled)  # trace, compile and a first run
    exe, spent = compiled["exe"], [0.0, 0.0]

    def timed(*args):  # the compiled chunk alone (not the run's set-up around it)
        import jax

        c0, t0 = time.process_time(), time.perf_counter()
        out = jax.block_until_ready(exe(*args))
        spent[0] += time.process_time() - c0
        spent[1] += time.perf_counter() - t0
        return out

    compiled["exe"] = timed
    run_loops(law, p_c, p_a, p_a, inputs, s, compiled=compiled)
    n = lanes * periods
    return 1e6 * spent[0] / n, 1e6 * spent[1] / n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_matrix", description=__doc__.splitlines()[0])
    ap.add_argument("--cache-dir", default=None, help="compilation/trace cache to start from (default: a new, "
                                                      "empty temporary one: a cold start)")
    ap.add_argument("--loop-cost", default=None, metavar="NAME",
                    help="measure only this controller's vmapped loop, CPU µs per lane-period")
    ap.add_argument("--lanes", type=int, default=256, help="lanes for --loop-cost (default 256)")
    ap.add_argument("--periods", type=int, default=5000, help="control periods per lane for --loop-cost "
                                                              "(default 5000)")
    ap.add_argument("extra", nargs="*", help="options passed to throttle-bench run (after --)")
    args = ap.parse_args(argv)
    if args.loop_cost is not None:
        from benchmarks.cache import use_loop_kernels
        from mpc_throttle.control.catalog import UnknownControllerError

        use_loop_kernels()  # as throttle-bench run compiles its loops

        if not (args.lanes >= 1 and args.periods >= 1):
            ap.error(f"--lanes and --periods must be ≥ 1, got {args.lanes} and {args.periods}")
        try:
            cpu, wall = loop_cost(args.loop_cost, args.lanes, args.periods)
        except UnknownControllerError as exc:
            ap.error(str(exc))
        print(f"{args.loop_cost}: {args.lanes} lanes × {args.periods} periods: {cpu:.2f} µs CPU per lane-period "
              f"({wall:.2f} µs wall; load average {os.getloadavg()[0]:.1f})")
        return 0
    with tempfile.TemporaryDirectory(prefix="bench_matrix_") as tmp:
        cache = Path(args.cache_dir) if args.cache_dir else Path(tmp) / "cache"
        load0 = os.getloadavg()
        cold = _run(cache, Path(tmp) / "cold", args.extra)
        warm = _run(cache, Path(tmp) / "warm", args.extra)
        load1 = os.getloadavg()
    print(f"throttle-bench run {' '.join(args.extra) or '(defaults)'}; machine: {os.cpu_count()} cores, load "
          f"average {load0[0]:.1f} before, {load1[0]:.1f} after")
    _show("cold (empty compilation cache)", *cold)
    _show("warm (cache of the cold run)", *warm)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
