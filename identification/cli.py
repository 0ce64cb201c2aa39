"""``throttle-ident``: identify throttle parameters from a log, or write identification inputs.

    throttle-ident fit LOG.csv --method hysteresis|batch-ls|mhe|ekf|ukf [--prior new|FILE.json]
                   [--K 0.0306] [--out params.json] [--report report.json] [--plot fit.png]
    throttle-ident experiment sweep|steps|wltc --out FILE.csv [--duration S] [--seed N]
                   [--amplitude PCT --period S --periods N] [--simulate PRESET|FILE.json]

``fit`` prints the identified K-normalised figures with their standard deviations; ``--out``
writes absolute :class:`ThrottleParams` JSON (K held at ``--K``, default the prior's), ``--plot``
draws the data with the identified hysteresis band (and, for the hysteresis method, the six region
lines).  ``experiment`` writes the input to run on a rig: ``sweep`` as ``time_s,u_pct`` (open loop),
``steps``/``wltc`` as ``time_s,theta_ref_deg`` (closed loop); with ``--simulate`` it runs that
experiment on the model instead and writes the resulting log (``time_s,u_pct,theta_deg``).
Exit status 2 with a one-line reason on bad input.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["main", "build_parser", "METHODS"]

METHODS = ("hysteresis", "batch-ls", "mhe", "ekf", "ukf")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="throttle-ident", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit", help="identify parameters from a time_s,u_pct,theta_deg log")
    f.add_argument("log", help="CSV log with columns time_s,u_pct,theta_deg (extra columns ignored)")
    f.add_argument("--method", choices=METHODS, default="batch-ls")
    f.add_argument("--prior", default="new",
                   help="preset name (new, aged_350k, hot, cold) or a params JSON: start point, spring "
                        "figures for mhe/ekf/ukf, end stops")
    f.add_argument("--K", type=float, default=None, help="motor gain K [N·m/%%] to hold (default: the prior's)")
    f.add_argument("--fit-limp-home", choices=("auto", "yes", "no"), default="auto",
                   help="batch-ls: fit the limp-home edges (auto: when the data cross the band)")
    f.add_argument("--out", help="write the identified ThrottleParams (SI JSON) here")
    f.add_argument("--report", help="write a JSON report (figures, std, identified, diagnostics)")
    f.add_argument("--plot", help="PNG of the log with the identified hysteresis band")
    e = sub.add_parser("experiment", help="write recommended identification inputs (or simulate them)")
    e.add_argument("kind", choices=("sweep", "steps", "wltc"))
    e.add_argument("--out", required=True, help="output CSV")
    e.add_argument("--dt", type=float, default=CONTROL_PERIOD_S,
                   help=f"sample period [s] (default {CONTROL_PERIOD_S:g}: the control period)")
    e.add_argument("--duration", type=float, default=None, help="[s] (steps: 20, wltc: 60; sweep: periods × period)")
    e.add_argument("--amplitude", type=float, default=40.0, help="sweep amplitude [%%] (default 40)")
    e.add_argument("--period", type=float, default=20.0, help="sweep period [s] (default 20)")
    e.add_argument("--periods", type=float, default=2.0, help="sweep periods (default 2)")
    e.add_argument("--seed", type=int, default=0, help="random seed of steps/wltc and of simulated noise")
    e.add_argument("--simulate", default=None,
                   help="preset or params JSON: run the experiment on the exact plant with sensor noise and "
                        "write the log instead of the input")
    return ap


def _load_params(spec: str):
    from mpc_throttle.model.params import ThrottleParams
    from mpc_throttle.model.presets import preset, preset_names

    if spec in preset_names():
        return preset(spec)
    if os.path.exists(spec):
        return ThrottleParams.from_json(spec)
    raise ValueError(f"--prior/--simulate {spec!r} is neither a preset ({', '.join(preset_names())}) nor a file")


def _fit(args) -> int:
    from mpc_throttle.model.files import check_output_paths

    from .logs import read_log

    check_output_paths(out=args.out, report=args.report, plot=args.plot)  # before anything is written
    log = read_log(args.log)
    prior = _load_params(args.prior)
    if args.K is not None and not (args.K > 0 and math.isfinite(args.K)):
        raise ValueError(f"--K must be a positive motor gain in N·m/%, got {args.K!r}")
    m = args.method
    if m == "hysteresis":
        from .hysteresis import fit_hysteresis

        res = fit_hysteresis(log, prior, K=args.K)
    elif m == "batch-ls":
        from .batch_ls import BatchSettings, fit_batch_ls

        flh = {"auto": None, "yes": True, "no": False}[args.fit_limp_home]
        res = fit_batch_ls(log, prior, K=args.K, settings=BatchSettings(fit_limp_home=flh))
    elif m == "mhe":
        from .mhe import fit_mhe

        res = fit_mhe(log, prior, K=args.K)
    else:
        from .kalman import fit_ekf, fit_ukf

        res = (fit_ekf if m == "ekf" else fit_ukf)(log, prior, K=args.K)
    print(f"log: {args.log}  ({len(log)} samples, {log.duration:.2f} s at {1.0 / log.dt:.0f} Hz)")
    print(res.describe())
    import contextlib

    from mpc_throttle.model.files import atomic_output

    # every output is made in a temporary file first; they are renamed into place only when all
    # of them were written (a failure in any leaves every previous output as it was)
    with contextlib.ExitStack() as stack:
        if args.out:
            with open(stack.enter_context(atomic_output(args.out)), "w", encoding="utf-8") as fh:
                fh.write(res.params.to_json())
        if args.report:
            res.write_report(stack.enter_context(atomic_output(args.report)))
        if args.plot:
            from .hysteresis import plot_hysteresis

            plot_hysteresis(log, res, stack.enter_context(atomic_output(args.plot)))
    for what, path in (("parameters", args.out), ("report", args.report), ("plot", args.plot)):
        if path:
            print(f"{what} written to {path}")
    return 0


def _experiment(args) -> int:
    from mpc_throttle.model.files import atomic_output, check_output_path

    from .logs import write_log

    check_output_path(args.out, "--out")
    with atomic_output(args.out) as tmp:
        _write_experiment(args, tmp, write_log)
    print(f"{args.kind} written to {args.out}")
    return 0


def _write_experiment(args, out, write_log) -> None:
    from .experiment import (
        random_steps_reference,
        simulate_closed_loop,
        simulate_open_loop,
        triangle_sweep,
        wltc_like_reference,
    )

    dt = args.dt
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"--dt must be a positive sample period in s, got {dt!r}")
    if args.kind == "sweep":
        u = triangle_sweep(args.amplitude, args.period, args.periods, dt)
        t = np.arange(u.size) * dt
        if args.simulate:
            simulate_open_loop(_load_params(args.simulate), u, dt, seed=args.seed).write(out)
        else:
            _write_columns(out, ("time_s", "u_pct"), (t, u),
                           f"open-loop triangular sweep ±{args.amplitude:g} %, {args.period:g} s period")
    else:
        dur = args.duration or (20.0 if args.kind == "steps" else 60.0)
        make = random_steps_reference if args.kind == "steps" else wltc_like_reference
        r = make(dur, dt, seed=args.seed)
        if args.simulate:
            log = simulate_closed_loop(_load_params(args.simulate), r, dt, seed=args.seed)
            write_log(out, time_s=log.time_s, u_pct=log.u_pct, theta_rad=log.theta_rad,
                      extra={"theta_ref_deg": np.degrees(r)}, comments=log.comments)
        else:
            _write_columns(out, ("time_s", "theta_ref_deg"), (np.arange(r.size) * dt, np.degrees(r)),
                           f"closed-loop {args.kind} reference, {dur:g} s")


def _write_columns(path, names, cols, comment) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(f"# {comment}\n")
        fh.write(",".join(names) + "\n")
        np.savetxt(fh, np.column_stack(cols), delimiter=",", fmt="%.9g")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _fit(args) if args.command == "fit" else _experiment(args)
    except (ValueError, TypeError, OSError) as exc:
        print(f"throttle-ident: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
