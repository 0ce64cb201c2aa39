"""Outputs of a benchmark run: results.json, results.csv, the terminal table, PNG plots, report.md."""

from __future__ import annotations

import csv
import json
import math
import platform
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.loop.metrics import METRIC_UNITS, busiest_window
from benchmarks.loop.runner import LaneResult
from mpc_throttle.model.files import OutputPathError, write_bytes_atomic

__all__ = ["versions", "write_json", "write_csv", "summary_table", "write_plots", "write_report", "plot_identified",
           "SCHEMA_VERSION", "steps_markdown", "write_steps_csv", "STEP_FIELDS", "ADAPTED_DIR", "adapted_params",
           "adapted_names", "member_adapted_names", "check_adapted_dir", "write_adapted"]

#: Version of the layout of results.json / results.csv / steps.csv (docs/benchmarks.md describes
#: every field); bumped when a field changes meaning or goes away.
SCHEMA_VERSION = 2

#: The step rows' fields, in column order (steps.csv; results.json "steps").
STEP_FIELDS = ("controller", "loop", "throttle", "calibration", "move", "t_settle_ms", "t_opt_ms", "ratio",
               "overshoot_deg", "sse_deg", "cycle_deg", "effort_pct", "reversals", "ramp_err_deg", "stable")


def _write_atomic(path: Path, text: str) -> None:
    """Write UTF-8 text to a temporary file beside ``path`` and rename it into place."""
    write_bytes_atomic(path, text.encode("utf-8"))


#: The folder (inside ``--out``) of the parameters each adaptive controller holds at the end of a
#: run: one params JSON per controller and throttle, readable by ``--calibration`` (what an ECU keeps).
ADAPTED_DIR = "adapted"


def adapted_names(controllers: list[str], throttles: list[str], cycles: list[str]) -> dict[tuple[str, str, str], str]:
    """(controller, throttle, cycle) → its file name in :data:`ADAPTED_DIR`:
    ``<controller>_<throttle>.json``, with ``_<cycle>`` when the run has several cycles (each cycle's
    lane adapts from the calibration on its own)."""
    out: dict[tuple[str, str, str], str] = {}
    for c in controllers:
        for th in throttles:
            for cy in cycles:
                out[(c, th, cy)] = f"{_safe(c)}_{_safe(th)}" + (f"_{_safe(cy)}" if len(cycles) > 1 else "") + ".json"
    seen: dict[str, tuple[str, str, str]] = {}
    for key, name in out.items():
        if name in seen:
            raise OutputPathError(f"{seen[name]} and {key} would both write {ADAPTED_DIR}/{name} (names reduced to "
                                  "letters, digits and _.+-): rename a throttle or cycle file")
        seen[name] = key
    return out


def member_adapted_names(controllers: list[str], n: int) -> dict[tuple[str, int], str]:
    """(controller, fleet member) → its file name in :data:`ADAPTED_DIR`: ``<controller>_member<i>.json``."""
    width = len(str(max(n - 1, 0)))
    return {(c, i): f"{_safe(c)}_member{i:0{width}d}.json" for c in controllers for i in range(n)}


def check_adapted_dir(out: Path, names: list[str]) -> Path:
    """``out/adapted`` and its files checked before anything is written (a folder, or a name nothing
    else holds; no file name taken by a folder)."""
    d = out / ADAPTED_DIR
    if d.exists() and not d.is_dir():
        raise OutputPathError(f"{str(d)!r} exists and is not a folder; the adapted parameter files go there: "
                              "move it away or choose another --out")
    for name in names:
        if (d / name).exists() and not (d / name).is_file():
            raise OutputPathError(f"{str(d / name)!r} exists and is not a file; move it away or choose another --out")
    return d


