"""The whole chain in JAX: cycle → driver → shift/clutch → ECU → throttle → engine → vehicle.

One ``lax.scan`` step is one ECU/vehicle period h = 1/rate_hz (100 Hz by default); inside it the
throttle loop runs n = control_rate_hz/rate_hz times (500 Hz: 5 steps) and the manifold, the only
fast state, is integrated with the same 2 ms substeps (linearly implicit, :func:`.engine.manifold_step`).

Why 100 Hz: the slowest fast dynamics outside the manifold are the engine-speed/clutch modes
(J_e against the clutch capacity, ~30 ms) and the driver/ECU loops (≥ 0.1 s); ECUs run their
torque and throttle-reference tasks at 10 ms; and the manifold (τ ≈ 20–100 ms, stiff near
Π → 1) is integrated at 2 ms.  Anything finer only costs time; WLTC runs > 1000× real time.

**Throttle loop** (:class:`ThrottleLoop`): ``(init_carry, step)`` with
``step(carry, alpha_ref_rad) -> (carry, theta_rad)`` called at the control rate with the ECU's
α_ref held over its period (as a 10 ms ECU task feeds a 2 ms throttle task).  :func:`ideal_throttle`
(θ = α_ref) is the default; any controller + the exact plant plugs in the same way, e.g.
:func:`p_spring_loop` (a P controller with spring feed-forward, a demonstration coupling).

Long cycles are cut into chunks of one fixed length, so every cycle reuses one compiled scan.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from benchmarks.vehicle.cycles import DriveCycle, tolerance_band
from benchmarks.vehicle.driver import DriverParams, DriverState, driver_init, driver_step
from benchmarks.vehicle.ecu import ECUParams, ECUState, ecu_init, ecu_step, feedforward_area, pressure_demand
from benchmarks.vehicle.engine import EngineParams, brake_torque, manifold_step, max_brake_torque, throttle_area_inverse
from benchmarks.vehicle.vehicle import (
    DrivelineState,
    ShiftParams,
    ShiftState,
    VehicleParams,
    driveline_step,
    shift_init,
    shift_logic,
    total_ratio,
)
from mpc_throttle._jax import jax, jnp
from mpc_throttle.model.timing import CONTROL_PERIOD_S, CONTROL_RATE_HZ

__all__ = ["ChainSettings", "ThrottleLoop", "ideal_throttle", "p_spring_loop", "controller_loop", "DriveResult",
           "simulate", "idle_point", "driveability", "chain_step", "initial_state", "cycle_inputs", "chunk_steps",
           "CHUNK_S"]

CHUNK_S = 60.0  #: length of one compiled scan chunk [s of cycle time]


@dataclass(frozen=True)
class ChainSettings:
    """Everything that defines the vehicle chain (hashable: it keys compiled scans and the cache).

    Attributes:
        vehicle, shift, engine, driver, ecu: the component settings.
        rate_hz: ECU/vehicle model rate [Hz].  control_rate_hz: throttle-loop rate [Hz]; must be an
            integer multiple of rate_hz.
        ecu_engine: the ECU's (and driver's) model of the engine; None: the engine itself.  A
            different one (e.g. a worn engine with η_vol down 5 %) studies calibration mismatch.
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    shift: ShiftParams = field(default_factory=ShiftParams)
    engine: EngineParams = field(default_factory=EngineParams)
    driver: DriverParams = field(default_factory=DriverParams)
    ecu: ECUParams = field(default_factory=ECUParams)
    rate_hz: float = 100.0
    control_rate_hz: float = CONTROL_RATE_HZ
    ecu_engine: EngineParams | None = None

    def __post_init__(self) -> None:
        n = self.control_rate_hz / self.rate_hz
        if not (self.rate_hz > 0 and n >= 1 and abs(n - round(n)) < 1e-9):
            raise ValueError(
                f"ChainSettings: control_rate_hz ({self.control_rate_hz!r}) must be an integer multiple of "
                f"rate_hz ({self.rate_hz!r}), e.g. 500 and 100")

    @property
    def substeps(self) -> int:
        return int(round(self.control_rate_hz / self.rate_hz))

    @classmethod
    def for_throttle(cls, throttle, **changes) -> ChainSettings:
        """Settings whose throttle body spans the plate travel θ_min..θ_max of a ThrottleParams."""
        return cls(engine=EngineParams.for_throttle(throttle), **changes)


class ThrottleLoop(NamedTuple):
    """A throttle loop at the control rate: ``step(carry, alpha_ref_rad) -> (carry, theta_rad)``."""

    init_carry: Any
    step: Callable[[Any, jax.Array], tuple[Any, jax.Array]]


def _ideal_step(carry, alpha_ref):
    return carry, alpha_ref


def ideal_throttle() -> ThrottleLoop:
    """θ = α_ref: the reference-generation mode."""
    return ThrottleLoop(jnp.asarray(0.0), _ideal_step)


