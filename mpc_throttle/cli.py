"""`mpc-throttle`: the model's command line.

    mpc-throttle demo        step responses on the simulated plant; prints figures, writes a plot
    mpc-throttle static-map  the hysteresis band of spec Fig. 4 over a simulated slow sweep (PNG)
    mpc-throttle params      a throttle's parameters (preset or JSON) with units, or as JSON

Bad input (an unknown preset, an unreadable or invalid parameter file) exits with status 2 and
one line saying what is wrong.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["main"]


def _throttle(spec: str):
    from .model.presets import load_throttle

    return load_throttle(spec)


def _cmd_params(args: argparse.Namespace) -> int:
    p = _throttle(args.throttle)
    if args.json:
        sys.stdout.write(p.to_json())
        return 0
    print(f"throttle {args.throttle!r} (SI units; u in % duty)")
    print(p.describe())
    n = p.normalised()
    print("\nidentifiable (K-normalised) view:")
    print(f"  J/K = {n.J_K:.4g} %·s²/rad   K_fv/K = {n.K_fv_K:.4g} %·s/rad   T_c/K = {n.T_c_K:.3f} %")
    print(f"  m_lh-/K = {n.m_lh_minus_K:.3f} %   m_lh+/K = {n.m_lh_plus_K:.3f} %   "
          f"k-/K = {n.k_minus_K:.3f} %/rad   k+/K = {n.k_plus_K:.3f} %/rad")
    return 0


def _cmd_static_map(args: argparse.Namespace) -> int:
    from .model.files import atomic_output, check_output_path
    from .model.static_map import plot_static_map

    p = _throttle(args.throttle)
    out = args.out or f"static_map_{os.path.splitext(os.path.basename(args.throttle))[0]}.png"
    check_output_path(out, "--out")
    with atomic_output(out) as tmp:
        plot_static_map(p, tmp, title=args.throttle, amplitude=args.amplitude, period=args.period)
    print(f"hysteresis band 2·T_c/K = {2 * p.T_c / p.K:.2f} % duty around T_s(θ)/K; limp-home "
          f"{math.degrees(p.theta_lh_minus):.2f}–{math.degrees(p.theta_lh_plus):.2f}°")
    print(f"simulated sweep ±{args.amplitude:g} % over {args.period:g} s; where it leaves the band, that is the "
          f"viscous lag K_fv·ω/K of a finite sweep (spring–damper time constant K_fv/k+ = {p.K_fv / p.k_plus:.2f} s)")
    print(f"wrote {out}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    import numpy as np

    from .demo import pd_closed_loop, pd_gains, step_metrics, step_reference
    from .model.files import check_output_path

    out = args.out or "step_response.png"
    check_output_path(out, "--out")  # before the simulation
    p = _throttle(args.throttle)
    steps = [(10.0, 80.0), (80.0, 10.0), (5.0, 15.0), (9.0, 11.0), (20.0, 21.0), (30.0, 60.0)]
    hold = 0.6
    r = step_reference(steps, hold=hold)
    gains = pd_gains(p)
    x0 = (math.radians(steps[0][0]), 0.0)
    theta, u = (np.asarray(a) for a in pd_closed_loop(p, r, gains, x0=x0))
    n = int(round(hold / CONTROL_PERIOD_S))
    print(f"PD + static compensation on '{args.throttle}' (500 Hz control, 5 kHz exact plant; "
          f"K_p = {gains.kp:.1f} %/rad, K_d = {gains.kd:.2f} %·s/rad)")
    print(f"{'step':>12} {'settle ±0.1°':>13} {'overshoot':>10} {'final err':>10}")
    rows = []
    for i, (a, b) in enumerate(steps):
        seg = theta[(2 * i + 1) * n:(2 * i + 2) * n]
        m = step_metrics(seg, math.radians(b), math.radians(a))
        rows.append(m)
        settle = "never" if not math.isfinite(m["settle_ms"]) else f"{m['settle_ms']:.0f} ms"
        print(f"{f'{a:g}→{b:g}°':>12} {settle:>13} {m['overshoot_deg']:9.2f}° {m['final_error_deg']:9.3f}°")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(len(r)) * CONTROL_PERIOD_S
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True, dpi=110)
    a1.plot(t, np.degrees(r), "k--", lw=1, label="reference")
    a1.plot(t, np.degrees(theta), "C0", lw=1.2, label="plate angle")
    a1.axhspan(math.degrees(p.theta_lh_minus), math.degrees(p.theta_lh_plus), color="C1", alpha=0.15,
               label="limp-home region")
    a1.set_ylabel("angle [°]")
    a1.legend(fontsize=8, loc="upper right")
    a1.grid(alpha=0.3)
    a2.plot(t, u, "C3", lw=0.8)
    a2.set_ylabel("u [% duty]")
    a2.set_xlabel("time [s]")
    a2.grid(alpha=0.3)
    fig.suptitle(f"Step responses, throttle '{args.throttle}'", fontsize=10)
    fig.tight_layout()
    from mpc_throttle.model.files import atomic_output

    with atomic_output(out) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    print(f"wrote {out}")
    return 0


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mpc-throttle", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="step responses on the simulated plant, with a plot")
    d.add_argument("--throttle", default="new", help="preset name or parameter JSON file (default: new)")
    d.add_argument("--out", help="PNG to write (default: step_response.png)")
    d.set_defaults(func=_cmd_demo)
    s = sub.add_parser("static-map", help="plot the hysteresis band over a simulated slow sweep")
    s.add_argument("--throttle", default="new", help="preset name or parameter JSON file (default: new)")
    s.add_argument("--out", help="PNG to write (default: static_map_<throttle>.png)")
    s.add_argument("--amplitude", type=float, default=40.0, help="sweep amplitude [%% duty] (default 40)")
    s.add_argument("--period", type=float, default=40.0, help="sweep period [s] (default 40)")
    s.set_defaults(func=_cmd_static_map)
    pr = sub.add_parser("params", help="show a throttle's parameters")
    pr.add_argument("--throttle", default="new", help="preset name or parameter JSON file (default: new)")
    pr.add_argument("--json", action="store_true", help="print as JSON (the file format)")
    pr.set_defaults(func=_cmd_params)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from .model.files import OutputPathError
    from .model.params import ParameterError

    try:
        return args.func(args)
    except (ParameterError, OutputPathError, OSError) as exc:
        print(f"mpc-throttle: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
