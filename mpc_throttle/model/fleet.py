"""A seeded fleet of plausible throttles: unit-to-unit spread, aging up to 350,000 km, temperature.

Every member is one Bosch DV-E5-class throttle (the ``new`` preset, :mod:`.presets`) moved by three
independent causes, each with its distribution and its source written beside it below:

1. **Production spread** (unit to unit) — a median-one log-normal factor per physical quantity,
   ``factor = exp(σ·z)``, z ~ N(0, 1), so every scaled quantity stays positive and its logarithm
   has mean 0 and standard deviation σ.  Angles spread additively, θ = θ_nominal + σ_θ·z.
2. **Aging** — odometer s ~ Uniform(0, s_max) km, s_max = 350,000 km (the customer's field-test
   unit, spec §3.1).  The aged_350k preset's assumptions are reached at s_max and interpolated
   linearly in between (fraction a = s/350,000): relative changes ×(1 + a·Δ), angles + a·Δθ.
3. **Temperature** of the throttle body / motor winding, T ~ Uniform(T_lo, T_hi) °C, relative to
   the 20 °C of the ``new`` preset (ΔT = T − 20 K).  Copper resistance +0.39 %/K, ferrite magnet
   flux −0.2 %/K (both as in the hot and cold presets), grease viscosity and Coulomb friction
   log-linear in ΔT through the presets' end points (×3 / ×1.25 at −50 K, ×0.7 / ×0.9 at +85 K).

The motor quantities are drawn as motor data and combined as :func:`.presets.from_motor` does:
K = K_m·V/(100·R) [N·m/%], K_fv = b_viscous + K_m²/R [N·m·s/rad] (spec eq. 5), so a hot winding
lowers both K and the electrical damping, exactly as in the ``hot`` preset.  With no spread, the
map reproduces the presets: (0 km, 20 °C) → ``new``, (350,000 km, 20 °C) → ``aged_350k``,
(0 km, 105 °C) → ``hot``, (0 km, −30 °C) → ``cold`` (a test checks all four).

**Physical constraints** (a drawn unit that breaks one is rejected and drawn again from the same
member's random stream; the rejected draws are counted in :attr:`Fleet.rejected`.  With the
default spec about 29 % of draws are rejected, nearly all by the friction rule: an old unit in the
cold (aging ×1.25 and cold grease ×1.25 on T_c) sticks.  The accepted fleet is therefore warmer
and younger than the draw, mean ≈ 47 °C and ≈ 153,000 km against 37.5 °C and 175,000 km, measured
over 2,000 members):

* **Unpowered return to limp-home:** T_c ≤ (1 − margin)·min(m_lh−, m_lh+).  Coasting, the spring
  torque outside the band is at least m_lh± (spec eq. 6) and must beat the breakaway friction
  (spec eq. 7), or the plate sticks outside limp-home (the E-Gas default-position requirement; a
  unit that fails it is a diagnosed fault, not a member of a driving fleet).  The margin (default
  5 %) covers the friction's rise within one drive that the drawn temperature does not; the
  aged_350k preset sits 5.6 % inside it.
* **Limp-home band inside the travel at published angles:** θ_min < θ_lh− < θ_lh+ < θ_max and
  [θ_lh−, θ_lh+] within [5°, 16°] from the closed stop, the limp-home positions of production
  throttles (DESIGN.md's reference figures; Deur et al., "An electronic throttle control strategy
  including compensation of friction and limp-home effects", IEEE Trans. Ind. Appl. 40(3), 2004,
  and Pavković et al., "Adaptive control of automotive electronic throttle", Control Eng. Practice
  14, 2006, model the DV-E5's limp-home as a spring kink a few degrees above the closed stop and
  estimate it on-line because it moves from unit to unit and with wear), and a band at least
  ``min_band_deg`` wide (the edges must be distinct kinks).
* **Positive J, K, K_fv and springs:** by construction (log-normal factors of positive nominal
  values) and checked again.

Pure NumPy: no JAX and nothing from ``benchmarks`` is imported here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from .params import ParameterError, ThrottleParams
from .presets import from_motor

__all__ = ["FleetSpec", "Fleet", "UnitDraw", "draw_units", "build_unit", "constraint_violations",
           "sample_fleet", "AGED_KM"]

#: The odometer reading of the aged_350k preset [km].
AGED_KM = 350_000.0

_T_REF_C = 20.0  # temperature of the ``new`` preset [°C]

# ---------------------------------------------------------------------------- nominal (``new``)
# Loh et al. (2013) as transcribed publicly (DESIGN.md reference figures), via presets._NEW.
_NOMINAL = dict(
    J=0.0021,  # kg·m²
    K_m=0.383,  # N·m/A = V·s/rad
    R=1.5,  # Ω
    V_supply=12.0,  # V
    b_viscous=0.0088,  # N·m·s/rad
    T_c=0.284,  # N·m
    m_lh_minus=0.40,  # N·m (ours, presets.py)
    m_lh_plus=0.396,  # N·m (preload, Loh et al.)
    k_minus=0.20,  # N·m/rad (ours, presets.py)
    k_plus=0.087,  # N·m/rad (Loh et al.)
)
_NOMINAL_LH_CENTRE_DEG = 10.0  # limp-home angle of ``new`` (presets.py)
_NOMINAL_LH_WIDTH_DEG = 4.0  # band 8°…12° of ``new`` (presets.py)

# ---------------------------------------------------------------------------- aging at 350,000 km
# The aged_350k preset's stated assumptions (presets.py), relative change at AGED_KM.
_AGING = dict(
    T_c=0.25,  # deposits on the shaft, wear of the bearing seals
    b_viscous=1.0,  # degraded grease: viscous ×2 (the electrical part of K_fv unchanged)
    m_lh_minus=-0.05, m_lh_plus=-0.05, k_minus=-0.05, k_plus=-0.05,  # spring fatigue
    K_m=-0.05,  # brush/commutator wear
    J=0.05,  # deposits on the plate
)
_AGING_LH_SHIFT_DEG = 0.6  # seat wear shifts the band up (presets.py)

# ---------------------------------------------------------------------------- temperature
_R_PER_K = 0.0039  # copper, 1/K (presets.py hot/cold)
_FLUX_PER_K = -0.002  # ferrite magnets, 1/K (presets.py hot/cold)
# grease: factor at (ΔT = −50 K, ΔT = +85 K), log-linear through 1 at ΔT = 0 (presets.py cold/hot)
_VISCOUS_COLD_HOT = (3.0, 0.7)
_COULOMB_COLD_HOT = (1.25, 0.9)
_DT_COLD, _DT_HOT = -50.0, 85.0


@dataclass(frozen=True)
class FleetSpec:
    """The fleet's distributions and constraints (σ are log-normal shape factors unless in degrees).

    Production-spread σ (our assumptions where no source gives a tolerance; chosen so that a ±2σ
    unit stays a plausible throttle of the same type):

    Attributes:
        sigma_J: inertia, 0.05 (plate and gear machining).
        sigma_K_m: motor torque constant, 0.03 (magnet grade and air gap).
        sigma_R: armature resistance, 0.03 (winding tolerance).
        sigma_b_viscous: mechanical viscous friction, 0.15 (grease fill).
        sigma_T_c: Coulomb friction, 0.10 (gear and bearing fit).
        sigma_m_lh: each limp-home spring torque m_lh±, independently, 0.08 (spring preload).
        sigma_k: each spring rate k±, independently, 0.08 (spring wire and coil count).
        sigma_lh_centre_deg: limp-home angle, 0.5° (default-position stop tolerance).
        sigma_lh_width_log: band width, 0.10 (the two stops' tolerances).
        km_max: odometer range is Uniform(0, km_max) [km]; 350,000 km by default.
        temperature_c: (low, high) of the Uniform temperature [°C]; default (−30, 105), the
            cold and hot presets' range.
        friction_margin: the fraction by which T_c stays below min(m_lh±), 0.05.
        lh_range_deg: published limp-home range [°] from the closed stop, (5, 16).
        min_band_deg: narrowest band accepted [°], 1.0.
        max_draws: draws per member before giving up (a spec whose constraints reject almost
            every unit is an error, not a slow loop).
    """

    sigma_J: float = 0.05
    sigma_K_m: float = 0.03
    sigma_R: float = 0.03
    sigma_b_viscous: float = 0.15
    sigma_T_c: float = 0.10
    sigma_m_lh: float = 0.08
    sigma_k: float = 0.08
    sigma_lh_centre_deg: float = 0.5
    sigma_lh_width_log: float = 0.10
    km_max: float = AGED_KM
    temperature_c: tuple[float, float] = (-30.0, 105.0)
    friction_margin: float = 0.05
    lh_range_deg: tuple[float, float] = (5.0, 16.0)
    min_band_deg: float = 1.0
    max_draws: int = 1000

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name.startswith("sigma_") and not (isinstance(v, (int, float)) and 0 <= v < 1):
                raise ParameterError(f"FleetSpec.{f.name} must be a number in [0, 1), got {v!r}")
        if not 0 <= self.km_max <= 1e6:
            raise ParameterError(f"FleetSpec.km_max must be in [0, 1e6] km, got {self.km_max!r}")
        lo, hi = self.temperature_c
        if not -60 <= lo <= hi <= 160:
            raise ParameterError(f"FleetSpec.temperature_c must be (low, high) in [−60, 160] °C "
                                 f"with low ≤ high, got {self.temperature_c!r}")
        if not 0 <= self.friction_margin < 1:
            raise ParameterError(f"FleetSpec.friction_margin must be in [0, 1), got {self.friction_margin!r}")
        a, b = self.lh_range_deg
        if not 0 < a < b < 85:
            raise ParameterError(f"FleetSpec.lh_range_deg must be (low, high) inside the travel, "
                                 f"got {self.lh_range_deg!r}")
        if not (isinstance(self.max_draws, int) and self.max_draws >= 1):
            raise ParameterError(f"FleetSpec.max_draws must be a positive int, got {self.max_draws!r}")


class UnitDraw(NamedTuple):
    """The latent draw of one unit: standard-normal scores, odometer [km], temperature [°C]."""

    z: dict[str, float]
    km: float
    temperature_c: float


_Z_NAMES = ("J", "K_m", "R", "b_viscous", "T_c", "m_lh_minus", "m_lh_plus", "k_minus", "k_plus",
            "lh_centre", "lh_width")


def _sigma(spec: FleetSpec, name: str) -> float:
    return {"J": spec.sigma_J, "K_m": spec.sigma_K_m, "R": spec.sigma_R,
            "b_viscous": spec.sigma_b_viscous, "T_c": spec.sigma_T_c,
            "m_lh_minus": spec.sigma_m_lh, "m_lh_plus": spec.sigma_m_lh,
            "k_minus": spec.sigma_k, "k_plus": spec.sigma_k}[name]


def _draw_one(rng: np.random.Generator, spec: FleetSpec) -> UnitDraw:
    z = rng.standard_normal(len(_Z_NAMES))
    km = float(rng.uniform(0.0, spec.km_max))
    lo, hi = spec.temperature_c
    t = float(rng.uniform(lo, hi))
    return UnitDraw(dict(zip(_Z_NAMES, (float(v) for v in z))), km, t)


def _log_linear(dt: float, cold_hot: tuple[float, float]) -> float:
    """A factor 1 at ΔT = 0 that is log-linear in ΔT through the cold and hot presets' values."""
    cold, hot = cold_hot
    slope = math.log(cold) / _DT_COLD if dt < 0 else math.log(hot) / _DT_HOT
    return math.exp(slope * dt)


def build_unit(draw: UnitDraw, spec: FleetSpec = FleetSpec()) -> ThrottleParams:
    """The throttle of one latent draw: spread × aging × temperature, as documented above."""
    z = draw.z
    a = draw.km / AGED_KM
    dt = draw.temperature_c - _T_REF_C
    q = {}
    for name, nominal in _NOMINAL.items():
        value = nominal
        if name in _AGING:
            value *= 1.0 + a * _AGING[name]
        if name != "V_supply":
            value *= math.exp(_sigma(spec, name) * z[name])
        q[name] = value
    q["R"] *= 1.0 + _R_PER_K * dt
    q["K_m"] *= 1.0 + _FLUX_PER_K * dt
    q["b_viscous"] *= _log_linear(dt, _VISCOUS_COLD_HOT)
    q["T_c"] *= _log_linear(dt, _COULOMB_COLD_HOT)
    centre = (_NOMINAL_LH_CENTRE_DEG + spec.sigma_lh_centre_deg * z["lh_centre"]
              + a * _AGING_LH_SHIFT_DEG)
    width = _NOMINAL_LH_WIDTH_DEG * math.exp(spec.sigma_lh_width_log * z["lh_width"])
    return from_motor(theta_lh_minus_deg=centre - 0.5 * width, theta_lh_plus_deg=centre + 0.5 * width,
                      **q)


def constraint_violations(p: ThrottleParams, spec: FleetSpec = FleetSpec()) -> list[str]:
    """The physical constraints (module docstring) that the single throttle ``p`` breaks; [] if none."""
    out = []
    deg = math.degrees
    for name in ("J", "K", "K_fv", "m_lh_minus", "m_lh_plus", "k_minus", "k_plus"):
        if not getattr(p, name) > 0:
            out.append(f"{name} = {getattr(p, name)!r} is not positive")
    limit = (1.0 - spec.friction_margin) * min(p.m_lh_minus, p.m_lh_plus)
    if not p.T_c <= limit:
        out.append(f"T_c = {p.T_c:.4g} N·m exceeds (1 − {spec.friction_margin})·min(m_lh±) = "
                   f"{limit:.4g} N·m: the unpowered plate would stick outside limp-home")
    lo, hi = spec.lh_range_deg
    lhm, lhp = deg(p.theta_lh_minus - p.theta_min), deg(p.theta_lh_plus - p.theta_min)
    if not (lo <= lhm < lhp <= hi and p.theta_lh_plus < p.theta_max):
        out.append(f"limp-home band [{lhm:.3g}°, {lhp:.3g}°] is not inside the published [{lo}°, {hi}°]")
    if not lhp - lhm >= spec.min_band_deg:
        out.append(f"limp-home band {lhp - lhm:.3g}° is narrower than {spec.min_band_deg}°")
    return out


def draw_units(n: int, seed: int, spec: FleetSpec = FleetSpec()) -> list[UnitDraw]:
    """The first latent draw of each of ``n`` members, before any constraint (for checking moments)."""
    return [_draw_one(np.random.default_rng(ss), spec) for ss in _member_seeds(n, seed)]


def _member_seeds(n: int, seed: int) -> list[np.random.SeedSequence]:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ParameterError(f"the fleet size n must be a positive integer, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParameterError(f"the fleet seed must be a non-negative integer, got {seed!r}")
    return np.random.SeedSequence(int(seed)).spawn(int(n))


@dataclass(frozen=True)
class Fleet:
    """A drawn fleet.

    Attributes:
        members: one :class:`ThrottleParams` of scalars per throttle.
        stacked: the same as one batch (:meth:`ThrottleParams.stack`), for ``vmap`` with in_axes=0.
        km: odometer of each member [km].  temperature_c: its temperature [°C].
        rejected: draws rejected by the constraints, per member.
        seed, spec: what drew it.
    """

    members: list[ThrottleParams]
    stacked: ThrottleParams
    km: np.ndarray
    temperature_c: np.ndarray
    rejected: np.ndarray
    seed: int
    spec: FleetSpec

    def __len__(self) -> int:
        return len(self.members)


def sample_fleet(n: int, seed: int, spec: FleetSpec = FleetSpec()) -> Fleet:
    """``n`` plausible throttles, reproducible from ``seed``.

    Member i has its own random stream (``SeedSequence(seed).spawn(n)[i]``), so the first members
    of a larger fleet with the same seed are the same throttles.  A draw that breaks a constraint
    is drawn again from the member's stream (rejection sampling), so accepted members follow the
    documented distributions conditioned on the constraints.
    """
    if not isinstance(spec, FleetSpec):
        raise ParameterError(f"spec must be a FleetSpec, got {type(spec).__name__}")
    members, km, temp, rejected = [], [], [], []
    for i, ss in enumerate(_member_seeds(n, seed)):
        rng = np.random.default_rng(ss)
        for attempt in range(spec.max_draws):  # noqa: B007 (the count is reported)
            draw = _draw_one(rng, spec)
            p = build_unit(draw, spec)
            if not constraint_violations(p, spec):
                break
        else:
            raise ParameterError(
                f"fleet member {i} (seed {seed}): no draw out of {spec.max_draws} met the physical "
                f"constraints (last: {constraint_violations(p, spec)}); widen the spec's ranges or "
                "lower its spreads"
            )
        members.append(p)
        km.append(draw.km)
        temp.append(draw.temperature_c)
        rejected.append(attempt)
    return Fleet(members=members, stacked=ThrottleParams.stack(members), km=np.array(km),
                 temperature_c=np.array(temp), rejected=np.array(rejected), seed=int(seed), spec=spec)
