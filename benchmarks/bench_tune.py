"""The gradient tuner against the derivative-free baseline, on the same wall-time budget.

    python -m benchmarks.bench_tune [--controller pid|mpc] [--leads] [--fleet 4] [--seconds 5] [--budget 240] [--seed 1]

Both start from the hand rule (z = 0) on the same tuning problem (fleet seed S, the busiest
``--seconds`` of wltc3b and us06, the step moves; :mod:`benchmarks.tune`): Adam with ``jax.grad``
through the smooth closed loop, and scipy's Nelder–Mead on the cost's value alone.  Each gets
``--budget`` seconds of wall time, compile included.  Printed: at fractions of the budget, each
method's best tuning cost so far and that iterate's held-out cost (fleet seed S + 1, the busiest
``--seconds`` of nedc, ftp75 and hwfet, normalised by the hand rule there: 1.0 = the hand
rule's cost is Σ weights, as on the tuning set).  At the end, the hand rule and both end points
on the exact plant with the sensor chain, held out.

    python -m benchmarks.bench_tune --fidelity [--fleet 4] [--seed 1]

prints instead how well the tuning loop predicts the exact plant: for the hand PID and PID gains
moved off it, the median member's plain and settled RMS on the held-out fleet and cycles (busiest
30 s) from the exact plant with the sensor chain and from the smooth loop with either friction
model (``stick``, the default, and ``tanh``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from benchmarks.tune.cost import CostSettings, hand_norms
    from benchmarks.tune.smooth_loop import SmoothLoop
    from benchmarks.tune.space import space
    from benchmarks.tune.tuner import (
        build_batch,
        cycle_windows,
        loss_and_grad,
        tune,
        tune_nelder_mead,
        unit_norms,
        validate,
    )
    from mpc_throttle._jax import jnp
    from mpc_throttle.model.fleet import sample_fleet
    from mpc_throttle.model.presets import load_throttle

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", choices=("pid", "mpc"), default="pid")
    ap.add_argument("--fleet", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--budget", type=float, default=240.0, help="wall time per method [s]")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--leads", action="store_true", help="PID: its reference leads tuned too (six parameters)")
    ap.add_argument("--fidelity", action="store_true", help="the smooth loops against the exact plant")
    a = ap.parse_args(argv)
    if not (a.fleet >= 1 and a.seconds >= 1.0 and a.budget > 0 and a.seed >= 0):
        print("bench_tune: error: --fleet ≥ 1, --seconds ≥ 1, --budget > 0 and --seed ≥ 0 are needed")
        return 2
    if a.leads and a.controller != "pid":
        print("bench_tune: error: --leads is a PID option (its reference leads)")
        return 2
    if a.fidelity:
        return fidelity(a.fleet, a.seed)
    s = SmoothLoop(chunk=250)
    cs = CostSettings()
    sp = space(a.controller, leads=a.leads)
    calib = load_throttle("new")
    R, A, L = cycle_windows(["wltc3b", "us06"], a.seconds, s.dt)
    train = build_batch(sample_fleet(a.fleet, a.seed).members, calib, R, A, L, s)
    Rh, Ah, Lh = cycle_windows(["nedc", "ftp75", "hwfet"], a.seconds, s.dt)
    held_members = sample_fleet(a.fleet, a.seed + 1).members
    held = build_batch(held_members, calib, Rh, Ah, Lh, s)

    t0 = time.perf_counter()
    vg = loss_and_grad(sp, s, cs)  # the held-out evaluation (outside both budgets)
    one = unit_norms(int(train.step_end.shape[0]))
    held_norms = {k: jnp.asarray(np.asarray(v, dtype=float)) for k, v in
                  hand_norms(vg(jnp.asarray(sp.zero()), held, one)[0][1][1]).items()}

    def held_cost(z):
        return float(vg(jnp.asarray(z), held, held_norms)[0][0])

    train_norms = hand_norms(vg(jnp.asarray(sp.zero()), train, one)[0][1][1])
    print(f"held-out evaluator and the hand rule's norms ready in {time.perf_counter() - t0:.0f} s (not counted)")
    # each method compiles its own function inside its budget (Adam: value and gradient; Nelder–Mead: value)
    runs = {"gradient (Adam)": tune(sp, train, s, cs, iters=100_000, lr=0.05, budget_s=a.budget),
            "Nelder–Mead": tune_nelder_mead(sp, train, s, cs, budget_s=a.budget, norms=train_norms)}
    print(f"{a.controller.upper()} ({sp.size} parameters), {a.fleet} throttles, busiest {a.seconds:g} s; "
          f"budget {a.budget:g} s per method (compile included)")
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
    # the end points on the exact plant with the sensor chain, held out (seed S + 1, held-out cycles)
    zs = {"hand": sp.zero(), **{name: res.z for name, res in runs.items()}}
    v = validate(zs, held_members, calib, Rh, Ah, Lh, 0, s.dt, sp)
    print("exact plant, held out: median / worst member plain RMS, median settled RMS [deg]")
    for name, fig in v.items():
        print(f"{name:16s} {fig['median_rms_deg']:.4f} / {fig['worst_rms_deg']:.4f}   {fig['median_settled_deg']:.4f}")
    return 0


def fidelity(fleet: int, seed: int) -> int:
    """The smooth loops' RMS figures against the exact plant's, for PID settings around the hand rule."""
    from benchmarks.tune.cost import CostSettings, member_terms
    from benchmarks.tune.smooth_loop import SmoothLoop
    from benchmarks.tune.space import PIDSpace
    from benchmarks.tune.tuner import build_batch, cycle_windows, validate
    from mpc_throttle._jax import jax, jnp
    from mpc_throttle.model.fleet import sample_fleet
    from mpc_throttle.model.presets import load_throttle

    sp = PIDSpace()
    calib = load_throttle("new")
    members = sample_fleet(fleet, seed + 1).members
    R, A, L = cycle_windows(["nedc", "ftp75", "hwfet"], 30.0, 0.002)
    moved = {"K_I x1.65": (1, 0.5), "K_P x1.35": (0, 0.3), "K_D x1.35": (2, 0.3), "K_I x0.6": (1, -0.5)}
    zs = {"hand": sp.zero(), **{k: np.eye(sp.size)[i] * v for k, (i, v) in moved.items()}}
    ex = validate(zs, members, calib, R, A, L, 0, 0.002, sp)
    rows = {k: [ex[k]["median_rms_deg"], ex[k]["median_settled_deg"]] for k in zs}
    for fr, sub, age in (("stick", 10, 6), ("tanh", 5, 3)):
        s = SmoothLoop(friction=fr, substeps=sub, age_substeps=age, chunk=500)
        b = build_batch(members, calib, R, A, L, s)
        f = jax.jit(lambda z, b, s=s: member_terms(sp.law(z, s.dt), b, s, CostSettings()))
        for k, z in zs.items():
            t = f(jnp.asarray(z), b)
            rows[k] += [float(np.median(np.sqrt(t["track"]))), float(np.median(np.sqrt(t["settled"])))]
    print(f"PID, {fleet} throttles of fleet seed {seed + 1}, busiest 30 s of nedc, ftp75, hwfet; median member [deg]")
    print(f"{'settings':12s} {'exact plain':>11s} {'settled':>8s} {'stick plain':>11s} {'settled':>8s} "
          f"{'tanh plain':>10s} {'settled':>8s}")
    for k, v in rows.items():
        print(f"{k:12s} {v[0]:11.4f} {v[1]:8.4f} {v[2]:11.4f} {v[3]:8.4f} {v[4]:10.4f} {v[5]:8.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
