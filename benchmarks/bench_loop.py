"""The Pi loop on simulated hardware in real time: timing per controller, and the Pi 3 B+ budget.

    python -m benchmarks.bench_loop                      # 60 s each: pid, mpc, mpc-c, empc
    python -m benchmarks.bench_loop --duration 20 --controllers pid

For each controller the 500 Hz loop (deploy_pi.loop, SCHED_FIFO 50 when permitted) runs the
simulated rig (plant + register-level ADS1115 + fake GPIO) through a reference of steps for
``--duration`` seconds and prints:

* release jitter (cycle start − its absolute deadline) and period jitter (start-to-start − T):
  median, p99, max [µs]; deadline misses (a cycle ending after the next release) and skipped periods;
* the controller's own step time (median, p99, max [µs]), timed around ``step`` only;
* the rest of a cycle (drivers, safety, log) measured the same way, *excluding* the plant
  simulation, which is not on the Pi;
* an estimated budget on a Raspberry Pi 3 B+ (see ``PI_FACTOR``).

**How the Pi figure is estimated.**  CPython on the Pi 3 B+ (Cortex-A53, 1.4 GHz, in-order) runs
pure-Python and NumPy-call-heavy code about 8–12× slower than one core of a current x86 server
(pyperformance/pystone figures published for the Pi 3 B+ against desktop CPUs; the A53 has no
out-of-order execution and a quarter of the clock-for-clock IPC).  We take ``PI_FACTOR`` = 10 for
Python work and add the I2C transfers, which do not scale with the CPU: two ADS1115 conversion
reads, each an ``i2c_rdwr`` of 2 bytes at 400 kHz (address + 2 data bytes + ACKs ≈ 30 bit times
= 75 µs) plus ~40 µs of ioctl overhead on the Pi: ≈ 230 µs per cycle.  The budget is
  p99(controller)·10 + p99(rest of cycle)·10 + 230 µs  against the 2000 µs period.
"""

from __future__ import annotations

import argparse
import math
import time
from array import array

import numpy as np

from mpc_throttle.model.timing import CONTROL_PERIOD_S

PI_FACTOR = 10.0
I2C_PI_US = 230.0


class TimedLaw:
    """Wrap a law so that every ``step`` is timed (perf_counter, into a preallocated array)."""

    def __init__(self, law, capacity: int):
        self.law = law
        self.name = law.name
        self.t = array("d", bytes(8 * capacity))
        self.n = 0
        self._step = getattr(law, "step_py", None) or law.step
        self._init = getattr(law, "init_py", None) or law.init
        self._setp = getattr(law, "set_params_py", None) or law.set_params

    def init(self, params, y0, r0):
        return self._init(params, y0, r0)

    def step(self, state, r, y):
        t0 = time.perf_counter()
        out = self._step(state, r, y)
        if self.n < len(self.t):
            self.t[self.n] = time.perf_counter() - t0
        self.n += 1
        return out

    def set_params(self, state, params):
        return self._setp(state, params)


class TimedSim:
    """Accumulate the time the simulated plant takes per cycle (to subtract it: not on a Pi)."""

    def __init__(self, sim):
        self.sim = sim
        self.total = 0.0
        orig = sim.sync

        def sync():
            t0 = time.perf_counter()
            th = orig()
            self.total += time.perf_counter() - t0
            return th

        sim.sync = sync


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else math.nan


