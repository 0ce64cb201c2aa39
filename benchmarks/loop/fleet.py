"""The fleet benchmark: every controller on a seeded fleet of drifted throttles, three ways.

For each controller loop of the catalogue (:mod:`mpc_throttle.control.catalog`; ``mpc`` and
``empc`` share one JAX loop) and each member of a fleet drawn by
:func:`mpc_throttle.model.fleet.sample_fleet`, the cycle (or cycles) run in the closed loop of
:mod:`.closed_loop` (exact plant, two potentiometers, ADS1115 quantisation and seeded noise),
vmapped over the members, three ways:

* ``fixed``: the law built from the calibration (``new``), every adaptation off — no online
  estimator, and STR's and MRAC's own adaptation frozen (their ``adapt=False``);
* ``adaptive``: the law built from the calibration with the online estimator
  (:func:`identification.online_jax.jax_adaptation`, the entry the benchmark matrix uses) feeding
  its ``set_params``, and each law's own adaptation on; for the MPC the online QP whose
  ``set_params`` rebuilds the QP and observer from the estimate (:func:`adaptive_law`);
* ``oracle``: the law built from the member's true parameters, adaptation off (the calibration of
  that very throttle: adaptation could only move it away from the truth); for the MPC, whose
  explicit table is built outside ``jit``, the same QP solved online in JAX from each member's
  parameters (:func:`oracle_law`).

Then the step suite (:func:`.steps.run_step_suite`, through the same sensor chain) runs on every
member: the fixed and oracle laws from a fresh start, the adaptive law from what it ended the cycle
with — the parameters it holds (the estimator's last publication) and, for STR and MRAC, their
adapted states (``resume``: STR's RLS estimate, MRAC's ratios ρ).

Laws whose catalogue entry takes a preview (``preview``: PID, MPC) get the α_ref the setpoint
limit heads to as ``target``, at the default limit, as in the benchmark matrix.

**Randomness** is derived from the seed and the member index only, never from the order in which
work is done: the fleet (``SeedSequence(seed).spawn(n)``), each member's sensor noise on each cycle
(``SeedSequence([seed, 1, member, cycle])``) and in the step suite (``SeedSequence([seed, 2,
member])``).  Every controller and every way sees the same noise (common random numbers).

**Shards.**  The work is cut into shards (one loop, one way, up to ``shard_size`` members); each
shard is one vmapped batch and returns only figures (no traces), so memory stays that of one
shard.  Shards run here one after the other, or on Dask distributed workers (``client``); the
shards and so the numbers are the same either way (tests/test_fleet_bench.py).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np

from mpc_throttle.control.catalog import CATALOG, controller, jax_law, loop_names
from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.timing import CONTROL_RATE_HZ

__all__ = ["FleetConfig", "ShardTask", "WAYS", "CRITERIA", "fleet_shards", "run_shard", "run_fleet",
           "summarise", "FleetInputError", "build_law", "oracle_law", "adaptive_law", "FollowingQPMPC"]

WAYS = ("fixed", "adaptive", "oracle")

#: Acceptance figures of issue 12 ("Done means"), measured and reported, never used to tune:
#: adaptive step ratio within ``ratio_vs_oracle`` of its oracle on every move for ``share`` of the
#: fleet and within ``ratio_vs_oracle_worst`` on the worst member; the online estimate's limp-home
#: edges within ``lh_deg`` and every K-normalised figure within ``rel`` on ``share`` of the fleet.
CRITERIA = {"ratio_vs_oracle": 1.15, "ratio_vs_oracle_worst": 1.5, "share": 0.9, "lh_deg": 0.2, "rel": 0.05}

_NORMALISED = ("J_K", "K_fv_K", "T_c_K", "m_lh_minus_K", "m_lh_plus_K", "k_minus_K", "k_plus_K")
_NOISE_CYCLE, _NOISE_STEPS = 1, 2  # tags of the noise streams (see the module docstring)


class FleetInputError(ValueError):
    """A fleet benchmark setting that cannot run (the message says what to change)."""


@dataclass(frozen=True)
class FleetConfig:
    """One fleet benchmark's settings (all stored with the results).

    Attributes:
        n: fleet size.  seed: seeds the fleet draw and every sensor noise.
        cycles: drive cycles (names or CSV files); each (member, cycle) is one lane.
        controllers: catalogue names; their JAX loops run once each.
        calibration: preset or params file the fixed and adaptive laws are built from.
        max_seconds: run only the busiest stretch of this length [s] of every cycle (where the
            reference moves most: short runs, tests); None: whole cycles.
        ref_rate_deg_s: setpoint gradient limit of the throttle task on α_ref [°/s] (0: none).
        shard_size: members per shard (one vmapped batch; memory grows with it).
        substeps: exact-plant substeps per control period.  rate_hz: control rate [Hz].
        steps: run the step suite after the cycles.
    """

    n: int = 64
    seed: int = 0
    cycles: tuple[str, ...] = ("wltc3b",)
    controllers: tuple[str, ...] = tuple(CATALOG)
    calibration: str = "new"
    max_seconds: float | None = None
    ref_rate_deg_s: float = DEFAULT_REF_RATE_DEG_S
    shard_size: int = 16
    substeps: int = 10
    rate_hz: float = CONTROL_RATE_HZ
    steps: bool = True

    def __post_init__(self) -> None:
        for name in ("n", "seed", "shard_size", "substeps"):
            v = getattr(self, name)
            lo = 0 if name == "seed" else 1
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise FleetInputError(f"{name} (--{name.replace('_', '-')}) must be an integer ≥ {lo}, got {v!r}")
        if not self.cycles:
            raise FleetInputError("give at least one cycle")
        if not self.controllers:
            raise FleetInputError("give at least one controller")
        for c in self.controllers:
            controller(c)
        if self.max_seconds is not None and not (math.isfinite(self.max_seconds) and self.max_seconds > 1.0):
            raise FleetInputError(f"max_seconds (--seconds) must be > 1 s (or None: whole cycles), "
                                  f"got {self.max_seconds!r}")
        if not (math.isfinite(self.ref_rate_deg_s) and self.ref_rate_deg_s >= 0):
            raise FleetInputError(f"ref_rate_deg_s (--ref-rate) must be ≥ 0 °/s (0: no limit), "
                                  f"got {self.ref_rate_deg_s!r}")

    @property
    def loops(self) -> list[str]:
        return loop_names(list(self.controllers))


@dataclass(frozen=True)
class ShardTask:
    """One unit of work: one loop, one way, a few members (their indices and true parameters)."""

    loop: str
    way: str
    members: tuple[int, ...]
    params: tuple[ThrottleParams, ...]
    calibration: ThrottleParams
    config: FleetConfig


# ------------------------------------------------------------------------------- the pieces
def _load_calibration(cfg: FleetConfig) -> ThrottleParams:
    from mpc_throttle.model.presets import load_throttle

    return load_throttle(cfg.calibration)


@lru_cache(maxsize=16)
def _reference(cycle: str, rate_hz: float, max_seconds: float | None, ref_rate_deg_s: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """(shaped, raw) [rad] on ``cycle``: the throttle task's reference (the ECU's α_ref after the
    setpoint limit) and the α_ref it heads to; with ``max_seconds``, their busiest stretch of that
    length (where the reference moves most)."""
    from benchmarks.loop.metrics import busiest_window
    from benchmarks.vehicle.reference import reference_trace
    from mpc_throttle.control.setpoint import shape_reference

    raw = np.asarray(reference_trace(cycle, rate_hz=rate_hz).alpha_ref, dtype=float)
    r = shape_reference(raw, ref_rate_deg_s, 1.0 / rate_hz)
    if max_seconds is not None:
        sl = busiest_window(r, max_seconds, 1.0 / rate_hz)
        r, raw = r[sl], raw[sl]
    return r, raw


def references(cfg: FleetConfig) -> dict[str, np.ndarray]:
    """Every cycle's shaped reference [rad] (cached per process)."""
    return {c: _reference(c, float(cfg.rate_hz), cfg.max_seconds, float(cfg.ref_rate_deg_s))[0] for c in cfg.cycles}


