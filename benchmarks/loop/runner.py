"""The benchmark matrix: every controller over every cycle on every throttle, in the JAX loop.

For each controller one compiled, chunked scan runs all (cycle × throttle) lanes under ``vmap``
(cycles padded to the longest; figures use each lane's own length).  The controller is built from
the *calibration* parameters (default ``new``: what the ECU was calibrated with), while the plant
is the throttle under test — the situation of a car whose throttle has aged.  With ``adaptive``
the online estimator (:mod:`identification.online_jax`) runs inside the loop and feeds its
parameter updates to the controller's bumpless ``set_params``.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.loop.closed_loop import LoopInputs, LoopSettings, run_loops
from benchmarks.loop.metrics import tracking_metrics
from benchmarks.loop.scenarios import BenchInputError, scenario_target, scenario_weights
from benchmarks.loop.split import run_split, splittable
from benchmarks.vehicle.cycles import DriveCycle, cycle
from mpc_throttle.control.catalog import CATALOG, controller, jax_law, loop_names
from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import load_throttle
from mpc_throttle.model.timing import CONTROL_RATE_HZ

__all__ = ["BenchConfig", "LaneResult", "run_matrix", "DEFAULT_CYCLES", "named_cycles", "named_throttles", "input_name"]

DEFAULT_CYCLES = ("nedc", "wltc3b", "ftp75", "hwfet", "us06")


@dataclass(frozen=True)
class BenchConfig:
    """One benchmark run's settings (all stored with the results)."""

    cycles: tuple[str, ...] = DEFAULT_CYCLES
    controllers: tuple[str, ...] = tuple(CATALOG)
    throttles: tuple[str, ...] = ("new", "aged_350k")
    calibration: str = "new"
    scenario: str = "none"
    adaptive: bool = False
    seed: int = 0
    rate_hz: float = CONTROL_RATE_HZ
    substeps: int = 10
    max_seconds: float | None = None  # cut every cycle to this length (quick runs, tests)
    ref_rate_deg_s: float = DEFAULT_REF_RATE_DEG_S  # setpoint gradient limit of the throttle task (0: none)
    keep_traces: bool = True
    #: split every run of a law without long memory in time (:mod:`.split`; False: the unsplit run)
    split: bool = True
    #: tuned settings per controller (a tuning file's, :func:`mpc_throttle.control.catalog.load_tuning`)
    tuning: dict[str, dict[str, Any]] | None = None


@dataclass
class LaneResult:
    cycle: str
    throttle: str
    controller: str
    metrics: dict[str, float]
    trace: dict[str, np.ndarray] | None = field(default=None, repr=False)


def _unique(names: list[str], specs: tuple[str, ...], what: str, option: str) -> None:
    seen: dict[str, str] = {}
    for name, spec in zip(names, specs):
        if name in seen:
            raise BenchInputError(f"two {what} have the name {name!r} ({seen[name]!r} and {spec!r}): results, "
                                  f"plots and tables are keyed by it; rename one file or give it once ({option})")
        seen[name] = spec


def input_name(spec: str) -> str:
    """The name results are keyed by: a built-in name or preset as given, a file by its stem."""
    s = str(spec)
    return Path(s).stem if s.lower().endswith((".csv", ".json")) or os.sep in s or "/" in s else s


def named_cycles(specs: tuple[str, ...]) -> dict[str, DriveCycle]:
    """The cycles by their names (built-in names, or file stems), read once; a clear error when two
    share a name."""
    cycles = [cycle(s) for s in specs]
    _unique([c.name for c in cycles], specs, "cycles", "--cycle")
    return {c.name: c for c in cycles}


def named_throttles(specs: tuple[str, ...]) -> dict[str, ThrottleParams]:
    """The throttles by their names (presets as given, files by stem), read once; a clear error when
    two share a name."""
    names = [input_name(s) for s in specs]
    _unique(names, specs, "throttles", "--throttle")
    return {n: load_throttle(s) for n, s in zip(names, specs)}


