"""Run one drive cycle through the closed loop of one controller on two throttles.

    python examples/run_one_cycle.py [cycle] [controller] [seconds]

The benchmark's own runner: the cycle's throttle reference (vehicle chain with an ideal throttle,
cached), the setpoint limit, the controller built from the ``new`` calibration, the exact plant of
each throttle and the ADS1115 sensor chain, vmapped over the throttles.  A cycle can be a
built-in name or your CSV (time_s, speed_kmh); a throttle a preset or your params JSON.
"""

import sys

from benchmarks.loop.runner import BenchConfig, run_matrix


def main(cycle: str = "ece15", controller: str = "pid", seconds: str | None = "60") -> dict:
    cfg = BenchConfig(cycles=(cycle,), controllers=(controller,), throttles=("new", "aged_350k"),
                      max_seconds=float(seconds) if seconds else None, keep_traces=False)
    results, info = run_matrix(cfg, progress=False)
    for r in results:
        print(f"{r.cycle} {r.throttle:10s} {r.controller}: RMS {r.metrics['rms_deg']:.3f}°, settled RMS "
              f"{r.metrics['rms_settled_deg']:.4f}°, u RMS {r.metrics['effort_rms_pct']:.1f} %")
    d = info["controllers"][controller]
    print(f"{d['simulated_s']:.0f} s simulated in {d['wall_s']:.1f} s ({d['real_time_factor']:.0f}x real time, "
          "compile included)")
    return {r.throttle: r.metrics for r in results}


if __name__ == "__main__":
    main(*sys.argv[1:4])