def p_spring_loop(params, theta0: float, kp: float = 800.0, dt: float = CONTROL_PERIOD_S) -> ThrottleLoop:
    """Demonstration coupling: u = T_s(α_ref)/K + kp·(α_ref − θ) [%] on the exact plant.

    Not a benchmark controller (no friction compensation, no integral action): it exists to show
    the coupled mode and the driveability measure.  kp in %/rad.
    """
    from mpc_throttle.model.plant import PlantState, step
    from mpc_throttle.model.spring import spring_torque

    def loop_step(x, alpha_ref):
        u = spring_torque(params, alpha_ref, jnp) / params.K + kp * (alpha_ref - x.theta)
        x1 = step(params, x, u, dt)
        return x1, x1.theta

    return ThrottleLoop(PlantState(jnp.asarray(float(theta0)), jnp.asarray(0.0)), loop_step)


def controller_loop(law, params, theta0: float, plant_params=None, dt: float = CONTROL_PERIOD_S,
                    substeps: int = 10) -> ThrottleLoop:
    """A :class:`~mpc_throttle.control.base.ControllerLaw` closing the loop on the exact plant.

    ``law.init(params, theta0, theta0)`` starts the controller at rest at theta0 [rad]; each
    control period it reads the plate angle of the previous period (an ideal sensor; wrap
    ``plant_params``/measurement noise in your own loop for more) and the plant
    (:func:`mpc_throttle.model.plant.step`, ``plant_params`` or ``params``) advances dt with
    ``substeps`` substeps.  The carry is (controller state, PlantState).
    """
    from mpc_throttle.model.plant import PlantState, step

    plant = params if plant_params is None else plant_params
    x0 = PlantState(jnp.asarray(float(theta0)), jnp.asarray(0.0))

    def loop_step(carry, alpha_ref):
        cs, x = carry
        cs, u = law.step(cs, alpha_ref, x.theta)
        x1 = step(plant, x, u, dt, substeps)
        return (cs, x1), x1.theta

    return ThrottleLoop((law.init(params, float(theta0), float(theta0)), x0), loop_step)


class ChainState(NamedTuple):
    drive: DrivelineState
    p_man: jax.Array
    shift: ShiftState
    driver: DriverState
    ecu: ECUState
    loop: Any


def idle_point(s: ChainSettings) -> tuple[float, float]:
    """(p_man [Pa], plate angle [rad]) of the engine idling at N_idle with no load."""
    e = s.engine
    p = pressure_demand(e, s.ecu, 0.0, s.ecu.N_idle)
    return float(p), float(throttle_area_inverse(e, feedforward_area(e, s.ecu.N_idle, p)))


def chain_step(s: ChainSettings, loop_step, x: ChainState, inp):
    v_ref, a_ref, v_now, gear_cycle = inp
    h = 1.0 / s.rate_hz
    n = s.substeps
    veh, e = s.vehicle, s.engine
    e_model = s.ecu_engine if s.ecu_engine is not None else e
    d = x.drive

    # driver: pedal and brake for the gear in use (or the one being selected)
    g_use = jnp.where(x.shift.gear > 0, x.shift.gear, jnp.maximum(x.shift.target, 1))
    i_use = total_ratio(veh, g_use)
    T_full = jnp.maximum(max_brake_torque(e_model, d.omega_e, s.ecu.pi_max), 20.0)
    F_full = veh.eta_driveline * i_use * T_full / veh.r_wheel
    traction = x.shift.gear > 0
    drv, pedal, brake = driver_step(s.driver, veh, x.driver, v_ref, a_ref, d.speed, F_full, traction, h)

    sh = shift_logic(veh, s.shift, x.shift, d.speed, v_ref, a_ref, pedal, gear_cycle, h)
    pedal_eff = jnp.where(sh.gear > 0, pedal, 0.0)  # the driver lifts off while the clutch is open

    ecu, alpha_ref, p_req, T_dem, fuel_on = ecu_step(e_model, s.ecu, x.ecu, pedal_eff, d.omega_e, x.p_man, h)

    # throttle loop and manifold at the control rate (unrolled: n is small and static)
    carry, p_man = x.loop, x.p_man
    thetas, T_es = [], []
    for _ in range(n):
        carry, theta = loop_step(carry, alpha_ref)
        p_man = manifold_step(e, p_man, theta, d.omega_e, h / n)
        thetas.append(theta)
        T_es.append(brake_torque(e, d.omega_e, p_man, fuel_on))
    loop, thetas, T_es = carry, jnp.stack(thetas), jnp.stack(T_es)
    T_e = jnp.mean(T_es)
    drive, _ = driveline_step(veh, e.J_engine, d, sh.gear, sh.engage, T_e, brake, h)
    out = dict(speed=drive.speed, v_ref=v_now, omega_e=drive.omega_e, p_man=p_man, gear=sh.gear,
               alpha_ref=alpha_ref, theta=thetas, T_e=T_e, T_dem=T_dem, p_req=p_req, pedal=pedal,
               brake=brake, fuel_on=fuel_on, locked=drive.locked)
    return ChainState(drive, p_man, sh, drv, ecu, loop), out


