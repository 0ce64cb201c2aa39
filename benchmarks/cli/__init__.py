"""``throttle-bench``: drive-cycle benchmarks of the throttle controllers.

Subcommands (one function each; add new ones with :func:`_add_<name>` + ``_cmd_<name>``):

    throttle-bench run                         every controller × cycle × throttle; table, JSON, CSV, plots, report
    throttle-bench fleet --n 64 --seed 0       every controller on a seeded fleet: fixed, adaptive, oracle
    throttle-bench tune --controller pid --fleet 32 --seed 1 --cycle wltc3b --cycle us06   tune over a fleet
    throttle-bench list                        cycles, throttle presets, controllers and scenarios
    throttle-bench sensitivity                 sweep each parameter over its aging/temperature range
    throttle-bench list-cycles                 built-in cycles with duration, distance, top speed
    throttle-bench plot-cycle wltc3b -o w.png  run one cycle (ideal throttle) and plot it
    throttle-bench reference --cycle wltc3b --out wltc.csv   α_ref of a cycle as CSV (for deploy-pi hil)
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main", "build_parser"]


def _add_list_cycles(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("list-cycles", help="list the built-in drive cycles")
    p.set_defaults(func=_cmd_list_cycles)


def _cmd_list_cycles(args: argparse.Namespace) -> int:
    from benchmarks.vehicle.cycles import cycle, list_cycles

    print(f"{'name':8s} {'duration_s':>10s} {'distance_km':>11s} {'max_kmh':>8s}  gears")
    for name in list_cycles():
        c = cycle(name)
        gears = "prescribed" if c.gear is not None else "shift map"
        print(f"{name:8s} {c.duration_s:10.0f} {c.distance_km:11.3f} {c.max_speed_kmh:8.1f}  {gears}")
    return 0


def _add_plot_cycle(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot-cycle", help="simulate one cycle with an ideal throttle and plot it")
    p.add_argument("cycle", help="built-in cycle name (see list-cycles) or a CSV time_s,speed_kmh[,gear]")
    p.add_argument("-o", "--out", default=None, help="PNG file to write (default: <cycle>.png)")
    p.add_argument("--throttle", default="new",
                   help="throttle preset whose travel the plate-angle reference spans (default: new)")
    p.add_argument("--dpi", type=int, default=110, help="resolution of the PNG (default: 110)")
    p.set_defaults(func=_cmd_plot_cycle)


def _cmd_plot_cycle(args: argparse.Namespace) -> int:
    from benchmarks.vehicle.cycle_plot import plot_run
    from benchmarks.vehicle.cycles import cycle
    from benchmarks.vehicle.drive_sim import ChainSettings, simulate
    from mpc_throttle.model.presets import preset

    c = cycle(args.cycle)
    throttle = preset(args.throttle)
    run = simulate(c, ChainSettings.for_throttle(throttle))
    out = args.out or f"{c.name}.png"
    plot_run(run, out, throttle=throttle, dpi=args.dpi)
    print(f"{c.name}: {c.duration_s:.0f} s, {c.distance_km:.2f} km; in the ±2 km/h ±1 s band "
          f"{100 * run.band_fraction():.2f} % of the time, speed RMS error {run.speed_rms_kmh():.2f} km/h")
    print(f"wrote {out}")
    return 0


def _add_reference(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reference", help="a cycle's throttle reference α_ref (ideal throttle) as CSV",
                       description="Write time_s,alpha_ref_deg at the control rate: the reference "
                                   "`deploy-pi hil --reference-csv` streams to the Pi.")
    p.add_argument("--cycle", required=True, metavar="NAME|FILE.csv",
                   help="built-in cycle name (see list-cycles) or a CSV time_s,speed_kmh[,gear]")
    p.add_argument("--out", required=True, help="CSV file to write (must not be a directory)")
    p.set_defaults(func=_cmd_reference)


def _cmd_reference(args: argparse.Namespace) -> int:
    import os
    import tempfile

    import numpy as np

    from benchmarks.vehicle.reference import reference_trace

    out = Path(args.out)
    if out.is_dir() or not out.parent.is_dir():
        raise ValueError(f"--out {args.out!r} must be a file path in an existing directory")
    tr = reference_trace(args.cycle)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=out.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            np.savetxt(f, np.column_stack([tr.t, np.degrees(tr.alpha_ref)]), delimiter=",",
                       header="time_s,alpha_ref_deg", comments="", fmt="%.6f")
        os.replace(tmp, out)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    print(f"wrote {out} ({tr.t.size} samples, {tr.t[-1] - tr.t[0]:.0f} s)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="throttle-bench", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    from benchmarks.cli.commands import add_list, add_run, add_sensitivity
    from benchmarks.cli.fleet import add_fleet
    from benchmarks.cli.tune import add_tune

    add_run(sub)
    add_fleet(sub)
    add_list(sub)
    add_sensitivity(sub)
    add_tune(sub)
    _add_list_cycles(sub)
    _add_plot_cycle(sub)
    _add_reference(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    if argv is None:  # the command line (a process of its own): compile every closed loop as one kernel
        from benchmarks.cache import use_loop_kernels

        use_loop_kernels()
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    from benchmarks.vehicle.cycles import CycleFileError

    try:
        return int(args.func(args))
    except (CycleFileError, KeyError, ValueError) as exc:
        print(f"throttle-bench {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
