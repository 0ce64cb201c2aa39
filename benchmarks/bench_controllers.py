"""Print the step-suite table of every controller on the new and the aged throttle, and the
per-step cost of each law in its Pi form (plain Python, no JAX).

    python -m benchmarks.bench_controllers            # all laws, both throttles, timing
    python -m benchmarks.bench_controllers --no-timing --warmup 10
    python -m benchmarks.bench_controllers --sensors      # angle through the ADS1115 (noise)

Every law is built from the ``new`` parameters (as shipped) and runs on the plant named in the
table: the ``aged_350k`` rows are "tuned for new, running on aged".  The adaptive laws (STR,
MRAC) are shown twice on the aged throttle: straight from their safe start, and after ``--warmup``
seconds of random steps on that throttle (what they are for).  A summary then checks the issue's
targets and says plainly where one is missed ("no worse than the PID" allows one sample of settle
time, 0.05° of overshoot and 0.02° of steady-state error).
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np

from benchmarks.steps import STEP_SUITE, StepSuiteResult, run_step_suite
from mpc_throttle.model.presets import preset

__all__ = ["main", "laws", "pi_step_cost_us"]

DT = 0.002  #: control period [s]; "no worse" allows one sample of settle time, 0.05° overshoot, 0.02° sse


def laws() -> list[Any]:
    """The laws of issue 4, with their default (parameter-derived) tunings."""
    from mpc_throttle.control.mrac import MRAC
    from mpc_throttle.control.pid import PID
    from mpc_throttle.control.str_ import STR

    return [PID(), PID(ptos=False, name="PID-lin"), STR(), MRAC(), MRAC(rule="lyapunov", name="MRAC-lyap")]


def pi_step_cost_us(law: Any, n: int = 20000, seed: int = 0) -> float:
    """Median cost of one ``law.step_py`` call [µs] in CPython over a closed-loop random trace.

    The plant is simulated first (outside the timing); the law is then timed on the recorded
    (r, y) sequence in blocks of 1000 steps, and the median block is reported.
    """
    from mpc_throttle.model.plant_py import step_py

    p = preset("new")
    rng = np.random.default_rng(seed)
    refs = [float(x) for x in np.repeat(rng.uniform(5, 80, n // 200 + 1), 200)[:n] * math.pi / 180]
    s = law.init_py(p, refs[0], refs[0])
    th, om, ys = refs[0], 0.0, []
    for r in refs:
        ys.append(th)
        s, u = law.step_py(s, r, th)
        th, om = step_py(p, th, om, u)
    step = law.step_py
    s = law.init_py(p, refs[0], refs[0])
    blocks = []
    for b in range(0, n, 1000):
        t0 = time.perf_counter()
        for k in range(b, min(b + 1000, n)):
            s, _ = step(s, refs[k], ys[k])
        blocks.append((time.perf_counter() - t0) / (min(b + 1000, n) - b))
    return 1e6 * float(np.median(blocks))


def _summary(results: dict[tuple[str, str, float], StepSuiteResult]) -> list[str]:
    out = []
    for plant in ("new", "aged_350k"):
        res = results.get(("PID", plant, 0.0))
        if res is None:
            continue
        for m in res.metrics:
            if m.case.large:
                ok = m.ratio <= 2.0 and m.overshoot_deg <= 0.5 and m.sse_deg <= 0.1
                out.append(f"PID on {plant:<10} {m.case.name:<8} ratio {m.ratio:.2f} ≤ 2, overshoot "
                           f"{m.overshoot_deg:.3f}° ≤ 0.5, sse {m.sse_deg:.3f}° ≤ 0.1: {'met' if ok else 'MISSED'}")
    ref = results.get(("PID", "aged_350k", 0.0))
    if ref is not None:
        for (name, plant, warm), res in results.items():
            if plant != "aged_350k" or name.startswith("PID"):
                continue
            worse = []
            for m, r in zip(res.metrics, ref.metrics):
                why = []
                if m.settle_s > r.settle_s + 1.5 * DT:
                    why.append(f"settle {1e3 * m.settle_s:.0f} vs {1e3 * r.settle_s:.0f} ms")
                if m.overshoot_deg > r.overshoot_deg + 0.05:
                    why.append(f"overshoot {m.overshoot_deg:.2f}°")
                if m.sse_deg > r.sse_deg + 0.02:
                    why.append(f"sse {m.sse_deg:.3f}°")
                if m.case.is_ramp and m.ramp_err_deg > r.ramp_err_deg + 0.05:
                    why.append(f"ramp error {m.ramp_err_deg:.2f}°")
                if why:
                    worse.append(f"{m.case.name} ({', '.join(why)})")
            tag = f"{name} ({f'after {warm:.0f} s warm-up' if warm else 'from its safe start'})"
            out.append(f"{tag:<34} vs PID(new) on aged_350k: "
                       + ("no worse on any move" if not worse else "worse on " + "; ".join(worse)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_controllers", description=__doc__.splitlines()[0])
    ap.add_argument("--warmup", type=float, default=10.0, help="learning time for STR/MRAC on aged [s]")
    ap.add_argument("--no-timing", action="store_true", help="skip the Pi-form timing")
    ap.add_argument("--sensors", action="store_true",
                    help="measure through the potentiometers and the ADS1115 (seeded noise)")
    args = ap.parse_args(argv)

    new = preset("new")
    results: dict[tuple[str, str, float], StepSuiteResult] = {}
    for law in laws():
        for plant in ("new", "aged_350k"):
            warms = [0.0]
            if plant == "aged_350k" and law.name.startswith(("STR", "MRAC")) and args.warmup > 0:
                warms.append(args.warmup)
            for warm in warms:
                label = law.name if not warm else f"{law.name}+w"
                res = run_step_suite(law, new, plant_params=preset(plant), plant_name=plant,
                                     law_name=label, warmup_s=warm, sensors=args.sensors)
                results[law.name, plant, warm] = res
                print(res.table())
                print()
    print("moves:", ", ".join(c.name for c in STEP_SUITE), "(ratio = settle / time-optimal bang-bang)")
    print("\n".join(_summary(results)))

    if not args.no_timing:
        print("\nper-step cost of the Pi form (plain Python, CPython, this machine):")
        for law in laws():
            print(f"  {law.name:<10} {pi_step_cost_us(law):7.1f} µs/step")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
