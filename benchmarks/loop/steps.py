"""The step suite: rest-to-rest steps and a slow ramp on the exact plant, with their metrics.

Every controller of the package (PID, STR, MRAC, MPC) is measured on the same moves (issue 4):
10→80°, 80→10°, 5→15° (across limp-home), 9→11° (inside it), 20→21°, 30→60°, and a slow ramp
20→60° at 20 °/s.  The plant is the exact one (:mod:`mpc_throttle.model.plant`, Karnopp stiction,
500 Hz control with 10 substeps); the controller may be built from other parameters than the plant
(e.g. PID tuned for ``new`` running on ``aged_350k``).

Metrics per move (angles in degrees at this user-facing edge):

* ``settle_s`` — time after the step from which |θ − θ_ref| ≤ 0.1° holds to the end of the run;
* ``ratio`` — settle_s over the time-optimal rest-to-rest move of the same plant with |u| ≤ 100 %
  (:func:`time_optimal_move`, bang-bang with one switch, switching time found by bisection);
* ``overshoot_deg`` — the largest excursion past the target, in the direction of the move;
* ``sse_deg`` — |mean error| over the last 0.2 s; ``cycle_deg`` — half the peak-to-peak angle over
  the last 0.2 s (limit-cycle amplitude);
* ``effort`` — mean |u| [%]; ``reversals`` — sign changes of Δu larger than 0.5 % (chatter);
* for the ramp, ``ramp_err_deg`` — the largest tracking error while the reference moves.

Two back-ends: ``"jax"`` (the law's ``step`` under ``jit`` + ``lax.scan``, ``vmap`` over the
moves) and ``"python"`` (a plain loop with :func:`mpc_throttle.model.plant_py.step_py`, for laws
that are not JAX-traceable, such as an OSQP MPC, or for a law's Pi form via ``step_fn``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.spring import spring_torque_scalar
from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = [
    "StepCase",
    "STEP_SUITE",
    "BangBang",
    "StepMetrics",
    "StepSuiteResult",
    "StepSuiteError",
    "time_optimal_move",
    "run_step_suite",
    "run_step_suites",
    "SETTLE_BAND_DEG",
]

SETTLE_BAND_DEG = 0.1  #: settle band ±0.1° (issue 4)
_DEG = math.pi / 180.0
U_MAX = 100.0


class StepSuiteError(ValueError):
    """A move or setting the suite cannot run (the message says what to change)."""


@dataclass(frozen=True)
class StepCase:
    """One move of the suite.

    Attributes:
        name: label in the table.
        start_deg, end_deg: rest angle before and target after the move [°].
        duration_s: run time after the move starts [s].
        ramp_deg_per_s: 0 for a step; otherwise the reference moves at this rate [°/s].
        large: a large step (the PID target ratio ≤ 2 applies to these).
    """

    name: str
    start_deg: float
    end_deg: float
    duration_s: float = 1.0
    ramp_deg_per_s: float = 0.0
    large: bool = False

    @property
    def is_ramp(self) -> bool:
        return self.ramp_deg_per_s > 0.0

    def reference(self, t: np.ndarray) -> np.ndarray:
        """θ_ref(t) [rad] for t [s] measured from the start of the move (t < 0: at rest)."""
        a, b = self.start_deg, self.end_deg
        if not self.is_ramp:
            ref = np.where(t < 0.0, a, b)
        else:
            d = math.copysign(1.0, b - a)
            ref = np.clip(a + d * self.ramp_deg_per_s * np.maximum(t, 0.0), min(a, b), max(a, b))
        return np.asarray(ref, dtype=float) * _DEG

    @property
    def ramp_end_s(self) -> float:
        return abs(self.end_deg - self.start_deg) / self.ramp_deg_per_s if self.is_ramp else 0.0


STEP_SUITE: tuple[StepCase, ...] = (
    StepCase("10→80", 10.0, 80.0, large=True),
    StepCase("80→10", 80.0, 10.0, large=True),
    StepCase("5→15", 5.0, 15.0),
    StepCase("9→11", 9.0, 11.0),
    StepCase("20→21", 20.0, 21.0),
    StepCase("30→60", 30.0, 60.0, large=True),
    StepCase("ramp 20→60", 20.0, 60.0, duration_s=2.6, ramp_deg_per_s=20.0),
)

PRE_ROLL_S = 0.1  #: time at rest with r = start before the move [s]


# ---------------------------------------------------------------------------------- the bound
@dataclass(frozen=True)
class BangBang:
    """The time-optimal rest-to-rest move: u = ±100 % until ``t_switch``, then ∓100 % until rest."""

    t_switch: float  #: [s]
    t_total: float  #: arrival at rest on the target [s]
    peak_speed: float  #: [rad/s]


def _accel(p: ThrottleParams, theta: float, omega: float, u: float, s: float) -> float:
    return (p.K * u - spring_torque_scalar(p, theta) - p.K_fv * omega - p.T_c * s) / p.J


def _rk4(p: ThrottleParams, th: float, om: float, u: float, s: float, h: float) -> tuple[float, float]:
    a1 = _accel(p, th, om, u, s)
    w2 = om + 0.5 * h * a1
    a2 = _accel(p, th + 0.5 * h * om, w2, u, s)
    w3 = om + 0.5 * h * a2
    a3 = _accel(p, th + 0.5 * h * w2, w3, u, s)
    w4 = om + h * a3
    a4 = _accel(p, th + h * w3, w4, u, s)
    return th + h / 6.0 * (om + 2 * w2 + 2 * w3 + w4), om + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)


def time_optimal_move(
    p: ThrottleParams, theta0: float, theta1: float, *, h: float = 1e-4, tol_s: float = 1e-7
) -> BangBang:
    """The minimum-time rest-to-rest move θ0 → θ1 [rad] of the exact plant with |u| ≤ 100 %.

    For this second-order plant with monotone motion the optimum is bang-bang with one switch
    (Pontryagin; the friction torque has a fixed sign −T_c·d while the plate moves in direction d):
    full drive u = 100·d until t_s, full braking u = −100·d until ω = 0.  The stop angle grows
    monotonically with t_s, so t_s is found by bisection until the plate stops on θ1.  Motion is
    integrated by RK4 with step h [s]; the stop instant is interpolated inside the last step.
    """
    if not (p.theta_min <= theta0 <= p.theta_max and p.theta_min <= theta1 <= p.theta_max):
        raise StepSuiteError(
            f"both angles must lie in the travel [{p.theta_min:.4g}, {p.theta_max:.4g}] rad, got "
            f"{theta0!r} → {theta1!r} (radians, not degrees)"
        )
    if theta1 == theta0:
        return BangBang(0.0, 0.0, 0.0)
    d = 1.0 if theta1 > theta0 else -1.0
    if d * (p.K * U_MAX * d - spring_torque_scalar(p, theta0)) <= p.T_c:
        raise StepSuiteError(f"the plate cannot break away from {theta0!r} rad toward {theta1!r} at |u| = 100 %")

    # Phase 1 on a fixed grid until the target is passed (the switch lies before that).
    traj = [(theta0, 0.0)]
    th, om = theta0, 0.0
    while d * (th - theta1) < 0.0:
        th, om = _rk4(p, th, om, U_MAX * d, d, h)
        traj.append((th, om))
        if len(traj) > 10_000_000 * h + 100_000:
            raise StepSuiteError("the plate does not reach the target under full drive")

    def stop_after(ts: float) -> tuple[float, float, float]:
        i = min(int(ts / h), len(traj) - 1)
        th, om = traj[i]
        rest = ts - i * h
        if rest > 0.0:
            th, om = _rk4(p, th, om, U_MAX * d, d, rest)
        t = ts
        vmax = abs(om)
        while True:
            th1, om1 = _rk4(p, th, om, -U_MAX * d, d, h)
            if d * om1 <= 0.0:
                frac = om / (om - om1) if om != om1 else 1.0
                return th + 0.5 * om * frac * h, t + frac * h, vmax
            th, om, t = th1, om1, t + h

    lo, hi = 0.0, (len(traj) - 1) * h
    while hi - lo > tol_s:
        mid = 0.5 * (lo + hi)
        if d * (stop_after(mid)[0] - theta1) < 0.0:
            lo = mid
        else:
            hi = mid
    ts = 0.5 * (lo + hi)
    _, t_total, vmax = stop_after(ts)
    return BangBang(ts, t_total, vmax)


# ---------------------------------------------------------------------------------- metrics
@dataclass(frozen=True)
class StepMetrics:
    """The figures of one move (see the module docstring)."""

    case: StepCase
    settle_s: float
    t_opt_s: float
    ratio: float
    overshoot_deg: float
    sse_deg: float
    cycle_deg: float
    effort: float
    reversals: int
    ramp_err_deg: float
    stable: bool


def _metrics(case: StepCase, t: np.ndarray, r: np.ndarray, y: np.ndarray, u: np.ndarray,
             t_opt: float) -> StepMetrics:
    after = t >= 0.0
    t, r, y, u = t[after], r[after], y[after], u[after]
    e_deg = (r - y) / _DEG
    target = case.end_deg
    y_deg = y / _DEG
    finite = bool(np.all(np.isfinite(y)) and np.all(np.isfinite(u)))
    t_ref_end = case.ramp_end_s
    outside = np.nonzero((np.abs(y_deg - target) > SETTLE_BAND_DEG) | (t < t_ref_end))[0]
    if not finite:
        settle = math.inf
    elif len(outside) == 0:
        settle = 0.0
    elif outside[-1] == len(t) - 1:
        settle = math.inf
    else:
        settle = float(t[outside[-1] + 1]) - t_ref_end
    d = math.copysign(1.0, case.end_deg - case.start_deg)
    overshoot = max(float(np.max(d * (y_deg - target))), 0.0) if finite else math.inf
    tail = t >= t[-1] - 0.2
    sse = abs(float(np.mean(e_deg[tail])))
    cycle = 0.5 * float(np.max(y_deg[tail]) - np.min(y_deg[tail]))
    du = np.diff(u)
    du = du[np.abs(du) > 0.5]
    reversals = int(np.sum(np.sign(du[1:]) != np.sign(du[:-1]))) if len(du) > 1 else 0
    ramp_err = float(np.max(np.abs(e_deg[t < t_ref_end]))) if case.is_ramp else math.nan
    ratio = settle / t_opt if (t_opt > 0 and not case.is_ramp) else math.nan
    stable = finite and math.isfinite(settle) and cycle < 1.0
    return StepMetrics(case, settle, t_opt, ratio, overshoot, sse, cycle,
                       float(np.mean(np.abs(u))), reversals, ramp_err, stable)


@dataclass
class StepSuiteResult:
    """Metrics and traces (t [s], r, y [rad], u [%]) of every move, for one law on one plant."""

    law_name: str
    plant_name: str
    metrics: list[StepMetrics]
    traces: list[dict[str, np.ndarray]] = field(repr=False, default_factory=list)

    def __getitem__(self, name: str) -> StepMetrics:
        for m in self.metrics:
            if m.case.name == name:
                return m
        raise KeyError(f"no move {name!r}; the moves are {[m.case.name for m in self.metrics]}")

    def table(self) -> str:
        head = (f"{'law':<12}{'plant':<11}{'move':<12}{'settle ms':>10}{'opt ms':>8}{'ratio':>7}"
                f"{'overshoot°':>11}{'sse°':>8}{'cycle°':>8}{'|u| %':>7}{'rev':>5}{'ramp err°':>10}")
        rows = [head]
        for m in self.metrics:
            rows.append(
                f"{self.law_name:<12}{self.plant_name:<11}{m.case.name:<12}{1e3 * m.settle_s:>10.1f}"
                f"{1e3 * m.t_opt_s:>8.1f}{m.ratio:>7.2f}{m.overshoot_deg:>11.3f}{m.sse_deg:>8.3f}"
                f"{m.cycle_deg:>8.3f}{m.effort:>7.1f}{m.reversals:>5d}{m.ramp_err_deg:>10.3f}"
            )
        return "\n".join(rows)


# ---------------------------------------------------------------------------------- runners
def run_step_suite(
    law: Any,
    params: ThrottleParams,
    *,
    plant_params: ThrottleParams | None = None,
    cases: tuple[StepCase, ...] = STEP_SUITE,
    backend: str = "jax",
    step_fn: Callable[[Any, float, float], tuple[Any, float]] | None = None,
    init_fn: Callable[[ThrottleParams, float, float], Any] | None = None,
    dt: float = CONTROL_PERIOD_S,
    substeps: int = 10,
    law_name: str | None = None,
    plant_name: str = "",
    warmup_s: float = 0.0,
    warmup_seed: int = 0,
    sensors: bool = False,
    noise_seed: int = 0,
) -> StepSuiteResult:
    """Run every move of ``cases`` in closed loop and compute its metrics.

    Args:
        law: a controller law (:class:`mpc_throttle.control.base.ControllerLaw`).
        params: the parameters the controller is built from.
        plant_params: the plant's parameters (default: ``params``).
        backend: ``"jax"`` (law.step jitted, moves vmapped) or ``"python"`` (plain loop).
        step_fn, init_fn: for ``"python"``, the law's Pi form (default ``law.step``/``law.init``).
        dt, substeps: control period [s] and plant substeps per period.
        warmup_s: before each move, this long [s] of seeded random steps between 15° and 70°
            (one every 0.25 s), then 0.3 s at rest on the start angle — time for an adaptive law
            to learn the plant it runs on.  The metrics only see the move itself.
        sensors: measure the angle through the two potentiometers and the ADS1115 (16-bit
            quantisation, ~190 µV RMS noise at 860 SPS; :func:`mpc_throttle.model.sensors.
            measure_angle`) with noise seeded by ``noise_seed``, instead of using the exact angle.
            The metrics are always computed on the true plate angle.
    """
    plant = params if plant_params is None else plant_params
    if backend not in ("jax", "python"):
        raise StepSuiteError(f"backend must be 'jax' or 'python', got {backend!r}")
    if not cases:
        raise StepSuiteError("give at least one StepCase")
    if not (math.isfinite(warmup_s) and warmup_s >= 0):
        raise StepSuiteError(f"warmup_s must be ≥ 0 s, got {warmup_s!r}")
    n_warm = int(round(warmup_s / dt))
    n_pre = int(round((PRE_ROLL_S if n_warm == 0 else 0.3) / dt)) + n_warm
    n_max = n_pre + max(int(round(c.duration_s / dt)) for c in cases)
    t = (np.arange(n_max) - n_pre + 1) * dt  # time at the end of each period (sample of y)
    t_ref = (np.arange(n_max) - n_pre) * dt  # time at which r is applied
    refs = np.stack([c.reference(t_ref) for c in cases])
    if n_warm:
        per = int(round(0.25 / dt))
        levels = np.random.default_rng(warmup_seed).uniform(15.0, 70.0, n_warm // per + 1) * _DEG
        refs[:, :n_warm] = np.repeat(levels, per)[:n_warm]
    theta0s = np.array([c.start_deg * _DEG for c in cases])
    noise = (np.random.default_rng(noise_seed).standard_normal((len(cases), n_max, 2)) if sensors
             else np.zeros((len(cases), n_max, 2)))

    if backend == "jax":
        ys, us = _jax_moves(law, params, [plant], refs, theta0s, noise, dt, substeps, sensors)
        ys, us = ys[0], us[0]
    else:
        from mpc_throttle.model.plant_py import step_py
        from mpc_throttle.model.sensors import measure_angle

        step = step_fn or law.step
        init = init_fn or law.init
        ys = np.empty_like(refs)
        us = np.empty_like(refs)
        for i, th0 in enumerate(theta0s):
            state = init(params, float(th0), float(refs[i, 0]))
            th, om = float(th0), 0.0
            y = th  # the first reading is the rest angle; then each period's end, measured
            for k in range(n_max):
                state, u = step(state, float(refs[i, k]), y)
                u = float(u)
                th, om = step_py(plant, th, om, u, dt, substeps)
                y = float(measure_angle(th, noise[i, k])) if sensors else th
                ys[i, k], us[i, k] = th, u

    return _result(law, law_name, plant_name, plant, cases, t, refs, ys, us, n_pre, dt)


def _result(law, law_name, plant_name, plant, cases, t, refs, ys, us, n_pre, dt) -> StepSuiteResult:
    metrics, traces = [], []
    for i, c in enumerate(cases):
        n = n_pre + int(round(c.duration_s / dt))
        t_opt = math.nan if c.is_ramp else time_optimal_move(plant, c.start_deg * _DEG, c.end_deg * _DEG).t_total
        metrics.append(_metrics(c, t[:n], refs[i, :n], ys[i, :n], us[i, :n], t_opt))
        traces.append({"t": t[:n], "r": refs[i, :n], "y": ys[i, :n], "u": us[i, :n]})
    return StepSuiteResult(law_name or getattr(law, "name", type(law).__name__), plant_name, metrics, traces)


def _jax_moves(law, params, plants, refs, theta0s, noise, dt, substeps, sensors, preview=False):
    """The moves on every plant in one vmapped kernel run (lanes = plants × moves); returns
    (θ, u) of shape (plants, moves, n) with θ at the end of each period.  ``preview``: the law's
    step gets ``target=`` the move's reference (the suite's reference is not rate-limited, so what
    a setpoint limit would head to is the reference itself)."""
    from benchmarks.loop.closed_loop import LoopInputs, run_loops
    from benchmarks.loop.kernel import LoopSettings

    m, n = refs.shape
    # the kernel's loop with a fresh reading of the angle at each control instant (no conversion
    # age) through the sensor chain, or the exact angle
    ls = LoopSettings(dt=float(dt), substeps=int(substeps), age_substeps=0, noise=bool(sensors),
                      ideal_sensor=not sensors, chunk=n + 1)
    # run_loops gives θ at each control instant, the suite's samples are at the period ends: one
    # more period (reference held), and θ shifted by one
    r1 = np.tile(np.concatenate([refs, refs[:, -1:]], axis=1), (len(plants), 1))
    if noise.ndim == 4:  # one noise per plant: (plants, moves, n, 2)
        n1 = np.concatenate([noise, noise[:, :, -1:]], axis=2).reshape(len(plants) * m, n + 1, 2)
    else:
        n1 = np.tile(np.concatenate([noise, noise[:, -1:]], axis=1), (len(plants), 1, 1))
    P = plants[0] if len(plants) == 1 else ThrottleParams.stack([p for p in plants for _ in range(m)])
    res = run_loops(law, params, P, P, LoopInputs(r1, np.zeros_like(r1), n1, r1 if preview else None), ls,
                    theta0=np.tile(theta0s, len(plants)))
    return res.theta[:, 1:].reshape(len(plants), m, n), res.u[:, :-1].reshape(len(plants), m, n)


def run_step_suites(law: Any, params: Any, plants: dict[str, ThrottleParams], *,
                    cases: tuple[StepCase, ...] = STEP_SUITE, dt: float = CONTROL_PERIOD_S, substeps: int = 10,
                    law_name: str | None = None, sensors: bool = False, noise_seed: Any = 0,
                    preview: bool = False) -> dict[str, StepSuiteResult]:
    """:func:`run_step_suite` (JAX back-end, no warm-up) on several plants in one compiled, vmapped
    run: the law built from ``params`` on each plant of ``plants`` (name → parameters).
    ``preview``: pass the reference as ``target=`` too (laws with the catalogue's ``preview``).

    ``params`` may instead be a dict (plant name → what ``law.init`` takes for that plant: its own
    parameters, or a law state for a law that resumes one) and ``noise_seed`` a dict (plant name →
    seed): then each plant's suite is the one :func:`run_step_suite` gives with that plant's
    ``params`` and ``noise_seed`` (a fleet's suites in one run instead of one run each)."""
    if not plants:
        raise StepSuiteError("give at least one plant")
    if not cases:
        raise StepSuiteError("give at least one StepCase")
    names = list(plants)
    for what, arg in (("params", params), ("noise_seed", noise_seed)):
        if isinstance(arg, dict) and set(arg) != set(names):
            raise StepSuiteError(f"{what} given per plant must name the plants {names}, got {list(arg)}")
    n_pre = int(round(PRE_ROLL_S / dt))
    n_max = n_pre + max(int(round(c.duration_s / dt)) for c in cases)
    t = (np.arange(n_max) - n_pre + 1) * dt
    refs = np.stack([c.reference((np.arange(n_max) - n_pre) * dt) for c in cases])
    theta0s = np.array([c.start_deg * _DEG for c in cases])

    def draw(seed):
        return (np.random.default_rng(seed).standard_normal((len(cases), n_max, 2)) if sensors
                else np.zeros((len(cases), n_max, 2)))

    noise = np.stack([draw(noise_seed[k]) for k in names]) if isinstance(noise_seed, dict) else draw(noise_seed)
    if isinstance(params, dict):  # one lane per plant and move: each plant's own params, repeated per move
        import jax

        params = jax.tree.map(lambda *a: np.stack(a), *[params[k] for k in names for _ in cases])
    ys, us = _jax_moves(law, params, [plants[k] for k in names], refs, theta0s, noise, dt, substeps, sensors,
                        preview)
    return {k: _result(law, law_name, k, plants[k], cases, t, refs, ys[j], us[j], n_pre, dt)
            for j, k in enumerate(names)}