def adapted_params(results: list[LaneResult], calib: Any) -> dict[tuple[str, str, str], Any]:
    """(controller, throttle, cycle) → the parameters the adaptive controller holds at the end of
    that lane: the calibration with the estimator's last published figures (what the law was given,
    :meth:`ThrottleParams.with_vector`), or the reason there are none as a string."""
    from mpc_throttle.model.params import IDENTIFIABLE, ParameterError

    out: dict[tuple[str, str, str], Any] = {}
    for r in results:
        tr = r.trace
        if tr is None or "published" not in tr or not len(tr["published"]):
            continue
        try:
            out[(r.controller, r.throttle, r.cycle)] = calib.with_vector(
                [float(v) for v in tr["published"][-1]], IDENTIFIABLE)
        except ParameterError as exc:
            out[(r.controller, r.throttle, r.cycle)] = f"not a valid parameter set: {exc}"
    return out


def write_adapted(folder: Path, files: dict[str, Any]) -> list[str]:
    """Write ``{file name: ThrottleParams}`` into ``folder`` (created), each temp file + rename;
    returns the names written."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, p in files.items():
        write_bytes_atomic(folder / name, p.to_json().encode("utf-8"))
    return list(files)


def _save_figure(fig: Any, path: Path) -> None:
    """``fig.savefig`` through a temporary file renamed into place."""
    from mpc_throttle.model.files import atomic_output

    with atomic_output(path) as tmp:
        fig.savefig(tmp)


def _safe(name: str) -> str:
    """A name as part of a file name (no path separators or odd characters)."""
    import re

    return re.sub(r"[^A-Za-z0-9_.+-]", "_", name)


def steps_markdown(rows: list[dict[str, Any]]) -> str:
    """The step rows as a Markdown table (rendered from the rows, nothing else)."""
    cols = (("controller", "controller", "{}"), ("throttle", "throttle", "{}"), ("move", "move", "{}"),
            ("t_settle_ms", "settle ms", "{:.1f}"), ("t_opt_ms", "opt ms", "{:.1f}"), ("ratio", "ratio", "{:.2f}"),
            ("overshoot_deg", "overshoot °", "{:.3f}"), ("sse_deg", "sse °", "{:.3f}"),
            ("cycle_deg", "cycle °", "{:.3f}"), ("effort_pct", "|u| %", "{:.1f}"), ("reversals", "rev", "{}"),
            ("ramp_err_deg", "ramp err °", "{:.3f}"))
    head = "| " + " | ".join(c[1] for c in cols) + " |"
    sep = "|" + "|".join("---" if i < 3 else "---:" for i in range(len(cols))) + "|"

    def cell(fmt, v):
        return "–" if isinstance(v, float) and not math.isfinite(v) else fmt.format(v)

    body = ["| " + " | ".join(cell(f, r[k]) for k, _, f in cols) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def write_steps_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """steps.csv: one row per (controller, throttle, move), the fields of :data:`STEP_FIELDS`."""
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(STEP_FIELDS))
    w.writeheader()
    w.writerows(rows)
    _write_atomic(path, buf.getvalue())

_TABLE_COLS = (("rms_deg", "RMS °", "{:.3f}"), ("rms_settled_deg", "settled RMS °", "{:.4f}"),
               ("rms_ecu_deg", "RMS vs ECU °", "{:.3f}"), ("p99_deg", "p99 °", "{:.3f}"),
               ("outside_0p5_pct", ">0.5° %", "{:.2f}"), ("effort_rms_pct", "u RMS %", "{:.1f}"),
               ("reversals_per_s", "rev/s", "{:.0f}"))


def versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in ("mpc-throttle", "jax", "jaxlib", "numpy", "scipy", "osqp", "daqp", "cvxpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _rows(results: list[LaneResult]) -> list[dict[str, Any]]:
    rows = []
    for r in results:
        row = {"cycle": r.cycle, "throttle": r.throttle, "controller": r.controller, **r.metrics}
        if r.trace is not None and "published" in r.trace and len(r.trace["published"]):
            from mpc_throttle.model.params import IDENTIFIABLE

            for k, v in zip(IDENTIFIABLE, r.trace["published"][-1]):
                if k.startswith("theta_"):
                    row[f"identified_{k}_deg"] = float(np.degrees(v))
                else:
                    row[f"identified_{k}"] = float(v)
        rows.append(row)
    return rows


def write_json(path: Path, results: list[LaneResult], info: dict[str, Any],
               extra: dict[str, Any] | None = None) -> None:
    from benchmarks.vehicle.driveability import DRIVE_UNITS

    units = {**METRIC_UNITS, **{f"drive_{k}": v for k, v in DRIVE_UNITS.items()}}
    doc = {"schema_version": SCHEMA_VERSION, "versions": versions(), "units": units, **info,
           "results": _rows(results)}
    if extra:
        doc.update(extra)
    _write_atomic(path, json.dumps(doc, indent=2, default=_json_default) + "\n")


def _json_default(v: Any) -> Any:
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    return float(v)


def write_csv(path: Path, results: list[LaneResult]) -> None:
    import io

    rows = _rows(results)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
    w.writeheader()
    w.writerows(rows)
    _write_atomic(path, buf.getvalue())


def _by(results: list[LaneResult]) -> dict[tuple[str, str], list[LaneResult]]:
    out: dict[tuple[str, str], list[LaneResult]] = {}
    for r in results:
        out.setdefault((r.controller, r.throttle), []).append(r)
    return out


def summary_table(results: list[LaneResult], extra_cols: dict[tuple[str, str], dict[str, str]] | None = None) -> str:
    """Controller × throttle, figures averaged over the cycles (time-weighted for RMS)."""
    head = ["controller", "throttle", *[c[1] for c in _TABLE_COLS]]
    extra_names = sorted({k for d in (extra_cols or {}).values() for k in d})
    head += extra_names
    lines = []
    for (ctrl, th), rs in _by(results).items():
        # RMS figures combine as RMS over the cycles, the others as means
        vals = {k: math.sqrt(np.mean([r.metrics[k] ** 2 for r in rs])) if k.startswith("rms_")
                else float(np.mean([r.metrics[k] for r in rs])) for k, _, _ in _TABLE_COLS}
        row = [ctrl, th, *[fmt.format(vals[k]) for k, _, fmt in _TABLE_COLS]]
        row += [(extra_cols or {}).get((ctrl, th), {}).get(n, "") for n in extra_names]
        lines.append(row)
    widths = [max(len(str(x)) for x in col) for col in zip(head, *lines)]
    fmt_row = lambda row: "  ".join(str(x).rjust(w) if i > 1 else str(x).ljust(w)  # noqa: E731
                                    for i, (x, w) in enumerate(zip(row, widths)))
    sep = "  ".join("-" * w for w in widths)
    return "\n".join([fmt_row(head), sep, *map(fmt_row, lines)])


def per_cycle_table(results: list[LaneResult], metric: str = "rms_deg") -> str:
    """metric per cycle (rows) × controller/throttle (columns), as markdown."""
    cycles = list(dict.fromkeys(r.cycle for r in results))
    cols = list(dict.fromkeys((r.controller, r.throttle) for r in results))
    val = {(r.cycle, r.controller, r.throttle): r.metrics[metric] for r in results}
    head = "| cycle | " + " | ".join(f"{c} / {t}" for c, t in cols) + " |"
    sep = "|---|" + "---|" * len(cols)
    body = [f"| {cy} | " + " | ".join(f"{val[(cy, c, t)]:.3f}" for c, t in cols) + " |" for cy in cycles]
    return "\n".join([head, sep, *body])


def write_plots(out: Path, results: list[LaneResult], dt: float) -> list[str]:
    """PNG plots; returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    traced = [r for r in results if r.trace is not None]
    if traced:
        first = traced[0]
        r = first.trace["r"]
        # The 20 s window with the most reference activity.
        sl = busiest_window(r, 20.0, dt)
        t = np.arange(len(r))[sl] * dt
        for th in dict.fromkeys(x.throttle for x in traced):
            fig, ax = plt.subplots(figsize=(10, 4.5), dpi=110)
            if "r_ecu" in first.trace:
                ax.plot(t, np.degrees(first.trace["r_ecu"][sl]), color="0.6", lw=0.9, label="α_ref (ECU)")
            ax.plot(t, np.degrees(r[sl]), "k--", lw=1.2, label="α_ref (shaped)" if "r_ecu" in first.trace else "α_ref")
            for x in traced:
                if x.cycle == first.cycle and x.throttle == th:
                    ax.plot(t, np.degrees(x.trace["theta"][sl]), lw=1.0, label=x.controller)
            ax.set_xlabel("time [s]")
            ax.set_ylabel("plate angle [°]")
            ax.set_title(f"{first.cycle}, throttle {th}: reference and plate angle (busiest 20 s)", fontsize=10)
            ax.legend(fontsize=8, ncol=3)
            ax.grid(alpha=0.3)
            fig.tight_layout()
            name = f"window_{_safe(first.cycle)}_{_safe(th)}.png"
            _save_figure(fig, out / name)
            plt.close(fig)
            files.append(name)
        fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
        groups = _by(traced)
        data = [np.degrees(np.abs(np.concatenate([x.trace["theta"] - x.trace["r"] for x in rs])))
                for rs in groups.values()]
        ax.boxplot([np.clip(d, 1e-4, None) for d in data], whis=(1, 99), showfliers=False)
        ax.set_xticks(range(1, len(groups) + 1), [f"{c}\n{t}" for c, t in groups], fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel("|tracking error| [°] (box: quartiles, whiskers: p1–p99)")
        ax.set_title("Tracking error distribution over all cycles", fontsize=10)
        ax.grid(alpha=0.3, axis="y")
        fig.tight_layout()
        _save_figure(fig, out / "error_distribution.png")
        plt.close(fig)
        files.append("error_distribution.png")
    groups = _by(results)
    labels = [f"{c}\n{t}" for c, t in groups]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), dpi=110)
    for ax, (key, title) in zip(axes, (("rms_deg", "RMS error [°]"), ("outside_0p5_pct", "time |e| > 0.5° [%]"),
                                        ("reversals_per_s", "u reversals [1/s]"))):
        vals = [np.mean([x.metrics[key] for x in rs]) for rs in groups.values()]
        colors = ["C0" if t == "new" else "C3" for _, t in groups]
        ax.bar(range(len(vals)), vals, color=colors)
        ax.set_xticks(range(len(vals)), labels, fontsize=7)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle("Summary over all cycles (blue: new, red: other throttles)", fontsize=10)
    fig.tight_layout()
    _save_figure(fig, out / "summary.png")
    plt.close(fig)
    files.append("summary.png")
    return files