def _references(cfg: BenchConfig) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(shaped, raw): the throttle task's reference per cycle, and the ECU's α_ref it came from."""
    from benchmarks.vehicle.reference import reference_trace
    from mpc_throttle.control.setpoint import shape_reference

    refs, raw = {}, {}
    for name, c in named_cycles(cfg.cycles).items():
        tr = reference_trace(c, rate_hz=cfg.rate_hz)
        r = np.asarray(tr.alpha_ref, dtype=float)
        if cfg.max_seconds is not None:
            r = r[: int(round(cfg.max_seconds * cfg.rate_hz))]
        raw[name] = r
        refs[name] = shape_reference(r, cfg.ref_rate_deg_s, 1.0 / cfg.rate_hz)
    return refs, raw


def run_matrix(cfg: BenchConfig, progress: bool = True) -> tuple[list[LaneResult], dict[str, Any]]:
    """Run the matrix; returns the lane results and run information (timings, sizes)."""
    from tqdm.auto import tqdm

    dt = 1.0 / cfg.rate_hz
    calib = load_throttle(cfg.calibration)
    throttles = named_throttles(cfg.throttles)
    cycle_names = list(named_cycles(cfg.cycles))
    t0 = time.perf_counter()
    refs, raw_refs = _references(cfg)
    t_ref = time.perf_counter() - t0
    lanes = [(c, th) for c in cycle_names for th in throttles]
    lengths = np.array([len(refs[c]) for c, _ in lanes])
    n = int(lengths.max())
    rng = np.random.default_rng(cfg.seed)
    noise_by_cycle = {c: rng.standard_normal((n, 2)) for c in cycle_names}
    R = np.stack([np.r_[refs[c], np.full(n - len(refs[c]), refs[c][-1])] for c, _ in lanes])
    # what the setpoint limit heads to: the preview of laws that take it (at the limit they assume)
    A = np.stack([np.r_[raw_refs[c], np.full(n - len(raw_refs[c]), raw_refs[c][-1])] for c, _ in lanes])
    preview_ok = cfg.ref_rate_deg_s == DEFAULT_REF_RATE_DEG_S
    W = np.stack([scenario_weights(cfg.scenario, n, dt) for _ in lanes])
    N = np.stack([noise_by_cycle[c] for c, _ in lanes])
    p_a = ThrottleParams.stack([throttles[th] for _, th in lanes])
    p_b = ThrottleParams.stack([scenario_target(cfg.scenario, throttles[th]) for _, th in lanes])
    p_c = ThrottleParams.stack([calib] * len(lanes))
    settings = LoopSettings(dt=dt, substeps=cfg.substeps)

    # controllers sharing a JAX loop (mpc and empc: the same QP) run it once (see the catalogue)
    runs = loop_names(list(cfg.controllers))
    # With adaptation on, the reference point is the PID calibrated on `calibration` without it.
    baseline = "pid-fixed" if cfg.adaptive else None
    if baseline:
        runs.append(baseline)
    results: list[LaneResult] = []
    timing: dict[str, float] = {}
    sim_seconds = float(lengths.sum()) * dt
    bar = tqdm(total=len(runs) * n, unit="step", unit_scale=True, disable=not progress,
               desc="closed loops", dynamic_ncols=True)
    per_run: dict[str, Any] = {}
    split_info: dict[str, Any] = {}
    for key in runs:
        name = "pid" if key == baseline else key
        t1 = time.perf_counter()  # a controller's time includes building its law (the explicit table)
        law = jax_law(name, calib, dt, settings=(cfg.tuning or {}).get(name))
        adapt = None
        if cfg.adaptive and key != baseline:
            from identification.online_jax import jax_adaptation

            adapt = jax_adaptation(calib, dt=dt, sensor_age_s=settings.sample_age_s)
        bar.set_postfix_str(key)
        done = [0]

        def tick(k, done=done):
            bar.update(k - done[0])
            done[0] = k

        target = A if preview_ok and controller("pid" if key == baseline else key).preview else None
        if cfg.split and splittable(name, adapt):
            per_run[key], split_info[key] = run_split(law, p_c, p_a, p_b, LoopInputs(R, W, N, target), lengths,
                                                      settings)
            tick(n)
        else:
            per_run[key] = run_loops(law, p_c, p_a, p_b, LoopInputs(R, W, N, target), settings, adapt, tick)
        timing[key] = time.perf_counter() - t1
    bar.close()
    for name in [*cfg.controllers, *([baseline] if baseline else [])]:
        res = per_run[name if name == baseline else CATALOG[name].loop]
        for i, (c, th) in enumerate(lanes):
            m = lengths[i]
            r, theta, u = R[i, :m], res.theta[i, :m], res.u[i, :m]
            metrics = tracking_metrics(r, theta, u, throttles[th], dt)
            metrics["rms_ecu_deg"] = float(np.degrees(np.sqrt(np.mean((theta - raw_refs[c]) ** 2))))
            trace = None
            if cfg.keep_traces:
                trace = {"r": r, "theta": theta, "u": u, "r_ecu": raw_refs[c]}
                if res.published is not None:
                    keep = res.published_k <= m
                    trace["published"] = res.published[i][keep]
                    trace["published_t"] = res.published_k[keep] * dt
            results.append(LaneResult(c, th, name, metrics, trace))
    per_ctrl = {}
    for name in [*cfg.controllers, *([baseline] if baseline else [])]:
        key = name if name == baseline else CATALOG[name].loop
        sharing = [c for c in cfg.controllers if CATALOG[c].loop == key] if name != baseline else [name]
        per_ctrl[name] = {"loop": key, "wall_s": timing[key], "simulated_s": sim_seconds,
                          "real_time_factor": sim_seconds / timing[key], "lanes": len(lanes),
                          "shared_with": [c for c in sharing if c != name],
                          "split": split_info[key].as_dict() if key in split_info else None}
    info = {
        "config": asdict(cfg),
        "names": {"cycles": cycle_names, "throttles": list(throttles)},
        "wall_s": {"references": t_ref, **{f"loop_{k}": v for k, v in timing.items()}},
        "simulated_s_per_controller": sim_seconds,
        "real_time_factor": {k: sim_seconds / v for k, v in timing.items()},
        "controllers": per_ctrl,
        "lanes": len(lanes),
    }
    return results, info
