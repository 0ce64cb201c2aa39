"""The Pi loop: instructions per cycle → the Pi 3 B+ budget (C and Python runtimes), and timing here.

    python -m benchmarks.bench_loop                      # counts (C and Python) + 20 s real time per C law
    python -m benchmarks.bench_loop --duration 60 --python-realtime   # also the Python loop in real time
    python -m benchmarks.bench_loop --no-count --controllers pid      # real time only

**The budget** comes from instruction counts (:mod:`benchmarks.bench_loop_cost`: callgrind per
cycle, the x86-64 → AArch64 ratio counted under qemu, an IPC and clock for the Cortex-A53, plus
the I2C and PWM I/O).  **On this machine** the C runtime runs on its simulated back-end in real
time under the supervisor (SCHED_FIFO 50 and mlockall when permitted) and prints release and period
jitter and deadline misses; ``--python-realtime`` runs the Python loop the same way (below).

The Python loop in real time (``--python-realtime``):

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

    def step(self, state, r, y, **kw):  # kw: the target α_ref (the loop passes it to laws that take it)
        t0 = time.perf_counter()
        out = self._step(state, r, y, **kw)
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


def run_c(name: str, duration: float, priority: int | None, work: str) -> dict:
    """The C runtime on its simulated back-end in real time under the supervisor."""
    import os

    from deploy_pi import runtime_c as R
    from deploy_pi.safety import SafetySettings
    from deploy_pi.supervisor import Supervisor, prepare_runtime
    from mpc_throttle.model.presets import preset
    from mpc_throttle.model.sensors import DEFAULT_SENSORS, Calibration

    p = preset("new")
    prog, lib = prepare_runtime(name, p, os.path.join(work, f"rt-{name}"))
    # overrun relaxed: the benchmark measures misses, it must not stop at the first one
    cfg = R.make_config(name, p, Calibration.of(DEFAULT_SENSORS), SafetySettings(link_timeout_s=None, overrun_s=1.0),
                        reference=R.reference_schedule("steps"), sup_timeout_s=0.5, realtime_priority=priority,
                        lock_memory=True)
    sup = Supervisor(prog, lib, cfg, R.pack_params(name, p))
    sup.start()
    st = sup.run(duration)
    late = np.asarray(st.jitter_s) * 1e6
    period = np.abs(np.diff(late))
    comp = np.asarray(st.compute_s) * 1e6
    return {"controller": name, "cycles": st.cycles, "misses": st.misses, "skipped": st.skipped,
            "faults": st.faults, "release_jitter_us": (_pct(late, 50), _pct(late, 99), float(late.max())),
            "period_jitter_us": (_pct(period, 50), _pct(period, 99), float(period.max())),
            "compute_us": (_pct(comp, 50), _pct(comp, 99), float(comp.max())),
            "final_deg": math.degrees(sup.status_at_stop["theta"])}


def main(argv: list[str] | None = None) -> int:
    import tempfile

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="real-time seconds per controller (default 20)")
    ap.add_argument("--controllers", default="pid,mpc,mpc-daqp,empc",
                    help="C runtime laws for the real-time runs (pid, mpc, mpc-daqp, empc)")
    ap.add_argument("--py-controllers", default="pid,mpc,mpc-c,empc",
                    help="Python loop laws (counts; with --python-realtime also real time)")
    ap.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority (0: none)")
    ap.add_argument("--no-count", action="store_true", help="skip the instruction counts (valgrind, qemu)")
    ap.add_argument("--python-realtime", action="store_true", help="also run the Python loop in real time")
    a = ap.parse_args(argv)
    work = tempfile.mkdtemp(prefix="bench_loop_")
    c_names = [n.strip() for n in a.controllers.split(",") if n.strip()]
    py_names = [n.strip() for n in a.py_controllers.split(",") if n.strip()]
    if not a.no_count:
        from benchmarks.bench_loop_cost import budget_table, format_table

        print("== instructions per cycle and the estimated Pi 3 B+ p99 CPU time per cycle (I/O included)")
        print(format_table(budget_table(work, c_controllers=c_names, py_controllers=py_names)))
    fmt = lambda t: f"{t[0]:8.1f} {t[1]:8.1f} {t[2]:9.1f}"
    for name in c_names if a.duration > 0 else []:
        r = run_c(name, a.duration, a.priority or None, work)
        print(f"\n== C runtime {r['controller']}, {a.duration:.0f} s in real time (simulated back-end): cycles "
              f"{r['cycles']}, deadline misses {r['misses']} (skipped periods {r['skipped']}), faults {r['faults']}")
        print(f"   {'[µs]':28s} {'median':>8s} {'p99':>8s} {'max':>9s}")
        print(f"   {'release jitter':28s} {fmt(r['release_jitter_us'])}")
        print(f"   {'period jitter':28s} {fmt(r['period_jitter_us'])}")
        print(f"   {'cycle (with the plant sim)':28s} {fmt(r['compute_us'])}")
    if not a.python_realtime:
        return 0
    print(f"\nPython loop: {a.duration:.0f} s per controller, 500 Hz, simulated rig in real time")
    for name in py_names:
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