def targets(cfg: FleetConfig) -> dict[str, np.ndarray]:
    """Every cycle's α_ref [rad] that the setpoint limit heads to: the preview of the laws that take
    it (catalogue ``preview``), given only at the limit they assume, as in the benchmark matrix."""
    return {c: _reference(c, float(cfg.rate_hz), cfg.max_seconds, float(cfg.ref_rate_deg_s))[1] for c in cfg.cycles}


_LAWS: dict[tuple, Any] = {}


def build_law(loop: str, calibration: ThrottleParams, dt: float, adapt: bool) -> Any:
    """The catalogue's JAX law of ``loop``; ``adapt=False`` freezes a self-adapting law (STR, MRAC:
    their ``adapt`` setting).  Kept per process, so the compiled step suite is reused."""
    key = (loop, bool(adapt), float(dt), tuple(float(v) for v in calibration.as_dict().values()))
    law = _LAWS.get(key)
    if law is None:
        law = jax_law(loop, calibration, dt)
        if not adapt and controller(loop).adaptive:
            if "adapt" not in {f.name for f in dataclasses.fields(law)}:
                raise FleetInputError(f"controller {loop!r} adapts by itself but its law has no 'adapt' "
                                      "setting to freeze it with")
            law = dataclasses.replace(law, adapt=False)
        _LAWS[key] = law
    return law


