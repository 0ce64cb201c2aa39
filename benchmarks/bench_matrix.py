"""Time the default benchmark matrix, cold and warm, stage by stage.

    python -m benchmarks.bench_matrix [--cache-dir DIR] [-- extra throttle-bench run options]

Runs ``throttle-bench run`` (defaults: 5 cycles × 5 controllers × 2 throttles, driveability and the
step suite on) twice in fresh processes: *cold* with an empty JAX compilation cache (in a new
temporary directory unless ``--cache-dir`` is given) and *warm* with the cache the cold run filled.
Prints each run's stages (load, closed loop, Pi compute, driveability, steps, plots, report, and
compile: the part of them spent tracing and compiling the scans or loading them from the cache; a cold run's load
includes computing the cycles' α_ref traces, also cached) and each controller's
real-time factor as results.json reports it (its simulated seconds over its wall seconds, compile
and cache load included), with the machine's load average before and after: other processes on
the machine change the wall times, the ratios less.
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_matrix", description=__doc__.splitlines()[0])
    ap.add_argument("--cache-dir", default=None, help="compilation/trace cache to start from (default: a new, "
                                                      "empty temporary one: a cold start)")
    ap.add_argument("extra", nargs="*", help="options passed to throttle-bench run (after --)")
    args = ap.parse_args(argv)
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
