"""Mean-value model of a naturally aspirated ~2.0 L spark-ignition engine (spec ch. 2.2, 2.7).

Air path:

    ṁ_at = p_amb / sqrt(R·T_amb) · A_eff(α) · Ψ(p_man/p_amb)              spec eq. 2
    A_eff(α) = a0 + a1·α + a2·α²   (α the plate angle [rad], over the travel)   spec eq. 3
    Ψ(Π) = sqrt( 2γ/(γ−1) · (Π_lim^(2/γ) − Π_lim^((γ+1)/γ)) ),
           Π_lim = max(Π, (2/(γ+1))^(γ/(γ−1)))                               spec eq. 4
    dp_man/dt = R·T_man / V_man · (ṁ_at − ṁ_ac)                              (isothermal filling)
    ṁ_ac = η_vol(N) · p_man · V_d · ω_e / (4π·R·T_man)                        (four stroke)

Eq. 4 is printed in the spec with the exponent (γ−1)/γ in the second power; the isentropic nozzle
(Heywood 1988, App. C; Eriksson & Nielsen 2014, ch. 7) has (γ+1)/γ, used here.  Below the critical
ratio Π* ≈ 0.528 the flow is choked.  Near Π → 1, dΨ/dΠ → −∞ and the manifold becomes infinitely
stiff, so above Π_lin = 0.97 Ψ is replaced by the straight line from Ψ(Π_lin) to 0 at Π = 1
(continued for Π > 1 as a small back flow), the standard fix of Eriksson & Nielsen; the pressure
is then integrated linearly-implicitly (:func:`manifold_step`), which is stable at any step.

Torque (per engine cycle, 4π rad):

    T_ig   = η_ig · q_HV · m_air,cyc / (AFR · 4π),  m_air,cyc = η_vol·p_man·V_d/(R·T_man)
    T_pump = V_d · (p_exh − p_man) / (4π)
    T_fric = V_d · FMEP(N) / (4π) + T_acc,    FMEP = c0 + c1·N + c2·N² (Heywood eq. 13.15 form)
    T_e    = T_ig·(fuel on) − T_pump − T_fric

At stoichiometry (λ = 1) with the fuel cut on overrun setting T_ig to 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from mpc_throttle._jax import jax, jnp

__all__ = [
    "EngineParams",
    "psi",
    "throttle_area",
    "throttle_area_inverse",
    "throttle_flow",
    "cylinder_flow",
    "eta_vol",
    "torque_parts",
    "brake_torque",
    "max_brake_torque",
    "manifold_rhs",
    "manifold_step",
    "RPM",
]

RPM = 2.0 * math.pi / 60.0  #: one rev/min in rad/s


@dataclass(frozen=True)
class EngineParams:
    """A naturally aspirated 2.0 L four-stroke SI engine (SI units).

    Attributes:
        displacement: swept volume V_d [m³].
        manifold_volume: intake manifold volume V_man [m³].
        p_amb: pressure before the throttle [Pa].  T_amb: temperature before the throttle [K].
        T_man: manifold air temperature [K].
        R_air: gas constant of air [J/(kg·K)].  gamma: ratio of specific heats [-].
        a0, a1, a2: effective throttle area A_eff(α) = a0 + a1·α + a2·α² [m², m²/rad, m²/rad²]
            (spec eq. 3) for α ∈ [alpha_closed, alpha_open] [rad], the plate's travel.
        psi_lin: pressure ratio above which Ψ is linearised [-] (stiffness near Π → 1).
        eta_vol_c: volumetric efficiency η_vol = c0 + c1·n + c2·n², n = N/1000 rpm [-].
        eta_ig: gross indicated efficiency [-].  q_hv: fuel lower heating value [J/kg].
        afr: stoichiometric air/fuel ratio [-].  p_exh: exhaust back pressure [Pa].
        fmep_c: friction mean effective pressure c0 + c1·n + c2·n², n = N/1000 rpm [Pa].
        T_acc: accessory load torque (alternator, pumps) [N·m].
        J_engine: engine + flywheel inertia [kg·m²].
        N_max: rev limiter [rad/s] (fuel off above it).
    """

    displacement: float = 2.0e-3
    manifold_volume: float = 2.0e-3
    p_amb: float = 101325.0
    T_amb: float = 298.15
    T_man: float = 298.15
    R_air: float = 287.0
    gamma: float = 1.4
    a0: float = 2.0e-6
    a1: float = 0.0
    a2: float = 1.0e-3 / (85.0 * math.pi / 180.0) ** 2
    alpha_closed: float = 0.0
    alpha_open: float = 85.0 * math.pi / 180.0
    psi_lin: float = 0.97
    eta_vol_c: tuple[float, float, float] = (0.78, 0.06, -0.007)
    eta_ig: float = 0.40
    q_hv: float = 44.0e6
    afr: float = 14.7
    p_exh: float = 104000.0
    fmep_c: tuple[float, float, float] = (0.97e5, 0.15e5, 0.03e5)
    T_acc: float = 4.0
    J_engine: float = 0.15
    N_max: float = 6500.0 * RPM

    def __post_init__(self) -> None:
        for name in ("displacement", "manifold_volume", "p_amb", "T_amb", "T_man", "R_air", "q_hv",
                     "afr", "J_engine", "N_max"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"EngineParams.{name} must be a positive finite number, got {value!r}")
        if not 1.0 < self.gamma < 2.0:
            raise ValueError(f"EngineParams.gamma must lie in (1, 2) (air: 1.4), got {self.gamma!r}")
        if not critical_ratio(self.gamma) < self.psi_lin < 1.0:
            raise ValueError(
                f"EngineParams.psi_lin must lie between the critical ratio {critical_ratio(self.gamma):.3f} "
                f"and 1 (0.97 is usual), got {self.psi_lin!r}")
        if not 0.0 < self.eta_ig < 1.0:
            raise ValueError(f"EngineParams.eta_ig is an efficiency in (0, 1), got {self.eta_ig!r}")
        if not self.alpha_open > self.alpha_closed:
            raise ValueError("EngineParams.alpha_open must exceed alpha_closed (the plate's travel) "
                             f"[rad], got {self.alpha_closed!r}..{self.alpha_open!r}")
        a_lo, a_hi = (self.a0 + self.a1 * a + self.a2 * a * a for a in (self.alpha_closed, self.alpha_open))
        slope_lo = self.a1 + 2 * self.a2 * self.alpha_closed
        slope_hi = self.a1 + 2 * self.a2 * self.alpha_open
        if not (a_lo > 0 and a_hi > a_lo and slope_lo >= 0 and slope_hi > 0):
            raise ValueError(
                "EngineParams a0, a1, a2 must give an effective area A_eff(α) > 0 that rises over the "
                f"travel [{self.alpha_closed:.3f}, {self.alpha_open:.3f}] rad; got A = {a_lo:.3g}..{a_hi:.3g} m². "
                "Use EngineParams.for_travel(...) to build them from leak and full-open areas")

    @classmethod
    def for_travel(cls, alpha_closed: float, alpha_open: float, area_leak: float = 2.0e-6,
                   area_open: float = 1.0e-3, **overrides) -> EngineParams:
        """Engine whose throttle body opens over the plate travel [alpha_closed, alpha_open] [rad].

        A_eff = area_leak + (area_open − area_leak)·x², x = (α − α_closed)/(α_open − α_closed), a
        circular plate in a bore opens roughly quadratically at small angles, so idle air
        (≈ 0.1 cm² for 2.0 L at 800 rpm) sits near 8–9° for an 85° travel: the limp-home region.
        """
        span = alpha_open - alpha_closed
        k = (area_open - area_leak) / span**2
        return cls(a0=area_leak + k * alpha_closed**2, a1=-2.0 * k * alpha_closed, a2=k,
                   alpha_closed=alpha_closed, alpha_open=alpha_open, **overrides)

    @classmethod
    def for_throttle(cls, throttle, **overrides) -> EngineParams:
        """Engine whose throttle body spans the travel θ_min..θ_max of a ThrottleParams."""
        return cls.for_travel(float(throttle.theta_min), float(throttle.theta_max), **overrides)

    def replace(self, **changes) -> EngineParams:
        return replace(self, **changes)


def critical_ratio(gamma: float) -> float:
    """Π* = (2/(γ+1))^(γ/(γ−1)): below it the throttle is choked (0.528 for air)."""
    return (2.0 / (gamma + 1.0)) ** (gamma / (gamma - 1.0))


def _psi_isentropic(Pi, gamma):
    c = 2.0 * gamma / (gamma - 1.0)
    q = Pi ** (1.0 / gamma)  # one power: Π^(2/γ) = q², Π^((γ+1)/γ) = Π·q
    return jnp.sqrt(jnp.maximum(c * (q * q - Pi * q), 0.0))


def psi(e: EngineParams, Pi):
    """Ψ(Π) of spec eq. 4, choked below Π*, linear to 0 at Π = 1 above e.psi_lin (see module doc)."""
    Pi_c = critical_ratio(e.gamma)
    lin = e.psi_lin
    psi_lin = math.sqrt(2.0 * e.gamma / (e.gamma - 1.0)
                        * (lin ** (2.0 / e.gamma) - lin ** ((e.gamma + 1.0) / e.gamma)))
    Pi_safe = jnp.clip(Pi, Pi_c, lin)
    return jnp.where(Pi > lin, psi_lin * (1.0 - Pi) / (1.0 - lin), _psi_isentropic(Pi_safe, e.gamma))


def throttle_area(e: EngineParams, alpha):
    """A_eff(α) [m²] of spec eq. 3 with α [rad] clipped to the plate's travel."""
    a = jnp.clip(alpha, e.alpha_closed, e.alpha_open)
    return e.a0 + e.a1 * a + e.a2 * a * a


