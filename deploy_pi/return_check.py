"""The limp-home return check: the springs must bring the unpowered plate back into limp-home.

Coast is the safe state of the loop (docs/pi.md): when anything goes wrong the bridge lets go and
the return springs carry the plate into the limp-home region [θ_lh−, θ_lh+].  That only works
while the friction is below both spring preloads (T_c < m_lh±, presets.py); a throttle whose
friction has grown past a preload sticks outside limp-home when coasted, and nothing else the
monitor checks would notice.  Production throttle systems therefore run a return-spring check at
power-up; this is ours (spec §3.1: the customer's unit is a worn one):

1. hold the plate ``offset`` above the region (θ_lh+ + 6°) with the PID, then coast;
2. the plate must be inside the region, widened by ``tolerance``, within ``return_time_s`` and
   stay there to the end of the observation;
3. the same from ``offset`` below the region (θ_lh− − 6°, or just above the closed stop).

Why these numbers (physics, not a fit):

* ``return_time_s`` = 1 s: FMVSS 124 (US accelerator control systems) requires the throttle to
  return to idle within 1 s of release for vehicles up to 4536 kg; the limp-home position is this
  throttle's idle-without-power, so its return gets the same limit.
* ``tolerance`` = 0.6°: the angle error of the calibrated sensor pair (≤ 0.3°, the calibration
  budget of :class:`~.safety.SafetySettings`) plus the identification error of the region's edges
  from the calibration sweep (≤ 0.3°, tests/test_pi_calibrate.py).
* ``offset`` = 6°: outside the region by more than its width, so the plate has to travel on the
  preload alone.  Coasted from there, the plate closes with dθ/dt = −(m_lh± − T_c + k±·x)/K_fv
  (x the distance to the edge), so it reaches the widened edge after
  τ·ln((offset + a)/(tolerance + a)), τ = K_fv/k±, a = (m_lh± − T_c)/k±.  For every preset and the
  plausible spread of throttles this is ≤ 0.7 s; at T_c = m_lh± (a = 0) it is τ·ln(offset/tol) =
  1.2…2.8 s, and for T_c > m_lh± the plate stops outside the region: both fail.

A failed check is the RETURN fault (:class:`~.safety.Fault`): ``deploy-pi calibrate`` refuses to
write ``params.json``, and the loop (``return_check`` in loop.json) does not arm.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.sensors import Calibration
from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["ReturnCheckSettings", "ReturnCheckResult", "return_check"]

_DEG = math.pi / 180.0


@dataclass(frozen=True)
class ReturnCheckSettings:
    """Attributes (angles in rad, times in s):
        offset_rad: start this far outside the limp-home region.
        tolerance_rad: the region is widened by this on both sides.
        return_time_s: the plate must be back inside within this time of the coast.
        observe_s: how long the plate is watched after the coast (≥ return_time_s).
        hold_s: time the PID holds the start angle before the coast.
        stop_margin_rad: a start below the region stays this far above the closed stop.
    """

    offset_rad: float = 6.0 * _DEG
    tolerance_rad: float = 0.6 * _DEG
    return_time_s: float = 1.0
    observe_s: float = 1.5
    hold_s: float = 0.6
    stop_margin_rad: float = 0.5 * _DEG

    def __post_init__(self) -> None:
        for name in ("offset_rad", "tolerance_rad", "return_time_s", "observe_s", "hold_s", "stop_margin_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ReturnCheckSettings.{name} must be a finite number > 0, got {v!r}")
        if self.observe_s < self.return_time_s:
            raise ValueError(f"observe_s ({self.observe_s} s) must be ≥ return_time_s ({self.return_time_s} s)")


@dataclass(frozen=True)
class ReturnCheckResult:
    """Outcome of both coasts: ``passed``, a one-line ``detail``, and per side (``above``,
    ``below``) the start angle, the return time (None: never inside) and the final angle [rad]."""

    passed: bool
    detail: str
    sides: dict[str, dict[str, Any]] = field(default_factory=dict)


def return_check(io: Any, calibration: Calibration, params: ThrottleParams,
                 settings: ReturnCheckSettings = ReturnCheckSettings(), period_s: float = CONTROL_PERIOD_S,
                 clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> ReturnCheckResult:
    """Run the check on started hardware (``io`` as :class:`~.loop.PiIO`); the plate ends coasted."""
    from mpc_throttle import PID

    s = settings
    lo = float(params.theta_lh_minus) - s.tolerance_rad
    hi = float(params.theta_lh_plus) + s.tolerance_rad
    starts = {"above": float(params.theta_lh_plus) + s.offset_rad,
              "below": max(float(params.theta_lh_minus) - s.offset_rad, float(params.theta_min) + s.stop_margin_rad)}
    pid = PID()
    sides: dict[str, dict[str, Any]] = {}
    failures = []
    try:
        for side, start in starts.items():
            theta = _hold_at(io, calibration, params, pid, start, s.hold_s, period_s, clock, sleep)
            io.coast()
            trace = _watch(io, calibration, s.observe_s, period_s, clock, sleep)
            arrived = None
            for t, th in trace:  # the first time after which the plate stays inside
                if lo <= th <= hi:
                    if arrived is None:
                        arrived = t
                else:
                    arrived = None
            final = trace[-1][1] if trace else math.nan
            sides[side] = {"start_deg": round(math.degrees(theta), 3), "final_deg": round(math.degrees(final), 3),
                           "return_time_s": None if arrived is None else round(arrived, 4)}
            if arrived is None or arrived > s.return_time_s:
                when = "never got back" if arrived is None else f"took {arrived:.2f} s"
                failures.append(f"coasted from {math.degrees(theta):.1f}° ({side} limp-home) the plate {when} "
                                f"into [{math.degrees(lo):.1f}°, {math.degrees(hi):.1f}°] (limit "
                                f"{s.return_time_s:g} s; it ended at {math.degrees(final):.1f}°)")
    finally:
        io.coast()
    if failures:
        return ReturnCheckResult(False, "limp-home return check failed: " + "; ".join(failures)
                                 + " — the springs no longer overcome the friction (T_c ≥ m_lh): replace the throttle",
                                 sides)
    return ReturnCheckResult(True, "limp-home return check passed: " + ", ".join(
        f"from {side} in {v['return_time_s']:.2f} s" for side, v in sides.items()), sides)


def _angle(io: Any, cal: Calibration) -> float:
    v1, v2 = io.read()
    return 0.5 * ((v1 - cal.offset1_V) / cal.gain1_V_per_rad + (v2 - cal.offset2_V) / cal.gain2_V_per_rad)


def _hold_at(io: Any, cal: Calibration, params: ThrottleParams, pid: Any, target: float, hold_s: float,
             period_s: float, clock: Callable[[], float], sleep: Callable[[float], None]) -> float:
    """Hold ``target`` with the PID for ``hold_s``; returns the angle at the end [rad]."""
    y = _angle(io, cal)
    state = pid.init_py(params, y, target)
    t0 = clock()
    for k in range(int(round(hold_s / period_s))):
        wait = t0 + (k + 1) * period_s - clock()
        if wait > 0:
            sleep(wait)
        y = _angle(io, cal)
        if not math.isfinite(y):
            raise ValueError("the sensors read no angle during the limp-home return check")
        state, u = pid.step_py(state, target, y)
        io.apply(float(u))
    return y


def _watch(io: Any, cal: Calibration, observe_s: float, period_s: float, clock: Callable[[], float],
           sleep: Callable[[float], None]) -> list[tuple[float, float]]:
    """(time since the coast [s], angle [rad]) every period for ``observe_s``."""
    out = []
    t0 = clock()
    for k in range(int(round(observe_s / period_s))):
        wait = t0 + (k + 1) * period_s - clock()
        if wait > 0:
            sleep(wait)
        out.append(((k + 1) * period_s, _angle(io, cal)))
    return out
