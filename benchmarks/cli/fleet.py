"""``throttle-bench fleet``: every controller on a seeded fleet of drifted throttles, three ways.

Writes fleet.json (everything), fleet.csv (one row per controller, way and member) and fleet.png
(box plots of fixed, adaptive and oracle) to ``--out``, and prints the tables and the wall time of
each stage.  What runs and how is in :mod:`benchmarks.loop.fleet`.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any

from benchmarks.loop.fleet import WAYS, FleetConfig, FleetInputError
from mpc_throttle.model.files import write_bytes_atomic

__all__ = ["add_fleet", "cmd_fleet", "fleet_tables", "open_client", "check_outputs", "csv_text", "plot_png",
           "OUTPUT_NAMES", "held_params"]

OUTPUT_NAMES = ("fleet.json", "fleet.csv", "fleet.png")


def add_fleet(sub: argparse._SubParsersAction) -> None:
    from mpc_throttle.control.catalog import CATALOG
    from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S

    p = sub.add_parser(
        "fleet", help="every controller on a seeded fleet of drifted throttles: fixed, adaptive, oracle",
        description="Draw a seeded fleet (mpc_throttle.model.fleet), run every controller over the cycles "
                    "vmapped over it three ways (fixed: from the calibration, adaptation off; adaptive: from "
                    "the calibration with the online estimator and the law's own adaptation; oracle: from "
                    "the true parameters), then the step suite with what each adaptive controller ended "
                    "with. Writes fleet.json, fleet.csv and fleet.png to --out.")
    p.add_argument("--n", type=int, default=64, help="fleet size (default 64)")
    p.add_argument("--seed", type=int, default=0, help="seeds the fleet draw and the sensor noise (default 0)")
    p.add_argument("--cycle", action="append", dest="cycles", metavar="NAME|FILE.csv",
                   help="drive cycle (repeatable; default: wltc3b)")
    p.add_argument("--controllers", default=",".join(CATALOG),
                   help=f"comma-separated, from {', '.join(CATALOG)} (default: all; mpc and empc share one loop)")
    p.add_argument("--calibration", default="new", metavar="PRESET|FILE.json",
                   help="parameters the fixed and adaptive controllers are built from (default: new)")
    p.add_argument("--seconds", type=float, default=None,
                   help="run only the busiest stretch of this many seconds of each cycle (default: whole cycles)")
    p.add_argument("--ref-rate", type=float, default=DEFAULT_REF_RATE_DEG_S, metavar="DEG_PER_S",
                   help=f"setpoint gradient limit on α_ref (default {DEFAULT_REF_RATE_DEG_S:g} °/s; 0: none)")
    p.add_argument("--shard-size", type=int, default=16,
                   help="members per shard, one vmapped batch (default 16; memory grows with it)")
    p.add_argument("--scheduler", default="none", metavar="none|local[:N]|ADDRESS",
                   help="where the shards run: none (default: here, one after the other), local[:N] (a Dask "
                        "LocalCluster of N worker threads in this process, default 2), or the address of a "
                        "running Dask scheduler (tcp://host:8786)")
    p.add_argument("--no-steps", action="store_true", help="skip the step suite")
    p.add_argument("--out", default="bench_out", help="output directory (default: bench_out)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_fleet)


# ---------------------------------------------------------------------------------- outputs
def check_outputs(out: Path) -> list[Path]:
    """The output files in ``out``, checked before anything runs: a directory (or one to create in
    an existing one), writable, and no output name taken by a directory."""
    if out.exists() and not out.is_dir():
        raise FleetInputError(f"--out {str(out)!r} is a file; give a directory for {', '.join(OUTPUT_NAMES)}")
    parent = out if out.exists() else out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not os.access(parent, os.W_OK):
        raise FleetInputError(f"--out {str(out)!r}: {str(parent)!r} is not writable")
    paths = [out / name for name in OUTPUT_NAMES]
    for path in paths:
        if path.is_dir():
            raise FleetInputError(f"{str(path)!r} is a directory; remove it or choose another --out")
    return paths


def held_params(doc: dict[str, Any], names: dict[tuple[str, int], str]) -> dict[str, Any]:
    """{file name: ThrottleParams} of what each adaptive controller holds at the end of its cycles
    (the fleet records' ``held``; controllers sharing a JAX loop hold the same)."""
    from mpc_throttle.control.catalog import CATALOG
    from mpc_throttle.model.params import ThrottleParams

    out = {}
    for (c, i), name in names.items():
        for rec in doc["records"].get(CATALOG[c].loop, {}).get("adaptive", []):
            if rec["member"] == i and "held" in rec:
                out[name] = ThrottleParams.from_dict(rec["held"], source=f"the held parameters of {c}, member {i}")
    return out


def _finite(x: Any) -> Any:
    """JSON without Infinity/NaN: non-finite numbers become null (a move that never settled)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def csv_text(doc: dict[str, Any]) -> str:
    """One row per loop, way and member: its draw, cycle figures, step ratios and estimate errors."""
    fleet = {m["member"]: m for m in doc["fleet"]}
    rows = []
    for loop, ways in doc["records"].items():
        for way, recs in ways.items():
            for r in recs:
                row: dict[str, Any] = {"controller": loop, "way": way, "member": r["member"],
                                       "km": fleet[r["member"]]["km"],
                                       "temperature_c": fleet[r["member"]]["temperature_c"],
                                       "rms_deg": r["rms_deg"], "rms_settled_deg": r["rms_settled_deg"]}
                for mv, m in r.get("steps", {}).items():
                    row[f"ratio {mv}"] = m["ratio"]
                for k, v in r.get("estimate", {}).items():
                    row[k] = v
                rows.append(row)
    cols = list(dict.fromkeys(k for row in rows for k in row))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, restval="", lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def plot_png(doc: dict[str, Any]) -> bytes:
    """Box plots over the fleet: per controller, each move's step ratio, the tracking RMS and the
    settled RMS, for fixed, adaptive and oracle side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    loops = list(doc["records"])
    colours = {"fixed": "tab:red", "adaptive": "tab:blue", "oracle": "tab:green"}
    fig, axes = plt.subplots(len(loops), 3, figsize=(15, 3.2 * len(loops)), squeeze=False,
                             gridspec_kw={"width_ratios": [4, 1, 1]})
    for row, loop in enumerate(loops):
        ways = [w for w in WAYS if w in doc["records"][loop]]
        recs = doc["records"][loop]
        moves = list(recs[ways[0]][0].get("steps", {})) if ways else []
        ax = axes[row][0]
        for j, way in enumerate(ways):
            if not moves:
                break
            data = [[min(r["steps"][mv]["ratio"], 1e3) for r in recs[way]] for mv in moves]
            pos = np.arange(len(moves)) * (len(ways) + 1) + j
            b = ax.boxplot(data, positions=pos, widths=0.8, patch_artist=True, showfliers=True)
            for patch in b["boxes"]:
                patch.set_facecolor(colours[way])
                patch.set_alpha(0.6)
        if moves:
            ax.set_xticks(np.arange(len(moves)) * (len(ways) + 1) + (len(ways) - 1) / 2)
            ax.set_xticklabels(moves)
            ax.set_yscale("log")
        ax.set_ylabel(f"{loop}: step ratio to bound")
        ax.axhline(1.0, color="k", lw=0.5)
        for col, key in ((1, "rms_deg"), (2, "rms_settled_deg")):
            ax = axes[row][col]
            b = ax.boxplot([[r[key] for r in recs[w]] for w in ways], patch_artist=True)
            for patch, way in zip(b["boxes"], ways):
                patch.set_facecolor(colours[way])
                patch.set_alpha(0.6)
            ax.set_xticks(range(1, len(ways) + 1))
            ax.set_xticklabels(ways, rotation=30)
            ax.set_ylabel({"rms_deg": "tracking RMS °", "rms_settled_deg": "settled RMS °"}[key])
    handles = [plt.Rectangle((0, 0), 1, 1, fc=c, alpha=0.6) for c in colours.values()]
    fig.legend(handles, list(colours), loc="upper right", ncol=3)
    cfg = doc["config"]
    fig.suptitle(f"fleet of {cfg['n']} (seed {cfg['seed']}), {', '.join(cfg['cycles'])}"
                 + (f", busiest {cfg['max_seconds']:g} s" if cfg["max_seconds"] else ""))
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def _f(x: float, spec: str = ".2f") -> str:
    return "inf" if x is None or not math.isfinite(x) else format(x, spec)


def fleet_tables(doc: dict[str, Any]) -> str:
    """The printed tables: per controller the median/p90/worst of each move's step ratio and of the
    RMS figures, fixed/adaptive/oracle; the adaptive-against-oracle check; the estimate's accuracy."""
    crit = doc["criteria"]
    lines = []
    for loop, s in doc["summary"].items():
        ways = [w for w in WAYS if w in s]
        moves = list(s[ways[0]].get("ratio", {})) if ways else []
        head = f"{loop:<6}{'':<10}{'':<8}" + "".join(f"{mv:>8}" for mv in moves) + f"{'RMS °':>9}{'settled °':>11}"
        lines += [head, "-" * len(head)]
        for way in ways:
            for stat in ("median", "p90", "worst"):
                cells = "".join(f"{_f(s[way]['ratio'][mv][stat]):>8}" for mv in moves)
                lines.append(f"{'':<6}{way if stat == 'median' else '':<10}{stat:<8}{cells}"
                             f"{_f(s[way]['rms_deg'][stat], '.4f'):>9}{_f(s[way]['rms_settled_deg'][stat], '.4f'):>11}")
        a = s.get("adaptive_vs_oracle")
        if a:
            lines.append(f"  adaptive/oracle step ratio: {100 * a['share_within']:.0f} % of the fleet within "
                         f"{crit['ratio_vs_oracle']}× on every move (needs ≥ {100 * crit['share']:.0f} %), worst "
                         f"{_f(a['worst'])}× (needs ≤ {crit['ratio_vs_oracle_worst']}×): "
                         f"{'PASS' if a['pass'] else 'FAIL'}; worst per move "
                         + ", ".join(f"{mv} {_f(v)}" for mv, v in a["per_move_worst"].items()))
        e = s.get("estimate")
        if e:
            figs = [k for k in e if isinstance(e[k], dict) and "share_within" in e[k]]
            lines.append(f"  estimate held at the end (θ_lh± within {crit['lh_deg']}°, K-normalised within "
                         f"{100 * crit['rel']:.0f} %): all within on {100 * e['share_all_within']:.0f} % of the fleet "
                         f"(needs ≥ {100 * crit['share']:.0f} %): {'PASS' if e['pass'] else 'FAIL'}")
            lines.append("    " + ", ".join(
                f"{k.replace('_rel_err', '').replace('_err_deg', '')} {100 * e[k]['share_within']:.0f} % "
                f"(median |err| {e[k]['median_abs']:.3g}{'°' if k.endswith('_deg') else ''})" for k in figs))
            if "identified_share" in e:
                lines.append("    identified by the drive (else the calibration's value is kept): " + ", ".join(
                    f"{k} {100 * v:.0f} %" for k, v in e["identified_share"].items()))
                lines.append("    estimate within ±2 std of the truth (honest std: ≥ 90 %): " + ", ".join(
                    f"{k} {100 * v:.0f} %" for k, v in e["coverage_2std"].items()))
        lines.append("")
    w = doc["wall_s"]
    lines.append(f"wall time: fleet draw {w['fleet_draw']:.1f} s, references {w['references']:.1f} s, shards "
                 f"{w['shards_wall']:.1f} s (cycle runs {w['cycles_compute']:.1f} s and step suite "
                 f"{w['steps_compute']:.1f} s of compute; {w['scheduler']}), outputs {w.get('outputs', 0.0):.1f} s, "
                 f"total {w['total']:.1f} s")
    if "cpu_total" in w:
        cpu = w["cpu_per_shard_stage"]
        lines.append(f"CPU time (this process, all threads): cycle runs "
                     f"{sum(v for k, v in cpu.items() if k.startswith('cycles_')):.1f} s, step suite "
                     f"{sum(v for k, v in cpu.items() if k.startswith('steps_')):.1f} s, total {w['cpu_total']:.1f} s")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- scheduler
def open_client(spec: str) -> tuple[Any, Any]:
    """(client, cluster) for ``--scheduler``: (None, None) for none; a LocalCluster of worker
    threads in this process for local[:N]; a Client of the scheduler at an address otherwise."""
    spec = str(spec).strip()
    if spec.lower() == "none":
        return None, None
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise FleetInputError(f"--scheduler {spec!r} needs dask[distributed] ({exc}); "
                              "pip install 'dask[distributed]'") from None
    if spec.lower().startswith("local"):
        _, _, n = spec.partition(":")
        try:
            workers = int(n) if n else 2
        except ValueError:
            workers = 0
        if workers < 1:
            raise FleetInputError(f"--scheduler {spec!r}: give local or local:N with N ≥ 1 workers")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=False, dashboard_address=":0")
        return Client(cluster), cluster
    if "://" not in spec and ":" not in spec:
        raise FleetInputError(f"--scheduler {spec!r}: expected none, local[:N] or a scheduler address "
                              "such as tcp://host:8786")
    try:
        return Client(spec, timeout="10s"), None
    except (OSError, TimeoutError, ValueError) as exc:
        raise FleetInputError(f"--scheduler {spec!r}: no Dask scheduler reachable there ({type(exc).__name__}); "
                              "start one (dask scheduler) or use --scheduler none or local") from None