def throttle_area_inverse(e: EngineParams, area):
    """The plate angle α [rad] with A_eff(α) = area (clipped to the travel): root of eq. 3."""
    lo = e.a0 + e.a1 * e.alpha_closed + e.a2 * e.alpha_closed**2
    hi = e.a0 + e.a1 * e.alpha_open + e.a2 * e.alpha_open**2
    A = jnp.clip(area, lo, hi)
    if e.a2 == 0.0:
        alpha = (A - e.a0) / e.a1
    else:
        disc = jnp.maximum(e.a1 * e.a1 - 4.0 * e.a2 * (e.a0 - A), 0.0)
        alpha = (-e.a1 + jnp.sqrt(disc)) / (2.0 * e.a2)
    return jnp.clip(alpha, e.alpha_closed, e.alpha_open)


def throttle_flow(e: EngineParams, alpha, p_man):
    """ṁ_at [kg/s] through the throttle at plate angle α [rad] and manifold pressure [Pa] (eq. 2)."""
    return e.p_amb / math.sqrt(e.R_air * e.T_amb) * throttle_area(e, alpha) * psi(e, p_man / e.p_amb)


def eta_vol(e: EngineParams, omega):
    """Volumetric efficiency at engine speed ω [rad/s]."""
    n = omega / (1000.0 * RPM)
    c0, c1, c2 = e.eta_vol_c
    return c0 + c1 * n + c2 * n * n


