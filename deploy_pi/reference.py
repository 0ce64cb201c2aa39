"""The on-board loop's reference: where it comes from and what is refused.

The reference of a cycle is the host's (the latest REFERENCE frame, range-checked by the link:
:class:`~.link.PiLink`), else the local r(t) of the CLI's setpoint source (``--reference``,
loop.json ``reference``), else none.  A local sample outside the travel [θ_min, θ_max] (or not a
finite float) is refused: the previous accepted one stays, the refusal is counted and the
telemetry's status bit 12 is set for that cycle.  Without any reference the law holds the angle
and the monitor's tracking and stuck windows do not run.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mpc_throttle.model.params import ThrottleParams

__all__ = ["LoopReference", "reference_in_travel"]


def reference_in_travel(params: ThrottleParams, r: Any) -> bool:
    """r [rad] is a float inside the travel [θ_min, θ_max] (False for NaN, inf and non-floats)."""
    return isinstance(r, float) and params.theta_min <= r <= params.theta_max


class LoopReference:
    """The reference source of one loop.

    Args:
        params: the throttle at the start (its travel maps the host's % to rad, as in telemetry).
        local: r(t) [rad] when no host reference arrives, or None.
        link: the serial link (:class:`~.link.PiLink`), or None.
    """

    def __init__(self, params: ThrottleParams, local: Callable[[float], float] | None, link: Any):
        self.local, self.link = local, link
        span = params.theta_max - params.theta_min
        self._to_pct, self._th0 = 100.0 / span, params.theta_min
        self.local_refused = 0  # r(t) samples outside the travel
        self.refused_latest = False  # the latest reference was refused (telemetry bit 12)
        self.last: float | None = None  # the last accepted reference [rad]

    @property
    def refused(self) -> int:
        """References refused so far: host frames outside [0, 100] % plus r(t) samples outside the travel."""
        return self.local_refused + (self.link.reference_refused if self.link is not None else 0)

    def at(self, t: float, params: ThrottleParams) -> float | None:
        """r [rad] at loop time t [s]: the host's, else r(t) (a sample outside the travel of
        ``params`` is refused and counted, the previous one stays), else None."""
        link = self.link
        if link is not None and link.reference_pct is not None:
            self.refused_latest = link.reference_refused_latest
            self.last = self._th0 + link.reference_pct / self._to_pct
            return self.last
        if self.local is None:
            return None
        r = self.local(t)
        self.refused_latest = not reference_in_travel(params, r)
        if self.refused_latest:
            self.local_refused += 1
            return self.last
        self.last = r
        return r

    def first(self, params: ThrottleParams) -> float | None:
        """The local r(0) when it is acceptable (the law's first state before the first cycle), else None."""
        if self.local is None:
            return None
        r0 = self.local(0.0)
        return r0 if reference_in_travel(params, r0) else None
