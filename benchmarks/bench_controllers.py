"""Print the step-suite table of every controller on the new and the aged throttle, and the
per-step cost of each law in its Pi form (plain Python, no JAX).

    python -m benchmarks.bench_controllers            # all laws, both throttles, timing
    python -m benchmarks.bench_controllers --no-timing --warmup 10
    python -m benchmarks.bench_controllers --sensors      # angle through the ADS1115 (noise)

Every law is built from the ``new`` parameters (as shipped) and runs on the plant named in the
table: the ``aged_350k`` rows are "tuned for new, running on aged".  Every law is shown twice on
the aged throttle: straight from its (safe) start, and after ``--warmup`` seconds of random steps
on that throttle (what the adaptive laws are for; the PID's row is the like-for-like reference,
since a history of moves leaves every integrator charged).  One history is luck — the PID's
10→80 settles in 106 or 266 ms depending on which way the plate last stuck — so the warmed-up
rows are means over ``--histories`` seeded histories.  A summary then checks the issue's
targets and says plainly where one is missed ("no worse than the PID" allows one sample of settle
time, 0.05° of overshoot, 0.02° of steady-state error and 0.05° of ramp error).
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np

from benchmarks.loop.steps import STEP_SUITE, StepMetrics, StepSuiteResult, run_step_suite
from mpc_throttle.model.presets import preset
from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["main", "laws", "pi_step_cost_us"]

DT = CONTROL_PERIOD_S  #: control period [s]; "no worse" allows one sample of settle time, 0.05° overshoot, 0.02° sse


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


def mean_over(runs: list[StepSuiteResult]) -> StepSuiteResult:
    """One result whose figures are the means over ``runs`` (the same law and moves, different
    warm-up histories); a move counts as stable only if it was stable in every run."""
    metrics = []
    for i, m in enumerate(runs[0].metrics):
        ms = [r.metrics[i] for r in runs]
        mean = {f: float(np.mean([getattr(x, f) for x in ms]))
                for f in ("settle_s", "t_opt_s", "ratio", "overshoot_deg", "sse_deg", "cycle_deg", "effort",
                          "ramp_err_deg")}
        metrics.append(StepMetrics(m.case, reversals=int(round(np.mean([x.reversals for x in ms]))),
                                   stable=all(x.stable for x in ms), **mean))
    return StepSuiteResult(runs[0].law_name, runs[0].plant_name, metrics)


def _worse(res: StepSuiteResult, ref: StepSuiteResult) -> list[str]:
    """The moves on which ``res`` is worse than ``ref`` (one sample of settle time, 0.05° of
    overshoot, 0.02° of steady-state error and 0.05° of ramp error allowed), with why."""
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
    return worse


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
    for (name, plant, warm), res in results.items():
        if plant != "aged_350k" or name.startswith("PID"):
            continue
        # like with like: from rest against the PID from rest, after the warm-ups against the PID
        # after the same warm-ups (same reference histories, means over them); also against the
        # PID from rest
        refs = [("PID(new) from rest", results.get(("PID", "aged_350k", 0.0)))]
        if warm:
            refs.insert(0, ("PID(new) after the same warm-ups", results.get(("PID", "aged_350k", warm))))
        for ref_name, ref in refs:
            if ref is None:
                continue
            worse = _worse(res, ref)
            tag = f"{name} ({f'after {warm:.0f} s warm-ups' if warm else 'from its safe start'})"
            out.append(f"{tag:<34} vs {ref_name}: "
                       + ("no worse on any move" if not worse else "worse on " + "; ".join(worse)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_controllers", description=__doc__.splitlines()[0])
    ap.add_argument("--warmup", type=float, default=10.0, help="learning time for STR/MRAC on aged [s]")
    ap.add_argument("--histories", type=int, default=5,
                    help="warm-up histories (seeds) averaged for the warmed-up rows")
    ap.add_argument("--no-timing", action="store_true", help="skip the Pi-form timing")
    ap.add_argument("--sensors", action="store_true",
                    help="measure through the potentiometers and the ADS1115 (seeded noise)")
    args = ap.parse_args(argv)
    if args.histories < 1:
        ap.error(f"--histories must be ≥ 1, got {args.histories}")

    new = preset("new")
    results: dict[tuple[str, str, float], StepSuiteResult] = {}
    for law in laws():
        for plant in ("new", "aged_350k"):
            warms = [0.0]
            if plant == "aged_350k" and law.name.startswith(("STR", "MRAC", "PID")) and args.warmup > 0:
                warms.append(args.warmup)
            for warm in warms:
                label = law.name if not warm else f"{law.name}+w"
                runs = [run_step_suite(law, new, plant_params=preset(plant), plant_name=plant,
                                       law_name=label, warmup_s=warm, warmup_seed=seed, sensors=args.sensors)
                        for seed in (range(args.histories) if warm else (0,))]
                res = runs[0] if len(runs) == 1 else mean_over(runs)
                results[law.name, plant, warm] = res
                print(res.table())
                if len(runs) > 1:
                    print(f"{'':<23}(mean over {len(runs)} warm-up histories, seeds 0–{len(runs) - 1}; "
                          "worst settle ms: " + ", ".join(
                              f"{m.case.name} {1e3 * max(r.metrics[i].settle_s for r in runs):.0f}"
                              for i, m in enumerate(res.metrics) if not m.case.is_ramp) + ")")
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
