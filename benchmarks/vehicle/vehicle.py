"""Longitudinal vehicle, gearbox, slipping/locking clutch and brakes (spec ch. 2.3, 2.5).

Vehicle (one mass; wheel inertia lumped in m_eq = m + J_w/r²):

    m_eq·dv/dt = η·i·T_cl/r − F_roll − F_aero − F_brake,   F_roll = m·g·c_r,  F_aero = ½·ρ·c_d·A·v²

with i = i_gear·i_final the total ratio and T_cl the torque through the clutch.  Engine side:
J_e·dω_e/dt = T_e − T_cl.

Clutch (dry friction, Karnopp's stick–slip logic as in the throttle plant):

* **locked**: ω_e = i·v/r and both inertias move together,
  (m_eq + η·J_e·i²/r²)·dv/dt = η·i·T_e/r − F;  the torque needed to stay locked is
  T_req = T_e − J_e·i·(dv/dt)/r.  The clutch stays locked while |T_req| ≤ capacity.
* **slipping**: T_cl = capacity·sign(ω_e − i·v/r); it locks when the slip speed changes sign in a
  step.  The capacity is C_max × the engagement (0 → 1 over t_engage after a gear is selected) ×
  a launch factor: while the gearbox side turns slower than the engine can idle (i·v/r < N_launch_lo)
  the driver slips the clutch as a function of engine speed, 0 at N_launch_lo, full at
  N_launch_hi, so the engine cannot stall while pulling away or creeping.

Brakes act against motion and hold the car at rest; the car never rolls backwards (v ≥ 0).

Gear choice (:func:`shift_logic`): the cycle's gear where it has one (NEDC), otherwise a
speed/pedal shift map: upshift above N_up(pedal), downshift below N_down(pedal) (kick-down at
high pedal), with a minimum time in gear against hunting; the clutch opens for t_shift per shift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from benchmarks.vehicle.engine import RPM
from mpc_throttle._jax import jax, jnp

__all__ = ["VehicleParams", "ShiftParams", "DrivelineState", "ShiftState", "road_load", "driveline_step",
           "shift_init", "shift_logic", "total_ratio", "G"]

G = 9.81  #: gravity [m/s²]


@dataclass(frozen=True)
class VehicleParams:
    """A mid-size car with a five-speed manual gearbox (SI units).

    Attributes:
        mass: test mass [kg].  J_wheels: inertia of the four wheels [kg·m²].
        c_r: rolling resistance coefficient [-].  cd_a: drag coefficient × frontal area [m²].
        rho_air: air density [kg/m³].  r_wheel: dynamic wheel radius [m].
        gear_ratios: gearbox ratios of gears 1..n [-].  final_drive: final drive ratio [-].
        eta_driveline: gearbox + final drive efficiency [-].
        clutch_capacity: torque the fully engaged clutch transmits [N·m].
        t_engage: time for the clutch to engage after a gear is selected [s].
        N_launch_lo, N_launch_hi: engine speeds [rad/s] over which the driver lets the clutch in
            while the gearbox side turns below N_launch_lo (pulling away, creeping).
        N_lock_min: gearbox-side speed below which the clutch will not stay locked [rad/s]
            (the driver slips or opens it rather than stall the engine).
        F_brake_max: braking force at full brake [N].
    """

    mass: float = 1500.0
    J_wheels: float = 3.6
    c_r: float = 0.011
    cd_a: float = 0.66
    rho_air: float = 1.2
    r_wheel: float = 0.30
    gear_ratios: tuple[float, ...] = (3.55, 1.95, 1.30, 0.97, 0.78)
    final_drive: float = 4.1
    eta_driveline: float = 0.94
    clutch_capacity: float = 300.0
    t_engage: float = 0.3
    N_launch_lo: float = 950.0 * RPM
    N_launch_hi: float = 1700.0 * RPM
    N_lock_min: float = 800.0 * RPM
    F_brake_max: float = 12000.0

    def __post_init__(self) -> None:
        for name in ("mass", "r_wheel", "final_drive", "clutch_capacity", "t_engage", "F_brake_max"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"VehicleParams.{name} must be a positive finite number, got {value!r}")
        for name in ("J_wheels", "c_r", "cd_a", "rho_air"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"VehicleParams.{name} must be ≥ 0, got {getattr(self, name)!r}")
        if not 0 < self.eta_driveline <= 1:
            raise ValueError(f"VehicleParams.eta_driveline is an efficiency in (0, 1], got {self.eta_driveline!r}")
        g = tuple(self.gear_ratios)
        if len(g) < 1 or any(not (r > 0) for r in g) or any(a <= b for a, b in zip(g, g[1:])):
            raise ValueError(f"VehicleParams.gear_ratios must be positive and falling from 1st gear up, got {g!r}")
        if not self.N_launch_hi > self.N_launch_lo >= self.N_lock_min > 0:
            raise ValueError("VehicleParams: need N_launch_hi > N_launch_lo ≥ N_lock_min > 0 [rad/s]")

    @property
    def n_gears(self) -> int:
        return len(self.gear_ratios)

    @property
    def m_eq(self) -> float:
        """Mass plus the wheels' rotational inertia [kg]."""
        return self.mass + self.J_wheels / self.r_wheel**2


