"""The gradient tuner against the derivative-free baseline, on the same wall-time budget.

    python -m benchmarks.bench_tune [--fleet 4] [--seconds 5] [--budget 240] [--seed 1]

Both start from the hand rule (z = 0) on the same tuning problem (fleet seed S, the busiest
``--seconds`` of wltc3b and us06, the step moves; :mod:`benchmarks.tune`): Adam with ``jax.grad``
through the smooth closed loop, and scipy's Nelder–Mead on the cost's value alone.  Each gets
``--budget`` seconds of wall time, compile included.  Printed: at fractions of the budget, each
method's best tuning cost so far and that iterate's held-out cost (fleet seed S + 1, the busiest
``--seconds`` of nedc, ftp75 and hwfet, normalised by the hand rule there: 1.0 = the hand
rule's cost is Σ weights, as on the tuning set).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from benchmarks.tune.cost import NORMED, CostSettings, hand_norms
    from benchmarks.tune.smooth_loop import SmoothLoop
    from benchmarks.tune.space import PIDSpace
    from benchmarks.tune.tuner import build_batch, cycle_windows, loss_and_grad, tune, tune_nelder_mead
    from mpc_throttle._jax import jnp
    from mpc_throttle.model.fleet import sample_fleet
    from mpc_throttle.model.presets import load_throttle

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fleet", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--budget", type=float, default=240.0, help="wall time per method [s]")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    if not (a.fleet >= 1 and a.seconds >= 1.0 and a.budget > 0 and a.seed >= 0):
        print("bench_tune: error: --fleet ≥ 1, --seconds ≥ 1, --budget > 0 and --seed ≥ 0 are needed")
        return 2
    s = SmoothLoop(chunk=250)
    cs = CostSettings()
    sp = PIDSpace()
    calib = load_throttle("new")
    R, A, L = cycle_windows(["wltc3b", "us06"], a.seconds, s.dt)
    train = build_batch(sample_fleet(a.fleet, a.seed).members, calib, R, A, L, s)
    Rh, Ah, Lh = cycle_windows(["nedc", "ftp75", "hwfet"], a.seconds, s.dt)
    held = build_batch(sample_fleet(a.fleet, a.seed + 1).members, calib, Rh, Ah, Lh, s)

    t0 = time.perf_counter()
    vg = loss_and_grad(sp, s, cs)  # the held-out evaluation (outside both budgets)
    one = {k: jnp.asarray(np.float64(1.0)) for k in NORMED}
    held_norms = {k: jnp.asarray(np.float64(v)) for k, v in
                  hand_norms(vg(jnp.asarray(sp.zero()), held, one)[0][1][1]).items()}

    def held_cost(z):
        return float(vg(jnp.asarray(z), held, held_norms)[0][0])

    train_norms = hand_norms(vg(jnp.asarray(sp.zero()), train, one)[0][1][1])
    print(f"held-out evaluator and the hand rule's norms ready in {time.perf_counter() - t0:.0f} s (not counted)")
    # each method compiles its own function inside its budget (Adam: value and gradient; Nelder–Mead: value)
    runs = {"gradient (Adam)": tune(sp, train, s, cs, iters=100_000, lr=0.05, budget_s=a.budget),
            "Nelder–Mead": tune_nelder_mead(sp, train, s, cs, budget_s=a.budget, norms=train_norms)}
    print(f"PID, {a.fleet} throttles, busiest {a.seconds:g} s; budget {a.budget:g} s per method (compile included)")
    print(f"{'method':16s} {'wall s':>7s} {'evals':>6s} {'tuning cost':>12s} {'held-out cost':>14s}")
    for name, res in runs.items():
        for frac in (0.25, 0.5, 0.75, 1.0):
            t_lim = frac * a.budget
            done = [(k, t, z) for k, (t, z) in enumerate(res.path) if t <= t_lim]
            if not done:
                print(f"{name:16s} {t_lim:7.0f} {0:6d} {'(compiling)':>12s}")
                continue
            k, t, z = done[-1]
            best = min(res.history[: k + 1])
            print(f"{name:16s} {t:7.0f} {k + 1:6d} {best:12.4f} {held_cost(z):14.4f}")
        print(f"{'':16s} settings {res.settings}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
