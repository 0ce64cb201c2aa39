"""Driver model (spec ch. 2.4, Figure 7): PI on the speed error with feed-forward of the cycle's
acceleration, split into accelerator pedal and brake.

The driver wants the acceleration a_dem = a_ref + k_p·(v_ref − v) + ∫k_i·(v_ref − v) dt and knows
the car well enough to turn it into a wheel force, F_dem = m_eq·a_dem + F_road(v) (that is the
feed-forward a human driver learns).  A positive F_dem is asked of the engine as the fraction of
the full-load wheel force in the gear in use, pedal = F_dem / F_full(N, gear); a negative one is
asked of the brakes, brake = −F_dem / F_brake,max.  Engine braking on the overrun is left to the
integral term.  Anti-windup: the integrator stops while the pedal or brake is saturated in the
direction of the error and while no gear transmits torque (clutch open), and is bounded.

v_ref and a_ref are taken ``preview`` seconds ahead (a driver looks at the trace ahead of the
cursor), a_ref as the mean slope over ``ff_window``; :mod:`.drive_sim` builds these arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from benchmarks.vehicle.vehicle import VehicleParams, road_load
from mpc_throttle._jax import jax, jnp

__all__ = ["DriverParams", "DriverState", "driver_init", "driver_step"]


@dataclass(frozen=True)
class DriverParams:
    """Attributes:
        kp: proportional gain [1/s] (m/s² of demand per m/s of speed error).
        ki: integral gain [1/s²].
        i_max: bound of the integral term [m/s²].
        preview: how far ahead on the trace the driver reads v_ref and a_ref [s].
        ff_window: the feed-forward acceleration is the mean slope of the trace over this window
            around the preview point [s] (0: the slope of the current segment).  The 1 Hz tables
            are piecewise linear with 0.1 mph steps, so their slope jumps every second; a driver
            follows the trend, not the steps.
    """

    kp: float = 1.5
    ki: float = 0.4
    i_max: float = 1.5
    preview: float = 0.4
    ff_window: float = 2.0

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "i_max", "preview", "ff_window"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"DriverParams.{name} must be ≥ 0, got {getattr(self, name)!r}")


class DriverState(NamedTuple):
    """Integral of the speed error times k_i [m/s²]."""

    integral: jax.Array


def driver_init() -> DriverState:
    return DriverState(jnp.asarray(0.0))


def driver_step(d: DriverParams, veh: VehicleParams, st: DriverState, v_ref, a_ref, speed,
                F_full, traction, h: float):
    """One step: (state, pedal ∈ [0, 1], brake ∈ [0, 1]).

    F_full: wheel force at full pedal in the gear in use [N] (> 0); traction: True while a gear
    is engaged (the integrator holds otherwise).
    """
    e = v_ref - speed
    a_dem = a_ref + d.kp * e + st.integral
    F_dem = veh.m_eq * a_dem + road_load(veh, speed)
    pedal_raw = F_dem / jnp.maximum(F_full, 1.0)
    brake_raw = -F_dem / veh.F_brake_max
    pedal = jnp.clip(pedal_raw, 0.0, 1.0)
    brake = jnp.clip(brake_raw, 0.0, 1.0)
    saturated = ((pedal_raw >= 1.0) & (e > 0)) | ((brake_raw >= 1.0) & (e < 0))
    active = (traction | (F_dem < 0.0)) & ~saturated
    integral = jnp.where(active, jnp.clip(st.integral + h * d.ki * e, -d.i_max, d.i_max), st.integral)
    return DriverState(integral), pedal, brake
