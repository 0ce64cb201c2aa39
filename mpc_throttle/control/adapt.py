"""Rate-limited parameter feeding: a jump in the estimate is not a jump in u.

An online estimator (identification/) produces a new :class:`ThrottleParams` whenever it likes;
a controller whose law uses the parameters (compensation, tuning) should not see that as a step.
The spec asks for exactly this (§6: "the controller parameters should be adapted gradually").

:class:`RateLimited` wraps any law of this package and is itself a law:

    state = RateLimited(law).init(params, y0, r0)
    state = wrapped.set_params(state, estimate)      # only sets the *target*
    state, u = wrapped.step(state, r, y)             # parameters in use move toward the target

Each period every parameter moves toward its target by at most

    Δ_max = rate·dt·max(|current|, |target|)          (relative rate [1/s]) for gains and torques,
    Δ_max = angle_rate·dt                              [rad/s] for the angles,

and the inner law takes the moved parameters through its own bumpless ``set_params``.  A jump of
the estimate therefore reaches u as a ramp of at most rate·dt relative change per period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

from ..model.params import FIELD_UNITS, ThrottleParams
from .compensation import PY

__all__ = ["RateLimited", "RateLimitedState", "AdaptError", "approach"]

_NAMES = tuple(f.name for f in fields(ThrottleParams))
_ANGLE = tuple(FIELD_UNITS[n][0] == "rad" for n in _NAMES)


class AdaptError(ValueError):
    """Rate-limiter settings that cannot work."""


class RateLimitedState(NamedTuple):
    """inner: the wrapped law's state; target: the latest estimate; current: parameters in use."""

    inner: Any
    target: ThrottleParams
    current: ThrottleParams


def _raw(values: list[Any]) -> ThrottleParams:
    """A ThrottleParams without re-validation (the values lie between two validated sets)."""
    obj = object.__new__(ThrottleParams)
    for n, v in zip(_NAMES, values):
        object.__setattr__(obj, n, v)
    return obj


def approach(current: ThrottleParams, target: ThrottleParams, dt: float, rate: float,
             angle_rate: float, xp: Any = PY) -> ThrottleParams:
    """One rate-limited move of every parameter from ``current`` toward ``target``."""
    out = []
    for n, is_angle in zip(_NAMES, _ANGLE):
        c, t = getattr(current, n), getattr(target, n)
        lim = angle_rate * dt if is_angle else rate * dt * xp.maximum(xp.abs(c), xp.abs(t))
        out.append(c + xp.clip(t - c, -lim, lim))
    return _raw(out)


@dataclass(frozen=True)
class RateLimited:
    """A law whose parameters follow a target at a limited rate.

    Attributes:
        law: the wrapped law (PID, STR, MRAC, …) with ``dt``, ``step``/``set_params`` taking ``xp``.
        rate: largest relative change per second of a non-angle parameter [1/s] (0.5: a 10 %
            jump of the estimate is spread over 0.2 s, 100 periods at 500 Hz).
        angle_rate: largest change per second of an angle parameter [rad/s].
        name: label (default the wrapped law's name plus ``+rl``).
    """

    law: Any
    rate: float = 0.5
    angle_rate: float = math.radians(2.0)
    name: str = ""

    def __post_init__(self) -> None:
        for attr in ("step", "init", "set_params"):
            if not callable(getattr(self.law, attr, None)):
                raise AdaptError(f"law must be a controller law with {attr}(), got {type(self.law).__name__}")
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise AdaptError(f"rate must be > 0 per second, got {self.rate!r}")
        if not (math.isfinite(self.angle_rate) and self.angle_rate > 0):
            raise AdaptError(f"angle_rate must be > 0 rad/s, got {self.angle_rate!r}")
        if not self.name:
            object.__setattr__(self, "name", f"{self.law.name}+rl")

    def init(self, params: ThrottleParams, y0: Any, r0: Any, xp: Any = None) -> RateLimitedState:
        inner = self.law.init(params, y0, r0) if xp is None else self.law.init(params, y0, r0, xp=xp)
        return RateLimitedState(inner, params, params)

    def init_py(self, params: ThrottleParams, y0: float, r0: float) -> RateLimitedState:
        return self.init(params, y0, r0, xp=PY)

    def step(self, state: RateLimitedState, r: Any, y: Any, xp: Any = None) -> tuple[RateLimitedState, Any]:
        inner, current = state.inner, state.current
        if xp is PY and current == state.target:
            pass  # nothing to move (the Pi's fast path)
        else:
            ns = _jnp() if xp is None else xp
            current = approach(current, state.target, self.law.dt, self.rate, self.angle_rate, ns)
            inner = self.law.set_params(inner, current, xp=ns)
        inner, u = self.law.step(inner, r, y, xp=_jnp() if xp is None else xp)
        return RateLimitedState(inner, state.target, current), u

    def step_py(self, state: RateLimitedState, r: float, y: float) -> tuple[RateLimitedState, float]:
        return self.step(state, r, y, xp=PY)

    def set_params(self, state: RateLimitedState, params: ThrottleParams, xp: Any = None) -> RateLimitedState:
        """Set the target only; the parameters in use follow it at the limited rate."""
        return state._replace(target=params)

    def set_params_py(self, state: RateLimitedState, params: ThrottleParams) -> RateLimitedState:
        return self.set_params(state, params)


def _jnp() -> Any:
    from .._jax import jnp

    return jnp