def cmd_fleet(args: argparse.Namespace) -> int:
    import time

    from benchmarks.cli.report import check_adapted_dir, member_adapted_names, write_adapted
    from benchmarks.loop.fleet import run_fleet
    from benchmarks.vehicle.cycles import cycle
    from mpc_throttle.control.catalog import parse_controllers
    from mpc_throttle.model.presets import load_throttle

    controllers = parse_controllers(args.controllers)
    cycles = [cycle(c).name if not str(c).lower().endswith(".csv") else str(c) for c in (args.cycles or ["wltc3b"])]
    load_throttle(args.calibration)  # a bad calibration fails now, not after the runs
    cfg = FleetConfig(n=args.n, seed=args.seed, cycles=tuple(cycles), controllers=tuple(controllers),
                      calibration=args.calibration, max_seconds=args.seconds, ref_rate_deg_s=args.ref_rate,
                      shard_size=args.shard_size, steps=not args.no_steps)
    out = Path(args.out)
    paths = check_outputs(out)
    adapted = member_adapted_names(controllers, cfg.n)
    adapted_dir = check_adapted_dir(out, list(adapted.values()))
    client, cluster = open_client(args.scheduler)
    t0 = time.perf_counter()

    def progress(k: int, n: int) -> None:
        if not args.quiet:
            print(f"  shard {k}/{n} done ({time.perf_counter() - t0:.0f} s)", flush=True)

    try:
        doc = run_fleet(cfg, client=client, progress=progress)
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    t1 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    png = plot_png(doc)
    text = csv_text(doc)
    doc["wall_s"]["outputs"] = time.perf_counter() - t1
    doc["wall_s"]["total"] += doc["wall_s"]["outputs"]
    held = held_params(doc, adapted)
    doc["adapted_params"] = [f"{adapted_dir.name}/{name}" for name in held]
    write_bytes_atomic(paths[0], (json.dumps(_finite(doc), indent=1, allow_nan=False) + "\n").encode())
    write_bytes_atomic(paths[1], text.encode())
    write_bytes_atomic(paths[2], png)
    n_held = len(write_adapted(adapted_dir, held))
    print()
    print(fleet_tables(doc))
    print(f"wrote {', '.join(str(p) for p in paths)} and {n_held} params JSON in {adapted_dir}")
    return 0