def plot_identified(out: Path, results: list[LaneResult], throttles: dict[str, Any], calib: Any) -> list[str]:
    """Hysteresis with the identified parameters over time (adaptive runs), one PNG per throttle."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mpc_throttle.model.static_map import static_map

    files = []
    done = set()
    for res in results:
        tr = res.trace
        if tr is None or "published" not in tr or len(tr["published"]) == 0 or res.throttle in done:
            continue
        done.add(res.throttle)
        truth = throttles[res.throttle]

        def params_of(vec):
            return calib.with_vector([float(v) for v in vec])

        pub, t = tr["published"], tr["published_t"]
        grid = np.linspace(truth.theta_min, truth.theta_max, 600)
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.6), dpi=110)
        for p, style, colour, label in ((truth, "-", "k", f"true ({res.throttle})"),
                                        (calib, "--", "0.55", "calibration")):
            up, down = static_map(p, grid)
            a1.plot(up, np.degrees(grid), style, lw=1.4, color=colour, label=label)
            a1.plot(down, np.degrees(grid), style, lw=1.4, color=colour)
        picks = sorted({0, len(pub) // 2, len(pub) - 1})
        for j, idx in enumerate(picks):
            up, down = static_map(params_of(pub[idx]), grid)
            a1.plot(up, np.degrees(grid), color=f"C{j}", lw=1.0, label=f"identified at {t[idx]:.0f} s")
            a1.plot(down, np.degrees(grid), color=f"C{j}", lw=1.0)
        a1.set_xlabel("u [%]")
        a1.set_ylabel("θ [°]")
        a1.set_title(f"Static map: truth, calibration and online estimate ({res.controller}, {res.cycle})",
                     fontsize=9)
        a1.legend(fontsize=7)
        a1.grid(alpha=0.3)
        tn, cn = truth.normalised(), calib.normalised()
        for k, (name, col) in enumerate((("T_c_K", 2), ("K_fv_K", 1), ("m_lh_plus_K", 4), ("k_plus_K", 6))):
            a2.plot(t, pub[:, col] / getattr(tn, name), color=f"C{k}", label=f"{name} estimate / truth")
            a2.axhline(getattr(cn, name) / getattr(tn, name), color=f"C{k}", ls=":", lw=0.8)
        a2.axhline(1.0, color="k", lw=0.8)
        a2.set_xlabel("time [s]")
        a2.set_ylabel("ratio to the true value (dotted: calibration)")
        a2.set_title("Published parameters over time", fontsize=9)
        a2.legend(fontsize=7)
        a2.grid(alpha=0.3)
        fig.tight_layout()
        name = f"identified_{_safe(res.throttle)}.png"
        _save_figure(fig, out / name)
        plt.close(fig)
        files.append(name)
    return files


def write_report(path: Path, results: list[LaneResult], info: dict[str, Any], plots: list[str],
                 table: str, findings: list[str], sections: dict[str, str] | None = None) -> None:
    cfg = info["config"]
    lines = [
        "# mpc-throttle benchmark report",
        "",
        f"Cycles: {', '.join(info['names']['cycles'])}; throttles: {', '.join(info['names']['throttles'])}; "
        "controllers: "
        f"{', '.join(cfg['controllers'])}; calibration (the parameters the controllers start from): "
        f"`{cfg['calibration']}`; scenario: `{cfg['scenario']}`; adaptation: {'on' if cfg['adaptive'] else 'off'}; "
        f"seed {cfg['seed']}; {cfg['rate_hz']:.0f} Hz control, {cfg['rate_hz'] * cfg['substeps'] / 1e3:.0f} kHz "
        "exact plant, ADS1115 sensor chain (quantisation, noise, 1.2 ms conversion age).  "
        + (f"The throttle task limits the ECU's α_ref to {cfg['ref_rate_deg_s']:g} °/s (setpoint gradient "
           "limit); RMS, p99 and settled figures are against that shaped reference, 'RMS vs ECU' against the "
           "raw α_ref." if cfg.get("ref_rate_deg_s") else "The controllers track the raw ECU α_ref."),
        "",
        "## Summary (averaged over cycles)",
        "",
        "```",
        table,
        "```",
        "",
        "## What the figures say",
        "",
        *[f"- {f}" for f in findings],
        "",
        "## RMS tracking error per cycle [°]",
        "",
        per_cycle_table(results),
        "",
    ]
    for title, body in (sections or {}).items():
        lines += [f"## {title}", "", body, ""]
    lines += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
    wall = info.get("wall_s", {})
    lines += ["## Run", "", f"Wall time: {info.get('total_wall_s', sum(wall.values())):.1f} s; stages: "
              + ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in info.get("stages_s", {}).items()) + ".", "",
              "| controller | JAX loop | wall s | simulated s | real-time factor |", "|---|---|---:|---:|---:|"]
    lines += [f"| {c} | {d['loop']} | {d['wall_s']:.1f} | {d['simulated_s']:.0f} | {d['real_time_factor']:,.0f} |"
              for c, d in info.get("controllers", {}).items()]
    lines += ["", "Controllers that share a JAX loop (mpc and empc: the same QP) share its wall time and "
              "real-time factor; the lanes (cycles × throttles) of one loop run vmapped together, so they "
              "share it too.", ""]
    _write_atomic(path, "\n".join(lines))