@dataclass(frozen=True)
class ShiftParams:
    """Speed/pedal shift map for cycles without prescribed gears (engine speeds in rad/s).

    Attributes:
        N_up_lo, N_up_hi: upshift speed at zero and full pedal [rad/s].
        N_down_lo, N_down_hi: downshift speed at zero and full pedal [rad/s] (kick-down).
        N_declutch: below this engine speed in 1st gear, with the target not accelerating, the
            driver declutches (coming to a stop) [rad/s].
        N_over: never shift down into a gear that would turn the engine faster [rad/s].
        t_shift: clutch-open time of one shift [s].  t_dwell: minimum time in a gear [s].
        v_stop: below this target and actual speed the car is stopped in neutral [m/s].
    """

    N_up_lo: float = 2000.0 * RPM
    N_up_hi: float = 4500.0 * RPM
    N_down_lo: float = 1100.0 * RPM
    N_down_hi: float = 2200.0 * RPM
    N_declutch: float = 1000.0 * RPM
    N_over: float = 5000.0 * RPM
    t_shift: float = 0.5
    t_dwell: float = 2.0
    v_stop: float = 0.3

    def __post_init__(self) -> None:
        if not (self.N_up_lo > self.N_down_lo and self.N_up_hi > self.N_down_hi):
            raise ValueError("ShiftParams: the upshift speeds must exceed the downshift speeds, or the box hunts")
        if not (self.t_shift >= 0 and self.t_dwell >= self.t_shift):
            raise ValueError("ShiftParams: need 0 ≤ t_shift ≤ t_dwell [s]")


def total_ratio(v: VehicleParams, gear):
    """i_gear·i_final for an integer gear array (0 → 0: neutral)."""
    table = jnp.asarray((0.0,) + tuple(v.gear_ratios)) * v.final_drive
    return table[jnp.clip(gear, 0, v.n_gears)]


def road_load(v: VehicleParams, speed):
    """F_roll + F_aero [N] at speed [m/s] ≥ 0 (rolling resistance fades in below 0.1 m/s)."""
    roll = v.mass * G * v.c_r * jnp.clip(speed / 0.1, 0.0, 1.0)
    return roll + 0.5 * v.rho_air * v.cd_a * speed * speed


class DrivelineState(NamedTuple):
    """Vehicle speed [m/s], engine speed [rad/s] and whether the clutch is locked."""

    speed: jax.Array
    omega_e: jax.Array
    locked: jax.Array


def driveline_step(v: VehicleParams, J_e: float, x: DrivelineState, gear, engage, T_e, brake, h: float
                   ) -> tuple[DrivelineState, jax.Array]:
    """Advance vehicle and engine speed by h [s] (semi-explicit Euler with Karnopp lock logic).

    gear: engaged gear (0 = neutral/clutch open); engage ∈ [0, 1]: clutch engagement;
    T_e: engine torque [N·m]; brake ∈ [0, 1].  Returns the new state and the clutch torque [N·m].
    """
    i = total_ratio(v, gear)
    r, eta, m = v.r_wheel, v.eta_driveline, v.m_eq
    s = x.omega_e - i * x.speed / r
    box_speed = i * x.speed / r
    launch = jnp.clip((x.omega_e - v.N_launch_lo) / (v.N_launch_hi - v.N_launch_lo), 0.0, 1.0)
    can_lock = box_speed >= v.N_lock_min
    cap = v.clutch_capacity * engage * jnp.where((x.locked & can_lock) | (box_speed >= v.N_launch_lo), 1.0, launch)
    cap = jnp.where(gear > 0, cap, 0.0)
    F_load = road_load(v, x.speed)
    F_brake = v.F_brake_max * brake

    # locked candidate: one body
    drive = eta * i * T_e / r - F_load
    # brakes hold at rest: they cancel the net force up to their limit
    F_b_locked = jnp.where(x.speed > 1e-6, F_brake, jnp.clip(drive, 0.0, F_brake))
    a_lock = (drive - F_b_locked) / (m + eta * J_e * i * i / (r * r))
    T_req = T_e - J_e * i * a_lock / r

    # slipping candidate
    # at (numerically) zero slip the clutch torque takes the direction lock would need
    sgn = jnp.where(jnp.abs(s) > 1e-9 * (1.0 + jnp.abs(x.omega_e)), jnp.sign(s), jnp.sign(T_req))
    T_cl = cap * sgn
    drive_s = eta * i * T_cl / r - F_load
    F_b_slip = jnp.where(x.speed > 1e-6, F_brake, jnp.clip(drive_s, 0.0, F_brake))
    w_slip = x.omega_e + h * (T_e - T_cl) / J_e
    v_slip = jnp.maximum(x.speed + h * (drive_s - F_b_slip) / m, 0.0)
    s_next = w_slip - i * v_slip / r
    crossed = (s * s_next <= 0.0) & (cap > 0.0)

    # below N_lock_min on the gearbox side the driver slips the clutch rather than stall
    lock = (gear > 0) & (jnp.abs(T_req) <= cap) & (x.locked | crossed) & can_lock
    v_lock = jnp.maximum(x.speed + h * a_lock, 0.0)
    speed = jnp.where(lock, v_lock, v_slip)
    omega_e = jnp.maximum(jnp.where(lock, i * v_lock / r, w_slip), 0.0)
    return DrivelineState(speed, omega_e, lock), jnp.where(lock, T_req, T_cl)


