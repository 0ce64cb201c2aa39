"""The on-board loop's reference: where the target α_ref comes from, what is refused, how it is shaped.

The target of a cycle is the host's (the latest REFERENCE frame, range-checked by the link:
:class:`~.link.PiLink`), else the local r(t) of the CLI's setpoint source (``--reference``,
loop.json ``reference``), else none.  A local sample outside the travel [θ_min, θ_max] (or not a
finite float) is refused: the previous accepted one stays, the refusal is counted and the
telemetry's status bit 12 is set for that cycle.

**The setpoint limit** (loop.json ``setpoint_limit``, default on): the law does not get α_ref
itself but the throttle task's shaped reference, the recursion of
:mod:`mpc_throttle.control.setpoint` that the benchmarks run (``shape_step_py``, 400 °/s at the
loop period),

    r_k = r_{k−1} + clip(α_k − r_{k−1}, ±rate·T),

and the target α_k (``step(state, r, y, target=α)``: the PID's ṙ feed-forward and leads, the MPC's
preview).  The recursion starts where the law's state was built: at the plate's angle when the
law (re)starts (a plate at rest at y₀ with r₀ = y₀), so an arm never steps the reference.  It
steps every on-board cycle with a target, armed or not (it depends on time and α only, as in the
benchmarks).  Defined behaviour without a valid target:

* **refused target** (a host frame outside [0, 100] %, a local sample outside the travel, NaN):
  the last accepted target stays in force — r goes on toward it at the limit and holds it, as the
  unshaped loop kept the previous reference;
* **no target yet** (no host frame, no local source): no reference: the law holds the angle
  (r = θ, no target), the tracking and stuck windows do not run, and the recursion follows θ on
  good samples, so a target arriving later is approached from where the plate is.

``setpoint_limit`` off: the reference is α as it comes and the law gets no target (the loop before
the shaping; a host that shapes its own reference may want it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S, shape_step_py
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.timing import CONTROL_PERIOD_S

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
        period_s: the loop period [s]; limit: shape α with the setpoint limit (False: r = α, no target).
    """

    def __init__(self, params: ThrottleParams, local: Callable[[float], float] | None, link: Any,
                 period_s: float = CONTROL_PERIOD_S, limit: bool = True):
        self.local, self.link = local, link
        #: the setpoint limit per period [rad] (None: no shaping)
        self.max_step = math.radians(DEFAULT_REF_RATE_DEG_S) * period_s if limit else None
        self.r: float | None = None  # the shaped reference of the last cycle [rad] (the recursion's state)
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

    def restart(self, r0: float) -> None:
        """The law's state was (re)built with reference r0 [rad]: the recursion continues from it."""
        self.r = r0

    def shape(self, alpha: float | None, y: float, good: bool) -> tuple[float | None, float | None]:
        """(r, target) for the law from this cycle's target α [rad] (None: none) and angle y [rad]:
        the shaped reference and α (None without the setpoint limit)."""
        if alpha is None:
            if good:
                self.r = y
            return None, None
        if self.max_step is None:
            return alpha, None
        self.r = shape_step_py(alpha if self.r is None else self.r, alpha, self.max_step)
        return self.r, alpha
