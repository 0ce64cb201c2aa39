"""Benchmark of the vehicle chain (driver, shift/clutch, ECU, engine, vehicle) over every cycle.

    python -m benchmarks.bench_vehicle [--repeat 3] [--cycles nedc wltc3b ...] [--unroll 1]

Prints, per cycle with the ideal throttle at the default rates (100 Hz chain, 500 Hz throttle and
manifold substeps): the compile time of the first run, the best wall time of ``repeat`` runs after
compile and the real-time factor, and the tracking figures (share of time inside the ±2 km/h,
±1 s band; speed RMS error).  The last line is the total wall time of all cycles after compile;
the target is WLTC ≥ 1000× real time and all cycles together < 15 s.
"""

from __future__ import annotations

import argparse
import time

from benchmarks.vehicle.cycles import cycle, list_cycles
from benchmarks.vehicle.drive_sim import ChainSettings, simulate
from mpc_throttle.model.presets import preset


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per cycle after compile (best is kept)")
    ap.add_argument("--cycles", nargs="*", default=list_cycles(), help="cycles to run (default: all)")
    ap.add_argument("--unroll", type=int, default=1, help="scan unroll factor (2: ~2x faster, slower compile)")
    args = ap.parse_args(argv)
    s = ChainSettings.for_throttle(preset("new"))

    print(f"{'cycle':8s} {'length_s':>8s} {'compile_s':>9s} {'wall_s':>7s} {'x_real':>7s} {'in_band_%':>9s} "
          f"{'rms_kmh':>7s}")
    total_wall = total_len = 0.0
    for name in args.cycles:
        c = cycle(name)
        t0 = time.perf_counter()
        run = simulate(c, s, unroll=args.unroll)  # the first call compiles (once: all cycles share one chunked scan)
        first = time.perf_counter() - t0
        best = float("inf")
        for _ in range(max(args.repeat, 1)):
            t0 = time.perf_counter()
            run = simulate(c, s, unroll=args.unroll)
            best = min(best, time.perf_counter() - t0)
        total_wall += best
        total_len += c.duration_s
        print(f"{name:8s} {c.duration_s:8.0f} {max(first - best, 0.0):9.2f} {best:7.3f} {c.duration_s / best:7.0f} "
              f"{100 * run.band_fraction():9.2f} {run.speed_rms_kmh():7.2f}")
    print(f"{'all':8s} {total_len:8.0f} {'':9s} {total_wall:7.3f} {total_len / total_wall:7.0f}")


if __name__ == "__main__":
    main()