@dataclass(frozen=True, eq=False)
class DriveResult:
    """One simulated cycle at the model rate (arrays in SI units).

    ``signals`` holds: speed, v_ref [m/s]; omega_e [rad/s]; p_man, p_req [Pa]; gear; alpha_ref
    [rad]; theta [rad] with shape (n, substeps) at the control rate; T_e, T_dem [N·m]; pedal,
    brake ∈ [0, 1]; fuel_on; locked.
    """

    cycle: DriveCycle
    settings: ChainSettings
    t: np.ndarray
    signals: dict[str, np.ndarray]

    def __getitem__(self, key: str) -> np.ndarray:
        return self.signals[key]

    def band_fraction(self, dv_kmh: float = 2.0, dt_s: float = 1.0) -> float:
        """Fraction of the time the speed lies in the ±dv_kmh, ±dt_s tolerance band."""
        lo, hi = tolerance_band(self.cycle, self.t, dv_kmh, dt_s)
        v = self.signals["speed"]
        return float(np.mean((v >= lo - 1e-9) & (v <= hi + 1e-9)))

    def speed_rms_kmh(self) -> float:
        """RMS of (speed − target) [km/h]."""
        return float(np.sqrt(np.mean((self.signals["speed"] - self.signals["v_ref"]) ** 2)) * 3.6)


def cycle_inputs(c: DriveCycle, s: ChainSettings) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    t, v_now, _ = c.resample(s.rate_hz)
    tp = t + s.driver.preview
    v_ref = c.speed_at(tp)
    w = s.driver.ff_window
    a_ref = (c.speed_at(tp + 0.5 * w) - c.speed_at(np.maximum(tp - 0.5 * w, 0.0))) / w if w > 0 else c.acceleration(tp)
    g = c.gear_at(t)
    gear = np.full(t.shape, -1, dtype=np.int32) if g is None else g.astype(np.int32)
    return t, (v_ref, a_ref, v_now, gear)


def initial_state(s: ChainSettings, loop: ThrottleLoop) -> ChainState:
    p0, _ = idle_point(s)
    drive = DrivelineState(jnp.asarray(0.0), jnp.asarray(float(s.ecu.N_idle)), jnp.asarray(False))
    return ChainState(drive, jnp.asarray(p0), shift_init(), driver_init(), ecu_init(), loop.init_carry)


def simulate(c: DriveCycle, settings: ChainSettings | None = None, loop: ThrottleLoop | None = None,
             unroll: int = 1) -> DriveResult:
    """Drive cycle c through the chain; θ from ``loop`` (default: the ideal throttle).

    ``unroll`` > 1 unrolls the scan body that many times: about twice the speed at 2, for two to
    three times the compile time (worth it for long batches of one setting, not for one run).
    """
    s = settings if settings is not None else ChainSettings()
    loop = loop if loop is not None else ideal_throttle()
    if not isinstance(c, DriveCycle):
        raise TypeError("simulate expects a DriveCycle (benchmarks.vehicle.cycles.cycle('nedc')), "
                        f"got {type(c).__name__}")
    from benchmarks.loop.kernel import run_chunked

    t, inputs = cycle_inputs(c, s)
    key = (s, loop.step, unroll)
    if key not in _COMPILED and len(_COMPILED) >= 32:
        _COMPILED.clear()
    compiled = _COMPILED.setdefault(key, {})
    _, signals = run_chunked(lambda x, i, _k: chain_step(s, loop.step, x, i), initial_state(s, loop), inputs,
                             chunk=chunk_steps(s), batched=False, compiled=compiled, unroll=unroll)
    return DriveResult(c, s, t, signals)


_COMPILED: dict = {}  # compiled chain chunks by (settings, throttle-loop step, unroll)


def chunk_steps(s: ChainSettings) -> int:
    """Chain steps per compiled chunk (:data:`CHUNK_S` of cycle time)."""
    return int(round(CHUNK_S * s.rate_hz))


def driveability(reference: DriveResult, coupled: DriveResult) -> dict[str, float]:
    """How the car driven by a real throttle loop differs from the ideal-throttle run: the figures of
    :func:`benchmarks.vehicle.driveability.drive_figures`, plus the RMS plate-angle tracking error
    ``theta_rms_deg`` [°] of the coupled run."""
    from benchmarks.vehicle.driveability import drive_figures

    if reference.t.shape != coupled.t.shape:
        raise ValueError("driveability needs two runs of the same cycle at the same rate "
                         f"(got {reference.t.shape[0]} and {coupled.t.shape[0]} samples)")
    out = drive_figures(coupled.cycle, coupled.t, reference.signals, coupled.signals, coupled.settings.rate_hz)
    e_th = coupled["theta"] - coupled["alpha_ref"][:, None]
    out["theta_rms_deg"] = float(np.degrees(np.sqrt(np.mean(e_th**2))))
    return out
