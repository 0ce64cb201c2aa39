"""Named parameter sets: a new throttle, one aged 350,000 km, and hot and cold operation.

Sources and assumptions (all stated here so that a user can disagree with them precisely):

* **new** — a Bosch DV-E5-class throttle at 12 V and 20 °C, from Loh et al. (2013) as transcribed
  publicly: J ≈ 0.0021 kg·m², viscous friction 0.0088 N·m·s/rad, K_m = K_b ≈ 0.383 (N·m/A, V·s/rad,
  referred to the plate), armature R ≈ 1.5 Ω, spring rate ≈ 0.087 N·m/rad, preload ≈ 0.396 N·m,
  Coulomb friction ≈ 0.284 N·m.  With u in percent of 12 V the motor gain is
  K = K_m·(0.12 V/%)/R ≈ 0.031 N·m/%, and the electrical damping K_m·K_b/R adds to the viscous term
  (spec eq. 5): K_fv ≈ 0.0088 + 0.098 ≈ 0.107 N·m·s/rad.  The limp-home region 8°…12° (limp-home
  angle 10°, within the 5–16° of production throttles) with 0.40 N·m of opening spring torque at
  its lower edge and a stiffer 0.20 N·m/rad lower spring are our assumptions; travel 0°…85°.
* **aged_350k** — the same throttle after 350,000 km (the customer's field-test unit, spec §3.1).
  Assumed: Coulomb friction +25 % (deposits on the shaft and wear of the bearing seals), viscous
  friction ×2 (degraded grease; the electrical part of K_fv is unchanged), spring preloads and
  rates −5 % (fatigue), limp-home region shifted +0.6° (seat wear), brush/commutator wear
  lowers K by 5 %, deposits add 5 % to J.
* **hot** — under-bonnet 105 °C, winding ΔT = +85 K: copper resistance +0.39 %/K so R ×1.33 and
  both K and the back-EMF damping fall by that factor; ferrite magnets lose 0.2 %/K of flux (K_m
  ×0.83); thinner grease: viscous ×0.7 and Coulomb ×0.9.
* **cold** — −30 °C, ΔT = −50 K: R ×0.805, magnets +0.2 %/K (K_m ×1.10); stiff cold grease:
  viscous ×3 and Coulomb ×1.25.

In every preset the Coulomb friction stays below both limp-home preloads (T_c < m_lh±).  That is
the default-position requirement of an E-Gas throttle: unpowered, the springs must overcome
friction and bring the plate into the limp-home region (the safe state of the Pi loop).  A throttle
whose friction exceeds a preload sticks outside limp-home when coasting; that is a fault to detect,
which :class:`ThrottleParams` can still describe, but not a preset.
"""

from __future__ import annotations

import math

from .params import ParameterError, ThrottleParams

__all__ = ["PRESETS", "preset", "preset_names", "from_motor", "load_throttle"]

_DEG = math.pi / 180.0


def from_motor(
    *,
    J: float,
    K_m: float,
    R: float,
    V_supply: float,
    b_viscous: float,
    T_c: float,
    theta_lh_minus_deg: float,
    theta_lh_plus_deg: float,
    m_lh_minus: float,
    m_lh_plus: float,
    k_minus: float,
    k_plus: float,
    theta_min_deg: float = 0.0,
    theta_max_deg: float = 85.0,
) -> ThrottleParams:
    """Throttle parameters from motor data (K_m = K_b in SI, referred to the plate).

    K = K_m·V_supply/(100·R) [N·m/%] and K_fv = b_viscous + K_m²/R (spec eq. 5: viscous + EMF).
    """
    return ThrottleParams(
        J=J,
        K=K_m * V_supply / (100.0 * R),
        K_fv=b_viscous + K_m * K_m / R,
        T_c=T_c,
        theta_lh_minus=theta_lh_minus_deg * _DEG,
        theta_lh_plus=theta_lh_plus_deg * _DEG,
        m_lh_minus=m_lh_minus,
        m_lh_plus=m_lh_plus,
        k_minus=k_minus,
        k_plus=k_plus,
        theta_min=theta_min_deg * _DEG,
        theta_max=theta_max_deg * _DEG,
    )


_NEW = dict(
    J=0.0021,
    K_m=0.383,
    R=1.5,
    V_supply=12.0,
    b_viscous=0.0088,
    T_c=0.284,
    theta_lh_minus_deg=8.0,
    theta_lh_plus_deg=12.0,
    m_lh_minus=0.40,
    m_lh_plus=0.396,
    k_minus=0.20,
    k_plus=0.087,
)


def _variant(**scale_or_set: float) -> dict[str, float]:
    out = dict(_NEW)
    for key, value in scale_or_set.items():
        if key.endswith("_x"):
            out[key[:-2]] = out[key[:-2]] * value
        elif key.endswith("_add"):
            out[key[:-4]] = out[key[:-4]] + value
        else:
            out[key] = value
    return out


_HOT_R = 1.0 + 0.0039 * 85.0
_COLD_R = 1.0 - 0.0039 * 50.0

_SPECS: dict[str, dict[str, float]] = {
    "new": _NEW,
    "aged_350k": _variant(
        T_c_x=1.25,
        b_viscous_x=2.0,
        m_lh_minus_x=0.95,
        m_lh_plus_x=0.95,
        k_minus_x=0.95,
        k_plus_x=0.95,
        theta_lh_minus_deg_add=0.6,
        theta_lh_plus_deg_add=0.6,
        K_m_x=0.95,
        J_x=1.05,
    ),
    "hot": _variant(R_x=_HOT_R, K_m_x=1.0 - 0.002 * 85.0, b_viscous_x=0.7, T_c_x=0.9),
    "cold": _variant(R_x=_COLD_R, K_m_x=1.0 + 0.002 * 50.0, b_viscous_x=3.0, T_c_x=1.25),
}

PRESETS: dict[str, ThrottleParams] = {name: from_motor(**spec) for name, spec in _SPECS.items()}


def preset_names() -> list[str]:
    """The names :func:`preset` accepts."""
    return list(PRESETS)


def preset(name: str) -> ThrottleParams:
    """The preset called ``name`` (``new``, ``aged_350k``, ``hot``, ``cold``)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ParameterError(
            f"unknown throttle preset {name!r}; choose one of {preset_names()} or give a JSON file"
        ) from None


def load_throttle(spec: str) -> ThrottleParams:
    """A throttle given by preset name or by the path of a parameter JSON file."""
    import os

    if spec in PRESETS:
        return PRESETS[spec]
    if spec.endswith(".json") or os.path.sep in spec or os.path.exists(spec):
        return ThrottleParams.from_json(spec)
    raise ParameterError(
        f"unknown throttle {spec!r}: give a preset name ({', '.join(preset_names())}) "
        "or the path of a parameter .json file"
    )