_ORACLES: dict[tuple, Any] = {}


def oracle_law(loop: str, calibration: ThrottleParams, dt: float) -> Any:
    """The law of the oracle way, whose ``init`` builds everything from the lane's parameters (each
    member's truth), frozen like the fixed way.

    The catalogue's JAX laws build their gains from the parameters ``init`` is given, except the
    MPC's (:class:`~mpc_throttle.control.mpc.jax_form.ExplicitMPCJax`): its explicit table and
    observer are built outside ``jit`` for the parameters of the calibration (one table takes
    15–30 s here, 64 members would take as long as the whole run), and only its compensation
    follows the parameters it is given.  So the MPC's oracle is the same QP solved online in JAX
    (:class:`benchmarks.tune.mpc_law.QPMPC`, the catalogue MPC's settings): H, F, the preview map
    and the observer gain built in ``init`` from each lane's true parameters (the same matrices as
    ``build_qp``'s to 1e-9 and the same closed loop as the explicit law to 1e-3°,
    tests/test_tune_mpc.py), the box QP solved exactly every period."""
    if controller(loop).loop != "mpc":
        return build_law(loop, calibration, dt, adapt=False)
    key = (loop, float(dt))
    qp = _ORACLES.get(key)
    if qp is None:
        from benchmarks.tune.mpc_law import QPMPC
        from mpc_throttle.control.mpc import MPCSettings

        # the catalogue's JAX MPC without a tuning file: MPCSettings at the loop period (run_shard
        # checks them against the fixed law's)
        qp = _ORACLES[key] = QPMPC(settings=MPCSettings(dt=float(dt)), name=f"{loop}-qp-oracle")
    return qp


class FollowingState(NamedTuple):
    """State of :class:`FollowingQPMPC`: the parameters held, the online QP's state, the last reference [rad]."""

    params: ThrottleParams
    qp: Any
    r_prev: Any