class ShiftState(NamedTuple):
    """Engaged gear (0 = clutch open), gear being shifted to, time left in the shift [s],
    time in the current gear [s], clutch engagement ∈ [0, 1]."""

    gear: jax.Array
    target: jax.Array
    t_left: jax.Array
    t_in_gear: jax.Array
    engage: jax.Array


def shift_init() -> ShiftState:
    z = jnp.asarray(0.0)
    return ShiftState(jnp.asarray(0, dtype=jnp.int32), jnp.asarray(0, dtype=jnp.int32), z, z, z)


def shift_logic(v: VehicleParams, sp: ShiftParams, st: ShiftState, speed, v_ref, a_ref, pedal,
                cycle_gear, h: float) -> ShiftState:
    """Choose and execute gear changes for one step of h [s].

    cycle_gear ≥ 0 is the cycle's prescription (0 = clutch disengaged), −1 means "use the shift
    map".  A change between two gears opens the clutch for t_shift; selecting a gear from
    neutral (pulling away) or a prescribed change (the cycle already contains the clutch-open
    time) engages at once.
    """
    g = st.target
    ratios = jnp.asarray(v.gear_ratios) * v.final_drive
    i_g = total_ratio(v, g)
    i_up = total_ratio(v, jnp.minimum(g + 1, v.n_gears))
    i_dn = total_ratio(v, jnp.maximum(g - 1, 1))
    w = speed / v.r_wheel
    N_g, N_hi, N_lo = i_g * w, i_up * w, i_dn * w

    def n_up(ped):
        return sp.N_up_lo + (sp.N_up_hi - sp.N_up_lo) * jnp.clip(ped, 0.0, 1.0)

    def n_down(ped):
        return sp.N_down_lo + (sp.N_down_hi - sp.N_down_lo) * jnp.clip(ped, 0.0, 1.0)

    # The same wheel force needs pedal·i_g/i_new in the new gear: check the map there too, with
    # 10 % margin, so that a shift never lands the box where the map would shift straight back.
    ped_up = pedal * i_g / jnp.maximum(i_up, 1e-9)
    ped_dn = pedal * i_g / jnp.maximum(i_dn, 1e-9)
    may_shift = st.t_in_gear >= sp.t_dwell
    up = (may_shift & (g >= 1) & (g < v.n_gears) & (N_g > n_up(pedal))
          & (N_hi > 1.1 * n_down(ped_up)))
    # braking towards a slower target: no downshifts, the driver declutches when the revs drop
    braking = (a_ref < -0.2) & (pedal <= 0.0)
    down = (may_shift & (g > 1) & (N_g < n_down(pedal)) & (N_lo < n_up(ped_dn) / 1.1) & (N_lo < sp.N_over)
            & ~braking)
    stopped = (v_ref < sp.v_stop) & (speed < sp.v_stop) & (a_ref <= 0.0)
    lagging = v_ref > speed + 0.3
    # coming to a stop (or lugging with nothing asked): the driver declutches in any gear
    declutch = (g >= 1) & (N_g < sp.N_declutch) & (a_ref <= 0.0) & ~lagging & (st.t_in_gear >= 0.5)
    # from neutral: the highest gear that keeps the engine well above the downshift speed
    fit = jnp.sum(ratios * speed / v.r_wheel > 1.3 * sp.N_down_lo).astype(jnp.int32)
    # (not while the target brakes hard: then the driver stays declutched down to the stop)
    from_neutral = (g == 0) & (v_ref >= sp.v_stop) & ((a_ref > 0.0) | lagging | ((fit >= 1) & (a_ref > -0.2)))
    g_map = jnp.where(up, g + 1, jnp.where(down, g - 1, g))
    g_map = jnp.where(stopped | declutch, 0, g_map)
    g_map = jnp.where(from_neutral, jnp.maximum(fit, 1), g_map)
    prescribed = cycle_gear >= 0
    g_new = jnp.where(prescribed, jnp.clip(cycle_gear, 0, v.n_gears), g_map).astype(jnp.int32)

    changed = g_new != st.target
    between_gears = (st.gear > 0) & (g_new > 0) & ~prescribed
    t_left = jnp.where(changed, jnp.where(between_gears, sp.t_shift, 0.0), jnp.maximum(st.t_left - h, 0.0))
    gear = jnp.where(changed, jnp.where(between_gears | (g_new == 0), 0, g_new),
                     jnp.where(t_left <= 0.0, g_new, st.gear)).astype(jnp.int32)
    t_in_gear = jnp.where(changed, 0.0, st.t_in_gear + h)
    engage = jnp.where(gear == 0, 0.0, jnp.minimum(st.engage + h / v.t_engage, 1.0))
    return ShiftState(gear, g_new, t_left, t_in_gear, engage)