def run_one(name: str, duration: float, priority: int | None, seed: int = 0) -> dict:
    from deploy_pi.cli import make_law
    from deploy_pi.runtime import LoopConfig, build_loop
    from mpc_throttle.model.presets import preset

    p = preset("new")
    c_lib = None
    if name == "mpc-c":  # the online MPC on the generated OSQP C, built here with gcc
        import tempfile

        from deploy_pi.compiled import build_generated_mpc

        c_lib = build_generated_mpc(p, tempfile.mkdtemp(prefix="bench_loop_osqp_"))
    n = int(duration / CONTROL_PERIOD_S) + 10
    law = TimedLaw(make_law("mpc" if name == "mpc-c" else name, c_lib), n)
    # overrun relaxed: the benchmark measures misses, it must not stop at the first one
    cfg = LoopConfig(controller="mpc" if name == "mpc-c" else name, rt_priority=priority, lock_memory=True,
                     overrun_ms=1000.0, reference="steps")
    rt = build_loop(cfg, sim=True, seed=seed, params=p, law=law)
    rig, monitor, loop = rt.rig, rt.monitor, rt.loop
    timed_sim = TimedSim(rig.sim)
    stats = loop.run(duration)
    j = np.asarray(stats.jitter_s) * 1e6
    starts = np.asarray(stats.jitter_s)
    period_j = np.abs(np.diff(starts)) * 1e6
    c = np.asarray(stats.compute_s) * 1e6
    ctrl = np.asarray(law.t[: min(law.n, len(law.t))]) * 1e6
    plant_mean = timed_sim.total / max(stats.cycles, 1) * 1e6
    m = min(len(c), len(ctrl))  # one step per cycle (always armed): cycle k ↔ step k
    rest = np.maximum(c[:m] - ctrl[:m] - plant_mean, 0.0)  # the plant's mean cost, not per cycle
    budget = _pct(ctrl, 99) * PI_FACTOR + _pct(rest, 99) * PI_FACTOR + I2C_PI_US
    return {"controller": name, "realtime": stats.realtime, "cycles": stats.cycles, "misses": stats.misses,
            "skipped": stats.skipped, "faults": [r.detail for r in monitor.reports],
            "release_jitter_us": (_pct(j, 50), _pct(j, 99), float(j.max())),
            "period_jitter_us": (_pct(period_j, 50), _pct(period_j, 99), float(period_j.max())),
            "controller_us": (_pct(ctrl, 50), _pct(ctrl, 99), float(ctrl.max())),
            "rest_us": (_pct(rest, 50), _pct(rest, 99), float(rest.max())), "plant_sim_mean_us": plant_mean,
            "pi_budget_us": budget, "final_deg": math.degrees(rig.sim.theta)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per controller (default 60)")
    ap.add_argument("--controllers", default="pid,mpc,mpc-c,empc", help="pid, mpc, mpc-c (generated C), empc, ...")
    ap.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority (0: none)")
    a = ap.parse_args(argv)
    print(f"loop benchmark: {a.duration:.0f} s per controller, 500 Hz, simulated rig in real time")
    fmt = lambda t: f"{t[0]:8.1f} {t[1]:8.1f} {t[2]:9.1f}"
    for name in a.controllers.split(","):
        r = run_one(name.strip(), a.duration, a.priority or None)
        print(f"\n== {r['controller']}  [{r['realtime']}]  cycles {r['cycles']}, deadline misses {r['misses']} "
              f"(skipped periods {r['skipped']}), faults {r['faults'] or 'none'}")
        print(f"   {'[µs]':28s} {'median':>8s} {'p99':>8s} {'max':>9s}")
        print(f"   {'release jitter':28s} {fmt(r['release_jitter_us'])}")
        print(f"   {'period jitter':28s} {fmt(r['period_jitter_us'])}")
        print(f"   {'controller step':28s} {fmt(r['controller_us'])}")
        print(f"   {'rest of cycle (no plant)':28s} {fmt(r['rest_us'])}   "
              f"(plant sim {r['plant_sim_mean_us']:.0f} µs/cycle excluded)")
        print(f"   estimated Pi 3 B+ cycle p99: {r['pi_budget_us']:.0f} µs of 2000 µs "
              f"({100 * r['pi_budget_us'] / 2000:.0f} %; ×{PI_FACTOR:.0f} Python work + {I2C_PI_US:.0f} µs I2C)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