@dataclass(frozen=True, eq=False)
class FollowingQPMPC:
    """The MPC of the adaptive way: the online QP in JAX (:class:`benchmarks.tune.mpc_law.QPMPC`)
    whose ``set_params`` rebuilds the QP, the preview map and the observer gain from the parameters
    the estimator publishes, the jitted benchmark's form of the Pi's background table rebuild (an
    explicit table cannot be rebuilt inside ``jit``).  Bumpless as the explicit law's
    ``set_params``: the disturbance estimate and the last input are rebased to the new compensation
    (:func:`mpc_throttle.control.mpc.observer.rebase_disturbance`), so u does not jump."""

    qp: Any
    name: str = "mpc-qp-following"

    def init(self, params: ThrottleParams, y0: Any, r0: Any) -> FollowingState:
        from mpc_throttle._jax import jnp

        return FollowingState(params, self.qp.init(params, y0, r0), jnp.asarray(r0, dtype=float))

    def step(self, state: FollowingState, r: Any, y: Any, target: Any = None) -> tuple[FollowingState, Any]:
        from mpc_throttle._jax import jnp

        qs, u = self.qp.step(state.qp, r, y, target)
        return state._replace(qp=qs, r_prev=jnp.asarray(r, dtype=float)), u

    def set_params(self, state: FollowingState, params: ThrottleParams) -> FollowingState:
        from mpc_throttle._jax import jnp
        from mpc_throttle.control.mpc.observer import rebase_disturbance

        q = state.qp
        xhat, v_prev = rebase_disturbance(state.params, params, self.qp.settings, (q.xhat[0], q.xhat[1], q.xhat[2]),
                                          q.v_prev, state.r_prev, jnp)
        fresh = self.qp.init(params, xhat[0], state.r_prev)
        return FollowingState(params, fresh._replace(xhat=jnp.stack(xhat), v_prev=jnp.asarray(v_prev)), state.r_prev)


def adaptive_law(loop: str, calibration: ThrottleParams, dt: float) -> Any:
    """The law of the adaptive way: the catalogue's (own adaptation on), except the MPC's, which is
    :class:`FollowingQPMPC` (its QP follows the estimate; the explicit table of the calibration
    would keep the calibration's prediction model for the whole drive)."""
    if controller(loop).loop != "mpc":
        return build_law(loop, calibration, dt, adapt=True)
    key = ("following", loop, float(dt))
    law = _ORACLES.get(key)
    if law is None:
        law = _ORACLES[key] = FollowingQPMPC(oracle_law(loop, calibration, dt), name=f"{loop}-qp-following")
    return law


@dataclass(frozen=True)
class Resumed:
    """A law whose ``init`` takes the state of an earlier run instead of parameters: the law's
    ``resume`` (what it learnt kept) or, for a law with nothing of its own to keep, ``init`` from
    the parameters that state holds.  For the step suite after a cycle."""

    law: Any

    @property
    def name(self) -> str:
        return getattr(self.law, "name", type(self.law).__name__)

    def init(self, state: Any, y0: Any, r0: Any) -> Any:
        resume = getattr(self.law, "resume", None)
        return resume(state, y0, r0) if resume is not None else self.law.init(state.params, y0, r0)

    def step(self, state: Any, r: Any, y: Any, **kw: Any) -> tuple[Any, Any]:
        return self.law.step(state, r, y, **kw)

    def set_params(self, state: Any, params: ThrottleParams) -> Any:
        return self.law.set_params(state, params)


def cycle_noise(seed: int, member: int, cycle_index: int, n: int) -> np.ndarray:
    """Member ``member``'s standard-normal noise of both sensors on cycle ``cycle_index``, (n, 2)."""
    ss = np.random.SeedSequence([int(seed), _NOISE_CYCLE, int(member), int(cycle_index)])
    return np.random.default_rng(ss).standard_normal((n, 2))


def steps_noise_seed(seed: int, member: int) -> int:
    """The step suite's noise seed of member ``member``."""
    return int(np.random.SeedSequence([int(seed), _NOISE_STEPS, int(member)]).generate_state(1)[0])


def _member(tree: Any, i: int) -> Any:
    from mpc_throttle._jax import jax

    return jax.tree.map(lambda a: a[i], tree)


def _learnt(loop: str, state: Any) -> dict[str, list[float]]:
    """The figures a self-adapting law learnt (STR: RLS estimate; MRAC: ratios ρ), for the record."""
    if hasattr(state, "rls"):
        return {"str_rls_theta": [float(v) for v in state.rls.theta]}
    if hasattr(state, "rho"):
        return {"mrac_rho": [float(v) for v in state.rho]}
    return {}


