"""The step suite of the MPC built from each throttle's own parameters: presets and a seeded fleet.

For every preset and ``--fleet`` throttles of :func:`mpc_throttle.model.fleet.sample_fleet`
(seed ``--seed``), the online MPC is built from that throttle's parameters and runs the step
suite of :mod:`benchmarks.loop.steps` on the exact plant (500 Hz).  Prints, per throttle, the
ratio to the time-optimal bound of every move, the worst overshoot past the target and the worst
steady-state error, and a summary against the issue's targets (every move ≤ 1.3×, the
large moves ≤ 1.12×, no overshoot beyond the band, sse ≤ 0.02°):

    python -m benchmarks.bench_mpc_steps                 # presets + 10 fleet throttles, seed 0
    python -m benchmarks.bench_mpc_steps --fleet 20 --seed 3
    python -m benchmarks.bench_mpc_steps --law empc      # the explicit law (a table per throttle)
    python -m benchmarks.bench_mpc_steps --set q_omega=0.3 --set no_overshoot=False   # other settings
    python -m benchmarks.bench_mpc_steps --no-target     # the online law given no target (as a loop
                                                         # that passes none: the QP of the settings)

The suite's reference is a step, so the target α_ref a setpoint limit would head to is the
reference itself: the online law is given it as ``target=`` (its QP with the target,
``MPCSettings.with_target``) unless ``--no-target``.  Also counts the online law's failed solves
(its fallback to the LQR tail law).
"""

from __future__ import annotations

import argparse
import ast
import time

from benchmarks.loop.steps import run_step_suite
from mpc_throttle.control.mpc import MPC, ExplicitMPC, ExplicitSettings, MPCError, MPCSettings
from mpc_throttle.model.fleet import sample_fleet
from mpc_throttle.model.presets import preset, preset_names


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fleet", type=int, default=10, help="fleet throttles besides the presets (default 10)")
    ap.add_argument("--seed", type=int, default=0, help="fleet seed (default 0)")
    ap.add_argument("--law", choices=("mpc", "empc"), default="mpc", help="online (default) or explicit law")
    ap.add_argument("--only", default=None, help="comma-separated throttle names to run (default: all)")
    ap.add_argument("--no-target", action="store_true",
                    help="online law: pass no target (the QP of the settings, as a loop without one)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="an MPCSettings field (Python literal), repeatable")
    args = ap.parse_args(argv)
    try:
        overrides = {k.strip(): ast.literal_eval(v.strip()) for k, v in (x.split("=", 1) for x in args.set)}
        settings = MPCSettings(**overrides)
    except (ValueError, TypeError, SyntaxError, MPCError) as exc:
        ap.error(f"--set takes NAME=VALUE with an MPCSettings field and a Python literal: {exc}")
    throttles = [(name, preset(name)) for name in preset_names()]
    if args.fleet > 0:
        fleet = sample_fleet(args.fleet, args.seed)
        throttles += [(f"fleet{args.seed}-{i}", p) for i, p in enumerate(fleet.members)]
    if args.only:
        keep = {x.strip() for x in args.only.split(",")}
        throttles = [(n, p) for n, p in throttles if n in keep]
    t0 = time.perf_counter()
    n_fallback = n_rescued = 0
    worst_all = worst_large = worst_os = worst_sse = 0.0
    fails: list[str] = []
    header = None
    for name, p in throttles:
        if args.law == "mpc":
            law = MPC(settings)
            states: list = []
            give = not args.no_target

            def init(pp, y0, r0, law=law, states=states):
                states.append(law.init(pp, y0, r0))
                return states[-1]

            def step(state, r, y, law=law, states=states, give=give):
                states[-1], u = law.step(state, r, y, target=r if give else None)
                return states[-1], u

            res = run_step_suite(law, p, backend="python", plant_name=name, init_fn=init, step_fn=step)
            n_fallback += sum(st.n_fallback for st in states)
            n_rescued += sum(sv.n_rescued for st in states for sv in (st.solver, st.t_solver) if sv is not None)
        else:
            res = run_step_suite(ExplicitMPC(ExplicitSettings(mpc=settings)), p, backend="python", plant_name=name)
        moves = [m for m in res.metrics if m.ratio == m.ratio]  # the ramp case has no bound (nan)
        if header is None:
            header = "throttle".ljust(14) + "".join(f"{m.case.name:>9}" for m in moves) + "  overshoot°   sse°"
            print(header)
        row = name.ljust(14) + "".join(f"{m.ratio:>9.2f}" for m in moves)
        os_ = max(m.overshoot_deg for m in res.metrics)
        sse = max(m.sse_deg for m in res.metrics)
        print(row + f"{os_:>11.3f}{sse:>8.3f}")
        for m in moves:
            worst_all = max(worst_all, m.ratio)
            if m.case.large:
                worst_large = max(worst_large, m.ratio)
            if m.ratio > 1.3 or (m.case.large and m.ratio > 1.12):
                fails.append(f"{name} {m.case.name} {m.ratio:.2f}")
        worst_os, worst_sse = max(worst_os, os_), max(worst_sse, sse)
    print(f"\n{len(throttles)} throttles in {time.perf_counter() - t0:.0f} s: worst ratio {worst_all:.2f} "
          f"(target ≤ 1.3), worst large-move ratio {worst_large:.2f} (≤ 1.12), worst overshoot "
          f"{worst_os:.3f}° (≤ 0.1: none beyond the band), worst sse {worst_sse:.3f}° (≤ 0.02)")
    print(f"moves over their target: {len(fails)}" + (": " + ", ".join(fails) if fails else ""))
    if args.law == "mpc":
        print(f"failed solves (fallback to the LQR tail law): {n_fallback}; solves ADMM did not finish and "
              f"the active-set method did: {n_rescued}")


if __name__ == "__main__":
    main()
