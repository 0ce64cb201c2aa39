"""Static nonlinear compensation of the throttle: spring/limp-home feed-forward and eq. 11 friction.

A feedback law sees a much simpler plant once the two static nonlinearities of the model
(spec eq. 5–7) are cancelled from the current parameters (Thomasson & Eriksson, "Model-based
throttle control using static compensators and pole placement", Oil & Gas Sci. Tech. 66(4), 2011;
the spec's reference [1]):

    u = u_fb + u_s + u_f,     u_s = T_s(θ*)/K,     u_f = T̃_f(e_θ)/K                       [%]

* **Spring / limp-home feed-forward** u_s: the torque of the return spring (spec eq. 6) at an
  angle θ* — the reference (pure feed-forward) or the measurement (exact cancellation, so that
  the plant seen by u_fb is the linear J·θ'' + K_fv·θ' = K·u_fb of the pole-placement design).
* **Friction compensation with dead zone** u_f (spec eq. 11, Figure 12):

      T̃_f = 0                                        |e_θ| ≤ θ_d
      T̃_f = k_if·T_c·(|e_θ| − θ_d)/θ_r·sgn(e_θ)      θ_d < |e_θ| ≤ θ_d + θ_r
      T̃_f = k_if·T_c·sgn(e_θ)                        |e_θ| > θ_d + θ_r

  (the spec prints "θ − θ_d" in the middle branch; the figure and [1] make it |e_θ| − θ_d, and the
  sign of e_θ also belongs to the last branch).  The dead zone θ_d stops the compensator from
  hunting around the reference; the ramp θ_r makes it continuous in e_θ, so it never bumps u;
  k_if slightly above 1 makes sure the Coulomb friction is overcome.

Every function takes an array namespace ``xp``: ``jax.numpy`` inside ``jit``/``lax.scan``/``vmap``,
``numpy`` for analysis, or :data:`PY` — plain Python floats — for the Pi loop, where one control
period must cost tens of microseconds and NumPy's per-call overhead on scalars would dominate.
The laws of this package (PID, STR, MRAC, and MPC's compensation) share these functions, so the
JAX closed loop and the Pi loop run the same code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..model.params import ThrottleParams
from ..model.spring import spring_torque

__all__ = [
    "PY",
    "CompensationError",
    "FrictionCompensation",
    "Compensation",
    "feedforward",
    "friction_compensation",
    "compensation",
]


class CompensationError(ValueError):
    """Compensation settings that cannot work (the message says which value and how to fix it)."""


class _PyMath:
    """The few array-namespace functions the laws use, on plain Python floats (the Pi's ``xp``).

    ``where`` evaluates both branches like ``jnp.where`` (the laws never rely on short-circuiting).
    """

    pi = math.pi

    @staticmethod
    def where(cond: Any, a: Any, b: Any) -> Any:
        return a if cond else b

    @staticmethod
    def abs(x: float) -> float:
        return -x if x < 0.0 else x

    @staticmethod
    def sign(x: float) -> float:
        return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)

    @staticmethod
    def clip(x: float, lo: float, hi: float) -> float:
        return lo if x < lo else (hi if x > hi else x)

    @staticmethod
    def minimum(a: float, b: float) -> float:
        return a if a < b else b

    @staticmethod
    def maximum(a: float, b: float) -> float:
        return a if a > b else b

    @staticmethod
    def logical_and(a: Any, b: Any) -> bool:
        return bool(a) and bool(b)

    @staticmethod
    def logical_or(a: Any, b: Any) -> bool:
        return bool(a) or bool(b)

    @staticmethod
    def logical_not(a: Any) -> bool:
        return not a

    sqrt = staticmethod(math.sqrt)
    exp = staticmethod(math.exp)
    cos = staticmethod(math.cos)
    cosh = staticmethod(math.cosh)

    @staticmethod
    def asarray(x: Any, dtype: Any = None) -> float:
        return float(x)


#: Plain-Python array namespace for the Pi loop (floats in, floats out).
PY = _PyMath()

_DEG = math.pi / 180.0


@dataclass(frozen=True)
class FrictionCompensation:
    """Settings of the spec eq. 11 friction compensator.

    Attributes:
        k_if: over-compensation factor, slightly above 1 (dimensionless; spec §5.2).
        theta_d: dead zone half-width θ_d [rad]: no compensation while |e_θ| ≤ θ_d.  The default
            0.03° is well inside the ±0.1° settle band of the step suite.
        theta_r: width θ_r [rad] of the ramp from 0 to the full k_if·T_c (continuity in e_θ).
        enabled: False turns the compensator off (u_f = 0).
    """

    k_if: float = 1.05
    theta_d: float = 0.03 * _DEG
    theta_r: float = 0.15 * _DEG
    enabled: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.k_if) and 0.0 <= self.k_if <= 2.0):
            raise CompensationError(
                f"k_if must be a factor in [0, 2] (slightly above 1 per spec §5.2), got {self.k_if!r}"
            )
        if not (math.isfinite(self.theta_d) and self.theta_d >= 0.0):
            raise CompensationError(f"theta_d must be ≥ 0 rad, got {self.theta_d!r}")
        if not (math.isfinite(self.theta_r) and self.theta_r > 0.0):
            raise CompensationError(
                f"theta_r must be > 0 rad (the ramp keeps u continuous), got {self.theta_r!r}"
            )
        if self.theta_d + self.theta_r > 5.0 * _DEG:
            raise CompensationError(
                f"theta_d + theta_r = {math.degrees(self.theta_d + self.theta_r):.3g}° is more than 5°: "
                "angles are in radians (use math.radians)"
            )


@dataclass(frozen=True)
class Compensation:
    """Which static compensation a law adds to its feedback (all terms in % duty).

    Attributes:
        spring: add the spring/limp-home feed-forward T_s(θ*)/K.
        spring_at: ``"measurement"`` (θ* = y, exact cancellation: the feedback sees the linear
            plant of the tuning rule) or ``"reference"`` (θ* = r, pure feed-forward, no feedback
            through the steep limp-home slope).
        friction: the eq. 11 friction compensator settings.
    """

    spring: bool = True
    spring_at: str = "measurement"
    friction: FrictionCompensation = FrictionCompensation()

    def __post_init__(self) -> None:
        if self.spring_at not in ("measurement", "reference"):
            raise CompensationError(
                f"spring_at must be 'measurement' or 'reference', got {self.spring_at!r}"
            )
        if not isinstance(self.friction, FrictionCompensation):
            raise CompensationError(
                f"friction must be a FrictionCompensation, got {type(self.friction).__name__}"
            )


def feedforward(p: ThrottleParams, theta_ref: Any, xp: Any = PY) -> Any:
    """Spring/limp-home feed-forward T_s(θ)/K [%] at the angle θ [rad] (spec eq. 6)."""
    return spring_torque(p, theta_ref, xp) / p.K


def friction_compensation(
    p: ThrottleParams, e: Any, settings: FrictionCompensation = FrictionCompensation(), xp: Any = PY
) -> Any:
    """Friction compensation T̃_f/K [%] of spec eq. 11 for the angle error e = r − y [rad]."""
    if not settings.enabled:
        return 0.0 * e
    ae = xp.abs(e)
    level = xp.clip((ae - settings.theta_d) / settings.theta_r, 0.0, 1.0)
    return settings.k_if * p.T_c / p.K * level * xp.sign(e)


def compensation(
    p: ThrottleParams, r: Any, y: Any, settings: Compensation = Compensation(), xp: Any = PY
) -> Any:
    """u_s + u_f [%]: the whole static compensation for reference r and measurement y [rad]."""
    u = friction_compensation(p, r - y, settings.friction, xp)
    if settings.spring:
        u = u + feedforward(p, y if settings.spring_at == "measurement" else r, xp)
    return u