def estimate_errors(held: ThrottleParams, truth: ThrottleParams) -> dict[str, float]:
    """What the parameters a controller holds miss of the truth: the limp-home edges [°] and the
    K-normalised figures (relative)."""
    out = {"theta_lh_minus_err_deg": math.degrees(held.theta_lh_minus - truth.theta_lh_minus),
           "theta_lh_plus_err_deg": math.degrees(held.theta_lh_plus - truth.theta_lh_plus)}
    nh, nt = held.normalised(), truth.normalised()
    for name in _NORMALISED:
        out[f"{name}_rel_err"] = float(getattr(nh, name)) / float(getattr(nt, name)) - 1.0
    return out


def estimator_record(adapt: Any, state: Any, truth: ThrottleParams) -> dict[str, Any]:
    """What the online estimator says at the end of a run, against the truth: per figure whether
    the data identified it (unidentified figures keep the calibration's value), the estimate's
    standard deviation (relative for the K-normalised figures, in degrees for the edges) and its
    error in standard deviations, z = (estimate − truth)/std (the coverage check: |z| ≤ 2)."""
    from identification import online as core

    st = jax_tree_numpy(state)
    c = adapt.constants
    q = np.asarray(core.estimate(c, st, np))
    sd = np.asarray(core.std(c, st, np))
    t = np.asarray(truth.to_vector(core.FIGURES), dtype=float)
    ident = np.asarray(core.identified(c, st, np))
    out: dict[str, Any] = {"identified": {}, "std": {}, "z": {}}
    for j, name in enumerate(core.FIGURES):
        edge = name.startswith("theta")
        out["identified"][name] = bool(ident[j])
        out["std"][name] = math.degrees(sd[j]) if edge else float(sd[j] / abs(t[j]))
        out["z"][name] = float((q[j] - t[j]) / sd[j])
    return out


def jax_tree_numpy(tree: Any) -> Any:
    """A pytree of (JAX) arrays as NumPy arrays."""
    from mpc_throttle._jax import jax

    return jax.tree.map(np.asarray, tree)


