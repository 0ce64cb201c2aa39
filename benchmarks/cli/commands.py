"""``throttle-bench run`` and ``throttle-bench list``: the benchmark matrix and what it can run."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.loop.scenarios import SCENARIOS, BenchInputError
from mpc_throttle.control.catalog import CATALOG, controller, jax_law, loop_names, parse_controllers
from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["add_run", "add_list", "add_sensitivity", "cmd_run", "cmd_list", "cmd_sensitivity", "findings",
           "deploy_compute_times", "driveability_matrix", "step_suite_rows"]


def add_run(sub: argparse._SubParsersAction) -> None:
    from benchmarks.loop.runner import DEFAULT_CYCLES
    from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S

    p = sub.add_parser("run", help="every controller over drive cycles on new and aged throttles",
                       description="Run the benchmark matrix (JAX closed loop, vmapped lanes) and write "
                                   "results.json, results.csv, PNG plots and report.md to --out.")
    p.add_argument("--cycle", action="append", dest="cycles", metavar="NAME|FILE.csv",
                   help=f"drive cycle (repeatable; default: {', '.join(DEFAULT_CYCLES)})")
    p.add_argument("--controllers", default=",".join(CATALOG),
                   help=f"comma-separated, from {', '.join(CATALOG)} (default: all)")
    p.add_argument("--throttle", action="append", dest="throttles", metavar="PRESET|FILE.json",
                   help="throttle under test (repeatable; default: new and aged_350k)")
    p.add_argument("--calibration", default="new", metavar="PRESET|FILE.json",
                   help="parameters the controllers are built from (default: new, the ECU's calibration)")
    p.add_argument("--scenario", default="none", choices=list(SCENARIOS), help="drift during the run")
    p.add_argument("--adaptive", choices=("on", "off"), default="off",
                   help="online identification feeding the controllers (default: off)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    p.add_argument("--tuning", default=None, metavar="FILE.json",
                   help="tuned settings written by throttle-bench tune (default: the hand rules)")
    p.add_argument("--ref-rate", type=float, default=DEFAULT_REF_RATE_DEG_S, metavar="DEG_PER_S",
                   help="setpoint gradient limit of the throttle task on the ECU's α_ref "
                        f"(default {DEFAULT_REF_RATE_DEG_S:g} °/s; 0: track the raw α_ref)")
    p.add_argument("--seconds", type=float, default=None, help="cut every cycle to this many seconds")
    p.add_argument("--serial", action="store_true",
                   help="do not split the cycle runs in time (each lane one sequential run: slower, see "
                        "docs/benchmarks.md)")
    p.add_argument("--no-driveability", action="store_true", help="skip the coupled vehicle runs")
    p.add_argument("--no-steps", action="store_true", help="skip the step suite")
    p.add_argument("--out", default="bench_out", help="output directory (default: bench_out)")
    p.add_argument("--json", default=None, help="also write the results JSON to this file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--no-cache", action="store_true",
                   help="do not use JAX's persistent compilation cache (in the user's cache directory)")
    p.set_defaults(func=cmd_run)


def add_list(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("list", help="cycles, throttle presets, controllers and scenarios available")
    p.set_defaults(func=cmd_list)


def cmd_list(args: argparse.Namespace) -> int:
    from benchmarks.vehicle.cycles import cycle, list_cycles
    from mpc_throttle.model.presets import PRESETS

    print("cycles (or any CSV time_s,speed_kmh[,gear]):")
    for name in list_cycles():
        c = cycle(name)
        print(f"  {name:8s} {c.duration_s:6.0f} s {c.distance_km:7.2f} km  max {c.max_speed_kmh:5.1f} km/h")
    print("throttle presets (or any parameter .json):")
    for name, p in PRESETS.items():
        n = p.normalised()
        print(f"  {name:10s} T_c/K {n.T_c_K:5.2f} %  K_fv/K {n.K_fv_K:5.2f} %·s/rad  "
              f"limp-home {math.degrees(p.theta_lh):5.2f}°")
    print("controllers:")
    for name, spec in CATALOG.items():
        caps = [c for c, on in (("adaptive", spec.adaptive), ("explicit", spec.explicit)) if on]
        caps += [f"C: {spec.codegen}"] if spec.codegen else []
        print(f"  {name:6s} {spec.description}" + (f" [{', '.join(caps)}]" if caps else ""))
    print("scenarios:")
    for name, text in SCENARIOS.items():
        print(f"  {name:14s} {text}")
    return 0


def _time_py(step, state, r: np.ndarray, y: np.ndarray, repeat: int = 3) -> float:
    """Median-of-repeats µs per call of a Pi-form step over a recorded (r, y) trace."""
    best = []
    for _ in range(repeat):
        s = state
        t0 = time.perf_counter()
        for rk, yk in zip(r, y):
            s, _ = step(s, rk, yk)
        best.append((time.perf_counter() - t0) / len(r))
    return 1e6 * float(np.median(best))


def deploy_compute_times(names: list[str], p_ctrl, trace: dict[str, np.ndarray], n: int = 1500) -> dict[str, float]:
    """µs per step of each controller's deployable (Pi) form, on a stretch of a recorded trace.

    PID/STR/MRAC run their plain-float ``step_py``; ``mpc`` is online OSQP from Python (500 steps:
    each is a solve), ``empc`` the explicit law's point location in Python.
    """
    from mpc_throttle.control.catalog import explicit_table
    from mpc_throttle.control.mpc import MPC, ExplicitMPC
    from mpc_throttle.control.mrac import MRAC
    from mpc_throttle.control.pid import PID
    from mpc_throttle.control.str_ import STR

    r = [float(v) for v in trace["r"][:n]]
    y = [float(v) for v in trace["theta"][:n]]
    py_forms = {"pid": PID, "str": STR, "mrac": MRAC}
    out: dict[str, float] = {}
    for name in names:
        if name in py_forms:
            law = py_forms[name]()
            out[name] = _time_py(law.step_py, law.init_py(p_ctrl, y[0], r[0]), r, y)
        else:
            m = 500 if name == "mpc" else n
            if name == "mpc":
                law = MPC()
                state = law.init(p_ctrl, y[0], r[0])
            else:  # the table from the catalogue's store (on disk in a benchmark run), not built again
                law = ExplicitMPC()
                state = law.init(p_ctrl, y[0], r[0], table=explicit_table(p_ctrl, law.settings))
            out[name] = _time_py(law.step, state, r[:m], y[:m])
    return out


def driveability_matrix(cycles: list[Any], controllers: list[str], throttles: dict[str, Any], p_ctrl,
                        seed: int, progress: bool, adaptive: bool = False, ref_rate_deg_s: float | None = None,
                        tuning: dict[str, dict[str, Any]] | None = None
                        ) -> dict[tuple[str, str, str], dict[str, float]]:
    """Coupled runs (vehicle driven through controller + exact plant + sensors) against the ideal."""
    from tqdm.auto import tqdm

    from benchmarks.loop.coupled import coupled_runs
    from benchmarks.vehicle.cycles import cycle
    from benchmarks.vehicle.drive_sim import ChainSettings
    from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S

    s = ChainSettings.for_throttle(p_ctrl)
    cyc = [c if not isinstance(c, str) else cycle(c) for c in cycles]
    keys = loop_names(controllers)
    if adaptive:
        controllers = [*controllers, "pid-fixed"]
        keys.append("pid-fixed")
    n_chunks = -(-max(int(c.duration_s) for c in cyc) // 60) + 1
    bar = tqdm(total=len(keys) * n_chunks, disable=not progress, desc="driveability", unit="chunk",
               dynamic_ncols=True)
    cache: dict = {}
    out = {}
    for key in keys:
        bar.set_postfix_str(key)
        adapt = None
        if adaptive and key != "pid-fixed":
            from benchmarks.loop.kernel import LoopSettings
            from identification.online_jax import jax_adaptation

            # the coupled runs' loop (coupled_runs' default LoopSettings): its sample age
            adapt = jax_adaptation(p_ctrl, sensor_age_s=LoopSettings().sample_age_s)
        law = jax_law("pid" if key == "pid-fixed" else key, p_ctrl,
                      settings=(tuning or {}).get("pid" if key == "pid-fixed" else key))
        # the preview as in the cycle runs: laws that take it, at the limit they assume
        preview = (controller("pid" if key == "pid-fixed" else key).preview
                   and ref_rate_deg_s == DEFAULT_REF_RATE_DEG_S)
        res = coupled_runs(law, p_ctrl, cyc, throttles, s, seed=seed, ideal_cache=cache,
                           progress=lambda: bar.update(1), adapt=adapt, ref_rate_deg_s=ref_rate_deg_s,
                           preview=preview)
        for name in controllers:
            if (key if name == "pid-fixed" else CATALOG[name].loop) == key:
                for (cy, th), d in res.items():
                    out[(cy, name, th)] = d
    bar.close()
    return out


def findings(summary: dict[str, dict[tuple[str, str], float]], throttles: list[str], calib: str) -> list[str]:
    """Plain statements from the cycle-averaged figures: who wins where, and by how much."""
    lines = []
    labels = {"rms_deg": "RMS error", "rms_settled_deg": "settled RMS error",
              "rms_ecu_deg": "RMS error against the raw ECU α_ref"}
    for metric, table in summary.items():
        ctrls = list(dict.fromkeys(c for c, _ in table))
        for th in throttles:
            ranked = sorted((table[(c, th)], c) for c in ctrls if (c, th) in table)
            if ranked:
                lines.append(f"On `{th}`, {labels[metric]}: best {ranked[0][1]} ({ranked[0][0]:.4f}°), worst "
                             f"{ranked[-1][1]} ({ranked[-1][0]:.4f}°); order: "
                             + ", ".join(f"{c} {v:.4f}°" for v, c in ranked) + ".")
                mpcs = [(v, c) for v, c in ranked if c in ("mpc", "empc")]
                if mpcs and ranked[0][1] not in ("mpc", "empc"):
                    lines.append(f"MPC does not win the {labels[metric]} on `{th}`: {ranked[0][1]} is better by "
                                 f"{mpcs[0][0] - ranked[0][0]:.4f}°.")
        if "pid-fixed" in ctrls:  # adaptive run: the best adaptive law against the fixed PID
            for th in throttles:
                if (("pid-fixed", th) not in table) or th == calib:
                    continue
                ranked = sorted((table[(c, th)], c) for c in ctrls if c != "pid-fixed" and (c, th) in table)
                if not ranked:
                    continue
                v, best = ranked[0]
                fixed = table[("pid-fixed", th)]
                own = table.get((best, calib))
                gain = 1.0 - v / fixed if fixed > 0 else float("nan")
                lines.append(
                    f"Best adaptive law on `{th}` by {labels[metric]}: {best} {v:.4f}°"
                    + (f" ({v / own:.2f}× its {own:.4f}° on `{calib}`)" if own else "")
                    + f", {100 * gain:.0f} % {'better' if gain > 0 else 'worse'} than the PID tuned for `{calib}` "
                    f"without adaptation (pid-fixed {fixed:.4f}°).")
        if calib in throttles:
            for th in (t for t in throttles if t != calib):
                for c in ctrls:
                    if (c, th) in table and (c, calib) in table and table[(c, calib)] > 0:
                        ratio = table[(c, th)] / table[(c, calib)]
                        lines.append(f"{c}: {labels[metric]} on `{th}` is {ratio:.2f}× its figure on `{calib}` "
                                     f"({'within' if ratio <= 1.15 else 'outside'} 15 %).")
    return lines


def cmd_run(args: argparse.Namespace) -> int:
    from benchmarks.cache import use_compilation_cache, use_table_cache
    from benchmarks.cli.report import (
        ADAPTED_DIR,
        SCHEMA_VERSION,
        adapted_names,
        adapted_params,
        check_adapted_dir,
        plot_identified,
        steps_markdown,
        summary_table,
        write_adapted,
        write_csv,
        write_json,
        write_plots,
        write_report,
        write_steps_csv,
    )
    from benchmarks.loop.kernel import COMPILE_SECONDS
    from benchmarks.loop.runner import DEFAULT_CYCLES, BenchConfig, named_cycles, named_throttles, run_matrix
    from mpc_throttle.model.presets import load_throttle

    t_start = time.perf_counter()
    compile0 = COMPILE_SECONDS[0]
    stages: dict[str, float] = {}
    controllers = parse_controllers(args.controllers)
    if args.seconds is not None and not args.seconds > 1.0:
        raise BenchInputError(f"--seconds must be > 1 s, got {args.seconds!r}")
    if not (math.isfinite(args.ref_rate) and args.ref_rate >= 0):
        raise BenchInputError(f"--ref-rate must be ≥ 0 °/s (0: no limit), got {args.ref_rate!r}")
    tuning = None
    if args.tuning is not None:
        from mpc_throttle.control.catalog import load_tuning

        tuned_name, tuned = load_tuning(args.tuning)
        tuning = {tuned_name: tuned}
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BenchInputError(f"--out {args.out!r} is a file; give a directory (it is created if missing)")
    if args.json and Path(args.json).is_dir():
        raise BenchInputError(f"--json {args.json!r} is a directory; give a file path")
    if args.json and Path(args.json).resolve().parent != out.resolve():  # (--out is created below)
        from mpc_throttle.model.files import OutputPathError, check_output_path

        try:
            check_output_path(args.json, "--json")
        except OutputPathError as exc:
            raise BenchInputError(str(exc)) from None
    cache = use_compilation_cache(not args.no_cache)
    tables = use_table_cache(not args.no_cache)
    cycle_specs = tuple(str(c) for c in (args.cycles or DEFAULT_CYCLES))
    throttle_specs = tuple(args.throttles or ["new", "aged_350k"])
    cycles = named_cycles(cycle_specs)  # one name per input, derived once (a clear error on a clash)
    throttles = named_throttles(throttle_specs)
    calib = load_throttle(args.calibration)
    adapted_files = adapted_names(controllers, list(throttles), list(cycles)) if args.adaptive == "on" else {}
    adapted_dir = check_adapted_dir(out, list(adapted_files.values()))
    cfg = BenchConfig(cycles=cycle_specs, controllers=tuple(controllers), throttles=throttle_specs,
                      calibration=args.calibration, scenario=args.scenario, adaptive=args.adaptive == "on",
                      seed=args.seed, max_seconds=args.seconds, ref_rate_deg_s=args.ref_rate, tuning=tuning,
                      split=not args.serial)
    stages["load_s"] = time.perf_counter() - t_start
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results, info = run_matrix(cfg, progress=not args.quiet)
    stages["closed_loop_s"] = time.perf_counter() - t0 - info["wall_s"]["references"]
    stages["load_s"] += info["wall_s"]["references"]

    summary: dict[str, dict[tuple[str, str], float]] = {"rms_deg": {}, "rms_settled_deg": {}, "rms_ecu_deg": {}}
    for (c, th) in dict.fromkeys((r.controller, r.throttle) for r in results):
        rs = [r for r in results if r.controller == c and r.throttle == th]
        for key, table in summary.items():
            table[(c, th)] = math.sqrt(float(np.mean([r.metrics[key] ** 2 for r in rs])))

    extra: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "compilation_cache": cache, "table_cache": tables}
    extra_cols: dict[tuple[str, str], dict[str, str]] = {}
    t0 = time.perf_counter()
    compute = deploy_compute_times(controllers, calib, results[0].trace)
    stages["pi_compute_s"] = time.perf_counter() - t0
    extra["compute_us_per_step"] = compute
    for (c, th) in summary["rms_deg"]:
        extra_cols[(c, th)] = {"Pi µs": f"{compute.get(c, float('nan')):.0f}"}

    if not args.no_driveability and args.seconds is None:
        t0 = time.perf_counter()
        drive = driveability_matrix(list(cycles.values()), controllers, throttles, calib, args.seed,
                                    not args.quiet, adaptive=cfg.adaptive, ref_rate_deg_s=cfg.ref_rate_deg_s,
                                    tuning=tuning)
        stages["driveability_s"] = time.perf_counter() - t0
        for r in results:
            r.metrics.update({f"drive_{k}": v for k, v in drive[(r.cycle, r.controller, r.throttle)].items()})
        for (c, th) in summary["rms_deg"]:
            ds = [drive[(cy, c, th)] for cy in cycles]
            extra_cols[(c, th)]["v RMS km/h"] = f"{np.mean([d['speed_rms_kmh'] for d in ds]):.3f}"
            extra_cols[(c, th)]["T RMS N·m"] = f"{np.mean([d['torque_rms_nm'] for d in ds]):.2f}"
            extra_cols[(c, th)]["tip-in ms"] = f"{np.nanmean([d['tipin_delay_ms'] for d in ds]):.1f}"

    sections: dict[str, str] = {}
    step_rows: list[dict[str, Any]] = []
    if not args.no_steps:
        t0 = time.perf_counter()
        step_rows = step_suite_rows(controllers, args.calibration, calib, throttles, tuning)
        stages["steps_s"] = time.perf_counter() - t0
        sections["Step suite (ideal sensor, rest-to-rest moves)"] = steps_markdown(step_rows)
    extra["steps"] = step_rows

    t0 = time.perf_counter()
    plots = write_plots(out, results, 1.0 / cfg.rate_hz)
    if cfg.adaptive:
        plots += plot_identified(out, results, throttles, calib)
    stages["plots_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    table = summary_table(results, extra_cols)
    notes = findings(summary, list(throttles), args.calibration)
    # compiling (or loading from the cache) the chunked scans: part of the stages above, shown apart
    stages["compile_s"] = COMPILE_SECONDS[0] - compile0
    info["stages_s"] = stages
    info["total_wall_s"] = time.perf_counter() - t_start
    write_csv(out / "results.csv", results)
    if step_rows:
        write_steps_csv(out / "steps.csv", step_rows)
    write_report(out / "report.md", results, info, plots, table, notes, sections)
    stages["report_s"] = time.perf_counter() - t0
    info["total_wall_s"] = time.perf_counter() - t_start
    if cfg.adaptive:  # the parameters each adaptive controller holds at the end: reusable as --calibration
        held, listing = adapted_params(results, calib), []
        for (c, th, cy), p in held.items():
            row = {"controller": c, "throttle": th, "cycle": cy}
            row.update({"error": p} if isinstance(p, str) else {"file": f"{ADAPTED_DIR}/{adapted_files[(c, th, cy)]}"})
            listing.append(row)
        write_adapted(adapted_dir, {adapted_files[k]: p for k, p in held.items() if not isinstance(p, str)})
        extra["adapted_params"] = listing
    write_json(out / "results.json", results, info, extra)
    if args.json:
        write_json(Path(args.json), results, info, extra)
    print()
    print(table)
    print()
    for line in notes:
        print("- " + line)
    print(f"\nwall time {info['total_wall_s']:.1f} s; closed loops over {info['lanes']} lanes "
          f"({info['simulated_s_per_controller']:.0f} s simulated per controller): "
          + ", ".join(f"{k} {v['real_time_factor']:,.0f}x" for k, v in info["controllers"].items())
          + " real time (controllers sharing a JAX loop share its figure)")
    print("stages: " + ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in stages.items()))
    written = ["results.json", "results.csv", *(["steps.csv"] if step_rows else []), "report.md"]
    if cfg.adaptive:
        written.append(f"{ADAPTED_DIR}/ ({sum('file' in r for r in extra['adapted_params'])} params JSON)")
    print(f"wrote {', '.join(str(out / w) for w in written)} and {len(plots)} plots")
    return 0


def step_suite_rows(controllers: list[str], calibration_name: str, calib, throttles: dict[str, Any],
                    tuning: dict[str, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """The step suite as rows, one per (controller, throttle, move), for every controller asked for.

    Controllers that share a JAX loop (mpc and empc: the same QP) share one run and its rows (the
    ``loop`` field says which); each loop runs all throttles in one vmapped batch.
    """
    from benchmarks.loop.steps import run_step_suites

    by_loop = {}
    for key in loop_names(controllers):
        law = jax_law(key, calib, settings=(tuning or {}).get(key))
        by_loop[key] = run_step_suites(law, calib, throttles, law_name=key, preview=controller(key).preview)
    rows = []
    for name in controllers:
        key = CATALOG[name].loop
        for th, res in by_loop[key].items():
            for m in res.metrics:
                rows.append({"controller": name, "loop": key, "throttle": th, "calibration": calibration_name,
                             "move": m.case.name, "t_settle_ms": 1e3 * m.settle_s, "t_opt_ms": 1e3 * m.t_opt_s,
                             "ratio": m.ratio, "overshoot_deg": m.overshoot_deg, "sse_deg": m.sse_deg,
                             "cycle_deg": m.cycle_deg, "effort_pct": m.effort, "reversals": m.reversals,
                             "ramp_err_deg": m.ramp_err_deg, "stable": bool(m.stable)})
    return rows


def add_sensitivity(sub: argparse._SubParsersAction) -> None:
    from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S

    p = sub.add_parser("sensitivity", help="sweep each parameter over its aging/temperature range",
                       description="Sweep each physical parameter alone over the range spanned by the presets "
                                   "(widened 25 %) while the controllers keep their calibration; tabulate and "
                                   "plot how tracking degrades.")
    p.add_argument("--controllers", default="pid,str,mrac,mpc", help="comma-separated controllers")
    p.add_argument("--calibration", default="new", metavar="PRESET|FILE.json", help="controller calibration")
    p.add_argument("--cycle", default="wltc3b", metavar="NAME|FILE.csv", help="cycle whose α_ref is used")
    p.add_argument("--seconds", type=float, default=60.0, help="length of the busiest window used [s]")
    p.add_argument("--points", type=int, default=7, help="sweep points per parameter (default 7)")
    p.add_argument("--ref-rate", type=float, default=DEFAULT_REF_RATE_DEG_S, metavar="DEG_PER_S",
                   help=f"setpoint gradient limit on α_ref (default {DEFAULT_REF_RATE_DEG_S:g} °/s; 0: none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="bench_out", help="output directory")
    p.set_defaults(func=cmd_sensitivity)


def cmd_sensitivity(args: argparse.Namespace) -> int:
    import json

    from benchmarks.loop.metrics import busiest_window
    from benchmarks.loop.sensitivity import plot_sensitivity, run_sensitivity
    from benchmarks.vehicle.reference import reference_trace
    from mpc_throttle.control.setpoint import shape_reference
    from mpc_throttle.model.presets import load_throttle

    controllers = parse_controllers(args.controllers)
    if not (args.points >= 2 and args.seconds > 1.0):
        raise BenchInputError(f"--points must be ≥ 2 and --seconds > 1 s, got {args.points!r}, {args.seconds!r}")
    if not (math.isfinite(args.ref_rate) and args.ref_rate >= 0):
        raise BenchInputError(f"--ref-rate must be ≥ 0 °/s (0: no limit), got {args.ref_rate!r}")
    calib = load_throttle(args.calibration)
    alpha = shape_reference(np.asarray(reference_trace(args.cycle).alpha_ref), args.ref_rate, CONTROL_PERIOD_S)
    r = alpha[busiest_window(alpha, args.seconds, CONTROL_PERIOD_S)]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = run_sensitivity(controllers, r, calib, points=args.points, seed=args.seed,
                          progress=lambda c: print(f"  {c} done ({time.perf_counter() - t0:.0f} s)"))
    print(res.table())
    plot_sensitivity(res, str(out / "sensitivity.png"), calib)
    doc = {"calibration": args.calibration, "cycle": args.cycle, "seconds": args.seconds,
           "ref_rate_deg_s": args.ref_rate, "values": {k: v.tolist() for k, v in res.values.items()},
           "metrics": res.metrics}
    from mpc_throttle.model.files import write_text_atomic

    write_text_atomic(out / "sensitivity.json", json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out / 'sensitivity.png'} and {out / 'sensitivity.json'} ({time.perf_counter() - t0:.0f} s)")
    return 0
