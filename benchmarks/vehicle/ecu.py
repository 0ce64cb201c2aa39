"""Engine control unit (spec ch. 2.6, Figure 9): pedal → torque → manifold pressure → α_ref.

Torque-based structure of a production SI ECU, with the engine model of :mod:`.engine` as the
ECU's own model:

1. **Torque demand**: T_dem = pedal·T_full(N) + ΔT_isc.  The idle speed controller (PI on
   N_idle − N, anti-windup by clamping) acts while the pedal is released, fading out by
   ``pedal_isc``.
2. **Fuel cut on overrun**: pedal released for ``t_cut_delay`` with N > N_cut_on cuts fuel; it
   resumes below N_cut_off or when the pedal passes ``pedal_resume`` (hysteresis in speed and
   pedal against chatter).  During the cut the air path keeps the no-load pressure demand, so
   α_ref does not jump when the fuel goes off or comes back.
3. **Pressure demand**: the torque balance T_ig(p) = T_dem + T_pump(p) + T_fric(N) is linear in
   the manifold pressure (T_ig = c_ig·η_vol·p, T_pump = V_d·(p_exh − p)/4π), so
   p_req = (T_dem + T_fric + V_d·p_exh/4π) / (c_ig·η_vol + V_d/4π), clipped to [p_min, Π_max·p_amb].
4. **Throttle feed-forward**: in steady state the throttle passes what the cylinders take,
   ṁ_at = ṁ_ac(N, p_req); eq. 2 solved for the area gives A_ff = ṁ_ac·sqrt(R·T)/(p_amb·Ψ(Π_req)).
5. **PI on pressure**: A = A_ff + k_p·(p_req − p_man) + I, with conditional integration
   (anti-windup) while A sits at the area limits of the plate's travel.
6. **α_ref**: A_eff(α) of eq. 3 inverted over the plate's travel, so α_ref is a plate angle [rad]
   in θ_min..θ_max (kept ``alpha_margin`` off the stops); idle and light load land near the
   limp-home angle, as in a real car.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from benchmarks.vehicle.engine import (
    RPM,
    EngineParams,
    cylinder_flow,
    max_brake_torque,
    psi,
    throttle_area,
    throttle_area_inverse,
    torque_parts,
)
from mpc_throttle._jax import jax, jnp

__all__ = ["ECUParams", "ECUState", "ecu_init", "ecu_step", "pressure_demand", "feedforward_area"]


@dataclass(frozen=True)
class ECUParams:
    """Attributes:
        N_idle: idle speed target [rad/s].
        isc_kp: idle controller P gain [N·m per rad/s].  isc_ki: I gain [N·m/(rad/s·s)].
        isc_min, isc_max: limits of the idle torque correction [N·m].
        pedal_isc: pedal position [0..1] above which the idle controller is off.
        pedal_cut: pedal position below which the overrun fuel cut may act.
        pedal_resume: pedal position above which fuel comes back during a cut.
        t_cut_delay: how long the pedal must stay released before the cut [s].
        N_cut_on, N_cut_off: fuel cut above N_cut_on, resume below N_cut_off [rad/s].
        p_min: lowest manifold pressure requested with fuel on [Pa].
        pi_max: highest requested p_man/p_amb; also the full-load pedal map (Π at full load) [-].
        kp_area: pressure PI proportional gain [m²/Pa].  ti_area: its integral time [s].
        alpha_margin: α_ref stays this far inside the plate's travel [rad] (production ECUs keep
            the reference off the mechanical stops; the plant, not the reference, hits them).
    """

    N_idle: float = 800.0 * RPM
    isc_kp: float = 0.4
    isc_ki: float = 1.5
    isc_min: float = -5.0
    isc_max: float = 40.0
    pedal_isc: float = 0.05
    pedal_cut: float = 0.005
    pedal_resume: float = 0.03
    t_cut_delay: float = 0.5
    N_cut_on: float = 1400.0 * RPM
    N_cut_off: float = 1100.0 * RPM
    p_min: float = 15000.0
    pi_max: float = 0.95
    kp_area: float = 3.0e-9
    ti_area: float = 0.1
    alpha_margin: float = math.radians(1.0)

    def __post_init__(self) -> None:
        if not self.N_cut_on > self.N_cut_off > self.N_idle > 0:
            raise ValueError("ECUParams: need N_cut_on > N_cut_off > N_idle > 0 [rad/s] (fuel cut hysteresis "
                             f"above idle), got {self.N_cut_on!r}, {self.N_cut_off!r}, {self.N_idle!r}")
        if not 0 < self.pi_max < 1:
            raise ValueError(f"ECUParams.pi_max is a pressure ratio in (0, 1), got {self.pi_max!r}")
        if not (self.kp_area >= 0 and self.ti_area > 0 and self.isc_max > self.isc_min):
            raise ValueError("ECUParams: need kp_area ≥ 0, ti_area > 0 and isc_max > isc_min")
        if not 0 <= self.alpha_margin < math.radians(10.0):
            raise ValueError(f"ECUParams.alpha_margin is a small angle in [0, 10°) [rad], got {self.alpha_margin!r}")


class ECUState(NamedTuple):
    """Pressure-PI integral [m²], idle-controller integral [N·m], fuel cut active, time the pedal
    has been released [s]."""

    i_area: jax.Array
    i_isc: jax.Array
    fuel_cut: jax.Array
    t_released: jax.Array


def ecu_init() -> ECUState:
    return ECUState(jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(False), jnp.asarray(0.0))


def pressure_demand(e: EngineParams, c: ECUParams, T_dem, omega):
    """p_req [Pa] giving brake torque T_dem [N·m] at ω [rad/s] (step 3 of the module doc)."""
    k = e.displacement / (4.0 * math.pi)
    T_ig1, _, T_fric = torque_parts(e, omega, 1.0)  # T_ig per pascal of manifold pressure
    p = (T_dem + T_fric + k * e.p_exh) / (T_ig1 + k)
    return jnp.clip(p, c.p_min, c.pi_max * e.p_amb)


def feedforward_area(e: EngineParams, omega, p_req):
    """A_ff [m²]: the area that passes ṁ_ac(ω, p_req) at p_req (eq. 2 inverted for A_eff)."""
    m_req = cylinder_flow(e, omega, p_req)
    return m_req * math.sqrt(e.R_air * e.T_amb) / (e.p_amb * psi(e, p_req / e.p_amb))


def ecu_step(e: EngineParams, c: ECUParams, st: ECUState, pedal, omega, p_man, h: float):
    """One ECU task period h [s]: (state, α_ref [rad], p_req [Pa], T_dem [N·m], fuel_on ∈ {0, 1})."""
    # idle speed control, fading out with the pedal
    err_n = c.N_idle - omega
    w_isc = jnp.clip(1.0 - pedal / c.pedal_isc, 0.0, 1.0)
    raw = c.isc_kp * err_n + st.i_isc
    dT_isc = jnp.clip(raw, c.isc_min, c.isc_max)
    isc_free = (w_isc > 0) & ~(((raw >= c.isc_max) & (err_n > 0)) | ((raw <= c.isc_min) & (err_n < 0)))
    i_isc = jnp.where(isc_free & ~st.fuel_cut,
                      jnp.clip(st.i_isc + h * c.isc_ki * err_n, c.isc_min, c.isc_max), st.i_isc)
    T_dem = pedal * max_brake_torque(e, omega, c.pi_max) + w_isc * dT_isc

    # overrun fuel cut: pedal released for t_cut_delay above N_cut_on; resumes below N_cut_off or
    # when the pedal passes pedal_resume (speed and pedal hysteresis against chatter)
    released = pedal < c.pedal_cut
    t_released = jnp.where(released, st.t_released + h, 0.0)
    enter = (t_released >= c.t_cut_delay) & (omega > c.N_cut_on)
    stay = (pedal < c.pedal_resume) & (omega > c.N_cut_off)
    fuel_cut = jnp.where(st.fuel_cut, stay, enter)

    # the air path does not jump when the fuel is cut: the no-load pressure is requested
    p_req = pressure_demand(e, c, jnp.where(fuel_cut, 0.0, T_dem), omega)
    A_ff = feedforward_area(e, omega, p_req)
    A_lo = throttle_area(e, e.alpha_closed + c.alpha_margin)
    A_hi = throttle_area(e, e.alpha_open - c.alpha_margin)
    err_p = p_req - p_man
    A_raw = A_ff + c.kp_area * err_p + st.i_area
    A_cmd = jnp.clip(A_raw, A_lo, A_hi)
    wind = ((A_raw >= A_hi) & (err_p > 0)) | ((A_raw <= A_lo) & (err_p < 0))
    i_area = jnp.where(wind, st.i_area,
                       jnp.clip(st.i_area + h * c.kp_area / c.ti_area * err_p, -0.25 * A_hi, 0.25 * A_hi))
    alpha_ref = throttle_area_inverse(e, A_cmd)
    fuel_on = jnp.where(fuel_cut, 0.0, 1.0)
    return ECUState(i_area, i_isc, fuel_cut, t_released), alpha_ref, p_req, T_dem, fuel_on
