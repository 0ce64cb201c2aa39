"""``throttle-bench tune``: tune a controller over a seeded fleet by gradient, validate it held out.

    throttle-bench tune --controller pid --fleet 32 --seed 1 --cycle wltc3b --cycle us06
    throttle-bench tune --controller mpc ...

tunes (PID gains and filter; MPC weights and observer noise) on fleet seed S over the busiest
``--seconds`` of each ``--cycle`` (:mod:`benchmarks.tune`; minibatches of ``--batch-members``
throttles × ``--batch-seconds``), then runs the hand rule and the tuned settings on the exact
plant with the sensor chain: on the tuning fleet and cycles, and held out on fleet seed
``--validate-seed`` (default S + 1) over the benchmark cycles not tuned on, plus the step suite on
the calibration.  Writes the tuned settings (``--out``, the file ``throttle-bench run --tuning``
and :func:`mpc_throttle.control.catalog.load_tuning` read), a plot of the cost over iterations
and a before/after table (Markdown).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_tune", "cmd_tune", "TuneInputError"]


class TuneInputError(ValueError):
    """Bad input to ``throttle-bench tune`` (one line: what came, what is expected)."""


def add_tune(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune", help="tune a controller over a seeded fleet by gradient; validate held out",
                       description=__doc__.splitlines()[0])
    p.add_argument("--controller", default="pid", help="controller family to tune (pid, mpc)")
    p.add_argument("--fleet", type=int, default=32, help="throttles in the tuning fleet (default 32)")
    p.add_argument("--seed", type=int, default=1, help="seed of the tuning fleet (default 1)")
    p.add_argument("--validate-seed", type=int, default=None, help="seed of the held-out fleet (default seed + 1)")
    p.add_argument("--validate-fleet", type=int, default=None, help="throttles in the held-out fleet (default --fleet)")
    p.add_argument("--cycle", action="append", dest="cycles", metavar="NAME",
                   help="cycle to tune on (repeatable; default wltc3b and us06)")
    p.add_argument("--validate-cycle", action="append", dest="validate_cycles", metavar="NAME",
                   help="held-out cycle (repeatable; default: the benchmark cycles not tuned on)")
    p.add_argument("--seconds", type=float, default=300.0, help="busiest window of each tuning cycle [s] (300)")
    p.add_argument("--validate-seconds", type=float, default=60.0,
                   help="busiest window of each cycle in the validation runs [s] (60)")
    p.add_argument("--iters", type=int, default=60, help="optimiser iterations (default 60)")
    p.add_argument("--batch-members", type=int, default=8,
                   help="throttles per minibatch (default 8; 0: the whole fleet every iteration)")
    p.add_argument("--batch-seconds", type=float, default=10.0,
                   help="stretch of each cycle window per minibatch [s] (default 10; 0: the whole window)")
    p.add_argument("--method", choices=("gradient", "nelder-mead"), default="gradient",
                   help="gradient (Adam through the loop, default: it reached the lower held-out cost in "
                        "bench_tune) or nelder-mead (the derivative-free baseline on the same cost)")
    p.add_argument("--budget", type=float, default=None,
                   help="wall-time budget of the tuning [s] (default: none for the gradient; 600 for nelder-mead)")
    p.add_argument("--lr", type=float, default=0.05, help="Adam step size in the unconstrained space (0.05)")
    p.add_argument("--leads", action="store_true",
                   help="PID: tune its reference leads too (ref_lead, rate_lead; six parameters, default four)")
    p.add_argument("--trend", action="store_true",
                   help="with the α_ref trend predictor (PID: its leads on the predicted reference and the "
                        "predictor's gain and damping, the gains at the hand rule, four parameters; MPC: the "
                        "predicted preview, the weights and the predictor's two, eight)")
    p.add_argument("--risk", choices=("mean", "cvar"), default="mean", help="fleet aggregate of the cost")
    p.add_argument("--calibration", default="new", metavar="PRESET|FILE.json",
                   help="parameters the controller is built from (default new, as in run)")
    p.add_argument("--noise-seed", type=int, default=0, help="sensor noise of the validation runs (default 0)")
    p.add_argument("--out", default=None, help="tuned settings JSON (default tuning-CONTROLLER.json)")
    p.add_argument("--plot", default=None, help="cost-over-iterations PNG (default: beside --out, -cost.png)")
    p.add_argument("--table", default=None, help="before/after table, Markdown (default: beside --out, -table.md)")
    p.add_argument("--no-steps", action="store_true", help="skip the step suite of the validation")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_tune)


def _check(args: argparse.Namespace) -> dict[str, Any]:
    from benchmarks.loop.runner import DEFAULT_CYCLES
    from benchmarks.tune.space import SPACES
    from benchmarks.vehicle.cycles import cycle, list_cycles
    from mpc_throttle.model.files import check_output_path
    from mpc_throttle.model.presets import load_throttle

    name = str(args.controller).strip().lower()
    if name not in SPACES:
        raise TuneInputError(f"--controller {args.controller!r} cannot be tuned yet; choose from {', '.join(SPACES)}")
    if args.leads and name != "pid":
        raise TuneInputError(f"--leads is a PID option (its reference leads); --controller {name} has none")
    for flag, v in (("--fleet", args.fleet), ("--validate-fleet", args.validate_fleet)):
        if v is not None and not (1 <= v <= 4096):
            raise TuneInputError(f"{flag} must be a number of throttles in [1, 4096], got {v}")
    for flag, v in (("--seed", args.seed), ("--validate-seed", args.validate_seed), ("--noise-seed", args.noise_seed)):
        if v is not None and v < 0:
            raise TuneInputError(f"{flag} must be a non-negative integer, got {v}")
    for flag, v in (("--seconds", args.seconds), ("--validate-seconds", args.validate_seconds)):
        if not (math.isfinite(v) and 1.0 <= v <= 3600.0):
            raise TuneInputError(f"{flag} must be a window in [1, 3600] s, got {v!r}")
    if not (0 <= args.iters <= 10_000):
        raise TuneInputError(f"--iters must be in [0, 10000], got {args.iters}")
    if not (math.isfinite(args.lr) and 0 < args.lr <= 1.0):
        raise TuneInputError(f"--lr must be in (0, 1], got {args.lr!r}")
    if not (0 <= args.batch_members <= 4096):
        raise TuneInputError(f"--batch-members must be in [0, 4096] (0: the whole fleet), got {args.batch_members}")
    if args.batch_members > args.fleet:
        raise TuneInputError(f"--batch-members {args.batch_members} is more than the fleet's {args.fleet} throttles")
    bs = args.batch_seconds
    if not (math.isfinite(bs) and (bs == 0 or 1.0 <= bs <= args.seconds)):
        raise TuneInputError(f"--batch-seconds must be 0 (the whole window) or in [1, --seconds], got {bs!r}")
    if args.budget is not None and not (math.isfinite(args.budget) and args.budget > 0):
        raise TuneInputError(f"--budget must be a wall time > 0 s, got {args.budget!r}")
    cycles = [cycle(c).name for c in (args.cycles or ["wltc3b", "us06"])]
    held = args.validate_cycles or [c for c in DEFAULT_CYCLES if c not in cycles]
    held = [cycle(c).name for c in held]
    if not held:
        raise TuneInputError(f"no held-out cycle: every benchmark cycle is tuned on; give --validate-cycle "
                             f"(built in: {', '.join(list_cycles())})")
    out = Path(args.out if args.out else f"tuning-{name}.json")
    plot = Path(args.plot) if args.plot else out.with_name(out.stem + "-cost.png")
    table = Path(args.table) if args.table else out.with_name(out.stem + "-table.md")
    if len({out.resolve(), plot.resolve(), table.resolve()}) < 3:
        raise TuneInputError(f"--out, --plot and --table must be three different files, got {out}, {plot}, {table}")
    for what, p in (("--out", out), ("--plot", plot), ("--table", table)):
        check_output_path(p, what)
    return {"controller": name, "cycles": cycles, "held": held, "out": out, "plot": plot, "table": table,
            "calibration": load_throttle(args.calibration),
            "validate_seed": args.seed + 1 if args.validate_seed is None else args.validate_seed,
            "validate_fleet": args.fleet if args.validate_fleet is None else args.validate_fleet}


def _plain(x: Any) -> Any:
    """A JSON value: floats (None for non-finite), lists of them."""
    if np.ndim(x) == 0:
        v = float(x)
        return v if math.isfinite(v) else None
    return [_plain(v) for v in np.asarray(x)]


def _fmt(v: Any) -> str:
    return ", ".join(f"{x:.4g}" for x in v) if isinstance(v, (list, tuple)) else f"{v:.4g}"


def _pct(before: float, after: float) -> str:
    return f"{100.0 * (after / before - 1.0):+.1f} %" if before > 0 else "n/a"


def cmd_tune(args: argparse.Namespace) -> int:
    from benchmarks.tune.cost import CostSettings
    from benchmarks.tune.smooth_loop import SmoothLoop
    from benchmarks.tune.space import space
    from benchmarks.tune.tuner import (
        ExactRunner,
        Minibatch,
        build_batch,
        cycle_windows,
        tune,
        tune_nelder_mead,
        validate,
    )
    from mpc_throttle.control.catalog import TUNING_FORMAT
    from mpc_throttle.model.files import atomic_output, write_text_atomic
    from mpc_throttle.model.fleet import sample_fleet

    c = _check(args)
    say = (lambda *_: None) if args.quiet else (lambda text: print(text, flush=True))
    t0 = time.perf_counter()
    sp = space(c["controller"], leads=args.leads, trend=args.trend)
    s = SmoothLoop(chunk=250)
    cs = CostSettings(risk=args.risk)
    calib = c["calibration"]
    fleet = sample_fleet(args.fleet, args.seed)
    R, A, L = cycle_windows(c["cycles"], args.seconds, s.dt)
    batch = build_batch(fleet.members, calib, R, A, L, s)
    mb = args.batch_members or args.fleet
    mbs = args.batch_seconds or min(L) * s.dt
    stochastic = args.batch_members not in (0, args.fleet) or args.batch_seconds not in (0.0, args.seconds)
    data = Minibatch(batch, L, s, mb, min(mbs, min(L) * s.dt), seed=args.seed) if stochastic else batch
    how = (f"minibatches of {mb} throttles × {mbs:g} s" if stochastic else "the whole batch")
    say(f"tuning {c['controller']} ({args.method}) on {args.fleet} throttles (seed {args.seed}), "
        f"{', '.join(c['cycles'])}, busiest {args.seconds:g} s each, {how}; {args.iters} iterations")

    def progress(it, v):
        say(f"  iteration {it:3d}  cost {v:.5f}  ({time.perf_counter() - t0:.0f} s)")

    if args.method == "gradient":
        res = tune(sp, data, s, cs, iters=args.iters, lr=args.lr, progress=progress, budget_s=args.budget)
    else:
        res = tune_nelder_mead(sp, data, s, cs, budget_s=args.budget or 600.0)
    t_tune = time.perf_counter() - t0
    settings = {"hand": {}, "tuned": res.settings}
    # with --trend, z = 0 is the hand rule *with* the trend: the hand rule on main (no trend) is
    # measured in its own space, and both are the rows the tuned settings are compared with
    base = space(c["controller"], leads=args.leads) if args.trend else sp
    if args.trend:
        settings = {"hand + trend": sp.settings_json(sp.zero()), "tuned": res.settings}

    say(f"tuned in {t_tune:.0f} s; validating on the exact plant with the sensor chain")
    runner = ExactRunner(sp, s.dt)
    base_runner = ExactRunner(base, s.dt) if args.trend else runner
    vfleet = sample_fleet(c["validate_fleet"], c["validate_seed"])
    Rt, At, Lt = cycle_windows(c["cycles"], args.validate_seconds, s.dt)
    Rh, Ah, Lh = cycle_windows(c["held"], args.validate_seconds, s.dt)

    def both(members, R_, A_, L_):
        out = {}
        if args.trend:
            out.update(validate({"hand": {}}, members, calib, R_, A_, L_, args.noise_seed, s.dt, base, base_runner))
        out.update(validate(settings, members, calib, R_, A_, L_, args.noise_seed, s.dt, sp, runner))
        return out

    sets = {
        f"tuning fleet (seed {args.seed}), tuning cycles": both(fleet.members, Rt, At, Lt),
        f"held-out fleet (seed {c['validate_seed']}), held-out cycles ({', '.join(c['held'])})":
            both(vfleet.members, Rh, Ah, Lh),
    }
    names = list(next(iter(sets.values())))
    steps: dict[str, list[tuple[str, float, float]]] = {}
    if not args.no_steps:
        from benchmarks.loop.steps import run_step_suite
        from mpc_throttle.control.catalog import jax_law

        ratios = {}
        for k in names:
            st = settings.get(k, {})
            if c["controller"] != "pid":  # the catalogue's MPC has no trend predictor (the suite gives no target)
                st = {n: v for n, v in st.items() if n != "trend"}
            r = run_step_suite(jax_law(c["controller"], calib, s.dt, settings=st or None), calib)
            ratios[k] = [(m.case.name, float(m.ratio)) for m in r.metrics]
        steps = ratios
    t_all = time.perf_counter() - t0

    others = names[1:]
    lines = [f"# {c['controller']} tuned over a fleet ({TUNING_FORMAT})", "",
             f"Tuned on {args.fleet} throttles of fleet seed {args.seed}, busiest {args.seconds:g} s of "
             f"{', '.join(c['cycles'])} ({how}); {len(res.history) - 1} "
             f"{'Adam iterations' if args.method == 'gradient' else 'Nelder–Mead evaluations'}, {t_tune:.0f} s "
             f"(all, with validation: {t_all:.0f} s). Cost on the smooth model: first {res.history[0]:.4f}, "
             f"last {res.history[-1]:.4f}{' (minibatch costs: noisy)' if stochastic else ''}.", "",
             "Settings: " + ", ".join(f"{k} = {_fmt(v)}" for k, v in res.settings.items()) + ".", "",
             "Exact plant with the sensor chain, busiest "
             f"{args.validate_seconds:g} s of each cycle, per member RMS over its cycles [°]:", "",
             "| set | figure | " + " | ".join(names) + " | " + " | ".join(f"change, {k}" for k in others) + " |",
             "|---|---|" + "---|" * (len(names) + len(others))]
    for label, v in sets.items():
        h = v["hand"]
        for key, text in (("median_rms_deg", "plain RMS, median member"), ("worst_rms_deg", "plain RMS, worst member"),
                          ("median_settled_deg", "settled RMS, median member"),
                          ("worst_settled_deg", "settled RMS, worst member")):
            lines.append(f"| {label} | {text} | " + " | ".join(f"{v[k][key]:.4f}" for k in names) + " | "
                         + " | ".join(_pct(h[key], v[k][key]) for k in others) + " |")
    if steps:
        lines += ["", "Step suite on the calibration (settle time / time-optimal):", "",
                  "| move | " + " | ".join(names) + " | " + " | ".join(f"change, {k}" for k in others) + " |",
                  "|---|" + "---|" * (len(names) + len(others))]
        for i, (name, a) in enumerate(steps["hand"]):
            vals = [steps[k][i][1] for k in names]
            lines.append(f"| {name} | " + " | ".join(f"{x:.3f}" for x in vals) + " | "
                         + " | ".join(_pct(a, x) if math.isfinite(a) else "n/a" for x in vals[1:]) + " |")
    text = "\n".join(lines) + "\n"

    doc = {"format": TUNING_FORMAT, "controller": c["controller"], "settings": res.settings,
           "tuned_on": {"fleet": args.fleet, "seed": args.seed, "cycles": c["cycles"], "seconds": args.seconds,
                        "iterations": len(res.history) - 1, "lr": args.lr, "risk": args.risk, "leads": args.leads,
                        "trend": args.trend,
                        "method": args.method, "batch_members": mb, "batch_seconds": mbs if stochastic else None,
                        "calibration": args.calibration, "z": [float(v) for v in res.z]},
           "cost_history": res.history,
           "validation": {label: {name: {k: _plain(x) for k, x in figs.items()} for name, figs in v.items()}
                          for label, v in sets.items()},
           "step_ratios": {k: [[n, _plain(x)] for n, x in rows] for k, rows in steps.items()}}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(np.arange(len(res.history)), res.history, marker="o", ms=3)
    ax.set_xlabel("iteration" if args.method == "gradient" else "evaluation")
    ax.set_ylabel("fleet cost (hand rule = Σ weights)")
    ax.set_title(f"{c['controller']}: {args.fleet} throttles, {', '.join(c['cycles'])}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_output(c["plot"]) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    write_text_atomic(c["table"], text)
    write_text_atomic(c["out"], json.dumps(doc, indent=1, allow_nan=False) + "\n")
    say(text)
    say(f"wrote {c['out']}, {c['plot']}, {c['table']}")
    return 0