# ------------------------------------------------------------------------------- one shard
def run_shard(task: ShardTask) -> dict[str, Any]:
    """Run one shard: the cycles vmapped over its members, then the step suite per member.

    Returns ``{"loop", "way", "members": [record per member], "wall_s": {"cycles", "steps"},
    "cpu_s": {"cycles", "steps"}}`` (CPU time of the process, every thread: on a shared machine the
    work, where the wall time is the work and the waiting); a
    record has the cycle figures (per cycle and combined), the step suite's per-move figures and,
    for the adaptive way, the parameters held at the end with their errors and the learnt figures.
    """
    from benchmarks.loop.closed_loop import LoopInputs, LoopSettings, run_loops
    from benchmarks.loop.metrics import tracking_metrics
    from benchmarks.loop.split import run_split
    from benchmarks.loop.steps import run_step_suites

    cfg = task.config
    dt = 1.0 / cfg.rate_hz
    adaptive = task.way == "adaptive"
    built = build_law(task.loop, task.calibration, dt, adapt=adaptive)
    law = (adaptive_law(task.loop, task.calibration, dt) if adaptive
           else oracle_law(task.loop, task.calibration, dt) if task.way == "oracle" else built)
    if law is not built:  # the MPC's online QP: the catalogue law's settings
        qp = getattr(law, "qp", law)
        settings = getattr(getattr(built, "settings", None), "mpc", None)
        if qp.settings != settings:
            raise FleetInputError(f"the {task.loop} {task.way} law's QP settings {qp.settings} are not the "
                                  f"catalogue law's {settings}")
    refs = references(cfg)
    lengths = {c: len(r) for c, r in refs.items()}
    n_max = max(lengths.values())
    loop_settings = LoopSettings(dt=dt, substeps=cfg.substeps)
    if adaptive and n_max > loop_settings.chunk:
        # the unsplit run's inputs built at the length the kernel's chunked scan pads them to (last
        # sample held, as it does): the same numbers without the kernel's padded copy of every input
        n_max = -(-n_max // loop_settings.chunk) * loop_settings.chunk
    lanes = [(i, m, c) for ci, c in enumerate(cfg.cycles) for i, m in enumerate(task.members)]
    R = np.stack([np.r_[refs[c], np.full(n_max - lengths[c], refs[c][-1])] for _, _, c in lanes])
    target = None
    if controller(task.loop).preview and cfg.ref_rate_deg_s == DEFAULT_REF_RATE_DEG_S:
        tg = targets(cfg)
        target = np.stack([np.r_[tg[c], np.full(n_max - lengths[c], tg[c][-1])] for _, _, c in lanes])
    n_cyc = max(lengths.values())
    N = np.zeros((len(lanes), n_max, 2))
    for k, (_, m, c) in enumerate(lanes):
        N[k, :lengths[c]] = cycle_noise(cfg.seed, m, cfg.cycles.index(c), lengths[c])
    N[:, n_cyc:] = N[:, n_cyc - 1:n_cyc]  # past the longest cycle: its last sample held (the kernel's padding)
    plants = [task.params[i] for i, _, _ in lanes]
    p_plant = ThrottleParams.stack(plants)
    p_ctrl = p_plant if task.way == "oracle" else ThrottleParams.stack([task.calibration] * len(lanes))
    adapt = None
    if adaptive:
        from identification.online_jax import jax_adaptation

        adapt = jax_adaptation(task.calibration, dt=dt, sensor_age_s=loop_settings.sample_age_s)
    t0, c0 = time.perf_counter(), time.process_time()
    if adaptive:
        res = run_loops(law, p_ctrl, p_plant, p_plant, LoopInputs(R, 0.0, N, target), loop_settings, adapt)
    else:  # no adaptation in the loop (laws frozen): split in time, segments per lane (benchmarks.loop.split)
        res, _ = run_split(law, p_ctrl, p_plant, p_plant, LoopInputs(R, 0.0, N, target),
                           [lengths[c] for _, _, c in lanes], loop_settings)
    t_cycles, c_cycles = time.perf_counter() - t0, time.process_time() - c0

    records = []
    for i, m in enumerate(task.members):
        truth = task.params[i]
        rec: dict[str, Any] = {"member": int(m), "cycles": {}}
        for k, (li, _, c) in enumerate(lanes):
            if li == i:
                n = lengths[c]
                rec["cycles"][c] = tracking_metrics(R[k, :n], res.theta[k, :n], res.u[k, :n], truth, dt)
        for key in ("rms_deg", "rms_settled_deg"):
            rec[key] = math.sqrt(float(np.mean([v[key] ** 2 for v in rec["cycles"].values()])))
        if adaptive:
            # the lane of the member's last cycle: what the controller holds after all of them
            k_last = max(k for k, (li, _, _) in enumerate(lanes) if li == i)
            end = _member(res.law_state, k_last)
            held = ThrottleParams(**{f: float(v) for f, v in end.params.as_dict().items()})
            rec["held"] = held.as_dict()
            rec["estimate"] = estimate_errors(held, truth)
            rec["learnt"] = _learnt(task.loop, end)
            rec["estimator"] = estimator_record(adapt, _member(res.est_state, k_last), truth)
            rec["_end_state"] = end
        records.append(rec)

    t1, c1 = time.perf_counter(), time.process_time()
    if cfg.steps:  # every member's suite in one vmapped run (lanes = members × moves)
        names = [str(rec["member"]) for rec in records]
        plants = {k: task.params[i] for i, k in enumerate(names)}
        seeds = {k: steps_noise_seed(cfg.seed, rec["member"]) for k, rec in zip(names, records)}
        suite_law: Any = law
        if adaptive and getattr(law, "resume", None) is not None:
            suite_law, start = Resumed(law), {k: rec["_end_state"] for k, rec in zip(names, records)}
        elif adaptive:  # nothing of its own learnt: the law from the parameters it holds (the same as
            # Resumed's init; a law state with arrays, the MPC's table, is no lane params)
            start = {k: ThrottleParams(**rec["held"]) for k, rec in zip(names, records)}
        else:
            start = {k: (plants[k] if task.way == "oracle" else task.calibration) for k in names}
        suites = run_step_suites(suite_law, start, plants, dt=dt, substeps=cfg.substeps, sensors=True,
                                 noise_seed=seeds, law_name=task.loop)
        for k, rec in zip(names, records):
            rec["steps"] = {mt.case.name: {"ratio": float(mt.ratio), "settle_s": float(mt.settle_s),
                                           "t_opt_s": float(mt.t_opt_s), "overshoot_deg": float(mt.overshoot_deg),
                                           "sse_deg": float(mt.sse_deg)}
                            for mt in suites[k].metrics if not mt.case.is_ramp}
    for rec in records:
        rec.pop("_end_state", None)
    return {"loop": task.loop, "way": task.way, "members": records,
            "wall_s": {"cycles": t_cycles, "steps": time.perf_counter() - t1},
            "cpu_s": {"cycles": c_cycles, "steps": time.process_time() - c1}}


# ------------------------------------------------------------------------------- the whole run
def fleet_shards(cfg: FleetConfig, fleet_members: list[ThrottleParams], calibration: ThrottleParams) -> list[ShardTask]:
    """The shards of a run, in a fixed order: loop, way, then members in blocks of shard_size."""
    out = []
    for loop in cfg.loops:
        for way in WAYS:
            for a in range(0, cfg.n, cfg.shard_size):
                idx = tuple(range(a, min(a + cfg.shard_size, cfg.n)))
                out.append(ShardTask(loop, way, idx, tuple(fleet_members[i] for i in idx), calibration, cfg))
    return out


def run_fleet(cfg: FleetConfig, client: Any = None, progress: Callable[[int, int], None] | None = None
              ) -> dict[str, Any]:
    """Run the fleet benchmark; shards here (``client`` None) or on a Dask ``distributed.Client``.

    Returns the document written as fleet.json: config, fleet (members' draws), per-member records
    per loop and way, the summary (:func:`summarise`) and the wall time of each stage.
    """
    from mpc_throttle.model.fleet import sample_fleet

    t_start, c_start = time.perf_counter(), time.process_time()
    calibration = _load_calibration(cfg)
    fleet = sample_fleet(cfg.n, cfg.seed)
    t_draw = time.perf_counter() - t_start
    t0 = time.perf_counter()
    refs = references(cfg)
    t_refs = time.perf_counter() - t0
    tasks = fleet_shards(cfg, fleet.members, calibration)
    t0 = time.perf_counter()
    results: list[Any] = [None] * len(tasks)
    if client is None:
        for k, task in enumerate(tasks):
            results[k] = run_shard(task)
            if progress is not None:
                progress(k + 1, len(tasks))
    else:
        from distributed import as_completed

        futures = client.map(run_shard, tasks, pure=False)
        index = {f.key: k for k, f in enumerate(futures)}
        done = 0
        for fut in as_completed(futures):
            results[index[fut.key]] = fut.result()
            done += 1
            if progress is not None:
                progress(done, len(tasks))
    t_shards = time.perf_counter() - t0

    records: dict[str, dict[str, list[dict[str, Any]]]] = {}
    compute: dict[str, float] = {}
    cpu: dict[str, float] = {}
    for res in results:
        records.setdefault(res["loop"], {}).setdefault(res["way"], []).extend(res["members"])
        for into, part in ((compute, "wall_s"), (cpu, "cpu_s")):
            for stage, v in res.get(part, {}).items():
                key = f"{stage}_{res['loop']}_{res['way']}"
                into[key] = into.get(key, 0.0) + v
    for loop in records:
        for way in records[loop]:
            records[loop][way].sort(key=lambda r: r["member"])
    doc = {
        "config": {**dataclasses.asdict(cfg), "calibration_params": calibration.as_dict()},
        "criteria": dict(CRITERIA),
        "fleet": [{"member": i, "km": float(fleet.km[i]), "temperature_c": float(fleet.temperature_c[i]),
                   "params": p.as_dict()} for i, p in enumerate(fleet.members)],
        "cycle_seconds": {c: len(r) / cfg.rate_hz for c, r in refs.items()},
        "records": records,
    }
    doc["summary"] = summarise(doc)
    cyc = sum(v for k, v in compute.items() if k.startswith("cycles_"))
    stp = sum(v for k, v in compute.items() if k.startswith("steps_"))
    doc["wall_s"] = {"fleet_draw": t_draw, "references": t_refs, "shards_wall": t_shards,
                     "cycles_compute": cyc, "steps_compute": stp, "per_shard_stage": compute,
                     "total": time.perf_counter() - t_start,
                     # CPU seconds of this process (all threads; with Dask workers elsewhere, only
                     # this process's): what the run costs on an idle machine, whatever the load
                     "cpu_per_shard_stage": cpu, "cpu_total": time.process_time() - c_start,
                     "scheduler": "in-process" if client is None else str(getattr(client, "scheduler_info", dict)()
                                                                           .get("address", "dask"))}
    return doc


# ------------------------------------------------------------------------------- figures
def _quantiles(x: list[float]) -> dict[str, float]:
    """Median, p90 and worst as sample values (inverted CDF: a never-settled member is inf, not nan)."""
    a = np.asarray(x, dtype=float)
    a = np.where(np.isnan(a), np.inf, a)
    return {"median": float(np.quantile(a, 0.5, method="inverted_cdf")),
            "p90": float(np.quantile(a, 0.9, method="inverted_cdf")), "worst": float(np.max(a))}


def summarise(doc: dict[str, Any]) -> dict[str, Any]:
    """Per loop and way: median, p90 and worst over the fleet of each move's step ratio and of the
    tracking and settled RMS; per loop, the adaptive-against-oracle ratio check and the estimate's
    accuracy (:data:`CRITERIA`)."""
    crit = doc["criteria"]
    out: dict[str, Any] = {}
    for loop, ways in doc["records"].items():
        s: dict[str, Any] = {}
        for way, recs in ways.items():
            w: dict[str, Any] = {k: _quantiles([r[k] for r in recs]) for k in ("rms_deg", "rms_settled_deg")}
            if recs and "steps" in recs[0]:
                w["ratio"] = {mv: _quantiles([r["steps"][mv]["ratio"] for r in recs]) for mv in recs[0]["steps"]}
            s[way] = w
        ad, orc = ways.get("adaptive"), ways.get("oracle")
        if ad and orc and "steps" in ad[0]:
            rel = np.array([[a["steps"][mv]["ratio"] / o["steps"][mv]["ratio"] for mv in a["steps"]]
                            for a, o in zip(ad, orc)])
            rel = np.where(np.isnan(rel), np.inf, rel)
            share = float(np.mean(np.all(rel <= crit["ratio_vs_oracle"], axis=1)))
            worst = float(np.max(rel))
            s["adaptive_vs_oracle"] = {
                "share_within": share, "worst": worst,
                "per_move_worst": {mv: float(np.max(rel[:, j])) for j, mv in enumerate(ad[0]["steps"])},
                "pass": bool(share >= crit["share"] and worst <= crit["ratio_vs_oracle_worst"])}
        if ad and "estimate" in ad[0]:
            est: dict[str, Any] = {}
            ok_all = np.ones(len(ad), dtype=bool)
            for key in ad[0]["estimate"]:
                v = np.array([r["estimate"][key] for r in ad])
                tol = crit["lh_deg"] if key.endswith("_deg") else crit["rel"]
                ok = np.abs(v) <= tol
                ok_all &= ok
                est[key] = {"share_within": float(np.mean(ok)), "median_abs": float(np.median(np.abs(v))),
                            "worst_abs": float(np.max(np.abs(v))), "tolerance": tol}
            est["share_all_within"] = float(np.mean(ok_all))
            est["pass"] = bool(est["share_all_within"] >= crit["share"])
            if "estimator" in ad[0]:
                names = list(ad[0]["estimator"]["z"])
                est["identified_share"] = {f: float(np.mean([r["estimator"]["identified"][f] for r in ad]))
                                           for f in names}
                est["coverage_2std"] = {f: float(np.mean([abs(r["estimator"]["z"][f]) <= 2.0 for r in ad]))
                                        for f in names}
            s["estimate"] = est
        out[loop] = s
    return out