def cylinder_flow(e: EngineParams, omega, p_man):
    """ṁ_ac [kg/s] into the cylinders (speed-density, four stroke: ω/(4π) cycles per second)."""
    return eta_vol(e, omega) * p_man * e.displacement * jnp.maximum(omega, 0.0) / (
        4.0 * math.pi * e.R_air * e.T_man)


def torque_parts(e: EngineParams, omega, p_man):
    """(T_ig at fuel on, T_pump, T_fric incl. accessories) [N·m]; see the module doc."""
    m_cyc = eta_vol(e, omega) * p_man * e.displacement / (e.R_air * e.T_man)
    T_ig = e.eta_ig * e.q_hv * m_cyc / (e.afr * 4.0 * math.pi)
    T_pump = e.displacement * (e.p_exh - p_man) / (4.0 * math.pi)
    n = jnp.maximum(omega, 0.0) / (1000.0 * RPM)
    c0, c1, c2 = e.fmep_c
    T_fric = e.displacement * (c0 + c1 * n + c2 * n * n) / (4.0 * math.pi) + e.T_acc
    return T_ig, T_pump, T_fric


def brake_torque(e: EngineParams, omega, p_man, fuel_on):
    """Engine brake torque T_e [N·m]; fuel_on = 0 on the overrun cut and above the rev limit."""
    T_ig, T_pump, T_fric = torque_parts(e, omega, p_man)
    fuel = jnp.where(omega > e.N_max, 0.0, fuel_on)
    return T_ig * fuel - T_pump - T_fric


def max_brake_torque(e: EngineParams, omega, pressure_ratio: float = 0.95):
    """Full-load torque curve [N·m]: brake torque with p_man = pressure_ratio·p_amb."""
    return brake_torque(e, omega, pressure_ratio * e.p_amb, 1.0)


def manifold_rhs(e: EngineParams, p_man, alpha, omega):
    """dp_man/dt [Pa/s] of isothermal manifold filling."""
    return e.R_air * e.T_man / e.manifold_volume * (throttle_flow(e, alpha, p_man)
                                                    - cylinder_flow(e, omega, p_man))


def manifold_step(e: EngineParams, p_man, alpha, omega, h: float):
    """One linearly-implicit (Rosenbrock–Euler) step of length h [s] of the manifold pressure.

    p⁺ = p + h·f(p) / (1 − h·∂f/∂p).  ∂f/∂p ≤ 0 (more pressure: less throttle flow, more cylinder
    flow), so the step is stable for any h and exact at the equilibrium; with Ψ linearised near
    Π = 1 the Jacobian stays finite.
    """
    f, dfdp = jax.jvp(lambda pm: manifold_rhs(e, pm, alpha, omega), (p_man,), (jnp.ones_like(p_man),))
    p_next = p_man + h * f / (1.0 - h * jnp.minimum(dfdp, 0.0))
    return jnp.clip(p_next, 1000.0, 1.2 * e.p_amb)
