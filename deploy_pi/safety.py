"""The safety monitor of the Pi loop, in the spirit of the E-Gas level-2 monitoring concept.

E-Gas (the German OEMs' standardised monitoring concept for electronic throttle control) splits
the ECU into level 1 (the function: here the controller), level 2 (function monitoring: plausible
inputs, plausible outputs, the plant answering as it should) and level 3 (processor monitoring).
This monitor is level 2 plus the parts of level 3 a Linux process can see (its own overruns):

=====================  ======================================================  ===============
fault                  condition                                               confirmed after
=====================  ======================================================  ===============
SENSOR1/2_RANGE        sensor voltage outside [v_min, v_max] (open or short)   ``debounce`` samples
SENSOR_DISAGREE        |θ₁ − θ₂| > disagree (the complementary pair)           ``debounce`` samples
TRACKING               |r − θ| > track_error for track_time (on-board mode)    the window
STUCK                  |u| ≥ stuck_u, |r − θ| > stuck_error, not at a stop in  the window
                       the driven direction, and θ moved < stuck_move
OUTPUT                 controller u non-finite or |u| > 100 %                  at once
OVERRUN                a cycle started, or the previous one ended, more than    at once
                       ``overrun`` after its deadline (whole periods lost)
LINK                   no good frame from the host for ``link_timeout``        at once
ADC                    the I2C read failed                                     at once
=====================  ======================================================  ===============

Any confirmed fault latches (:attr:`SafetyMonitor.latched`), the motor coasts on the same cycle
(so a sensor fault that appears at cycle k coasts by cycle k + debounce − 1: within 2 cycles with
the default debounce of 2), the springs return the plate to limp-home, and nothing drives again
until :meth:`SafetyMonitor.clear` — the explicit restart (``Command.CLEAR_FAULTS`` on the link).

Times are the loop's nominal cycle times (k·period), so the monitor is deterministic in tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntFlag

__all__ = ["Fault", "SafetySettings", "SafetyMonitor", "SafetyError", "FaultReport"]


class SafetyError(ValueError):
    """Safety settings that cannot work."""


class Fault(IntFlag):
    NONE = 0
    SENSOR1_RANGE = 1 << 0
    SENSOR2_RANGE = 1 << 1
    SENSOR_DISAGREE = 1 << 2
    TRACKING = 1 << 3
    STUCK = 1 << 4
    OUTPUT = 1 << 5
    OVERRUN = 1 << 6
    LINK = 1 << 7
    ADC = 1 << 8


@dataclass(frozen=True)
class SafetySettings:
    """Thresholds of the monitor (angles in rad, voltages in V, times in s, duty in %).

    Attributes:
        v_min_V, v_max_V: valid potentiometer voltage (the typical pair spans 0.5…4.6 V; an open
            wiper is pulled to 0 V or 5 V).
        disagree_rad: allowed |θ₁ − θ₂| (default 3°: calibration error plus noise is < 0.3°).
        debounce: consecutive bad samples that confirm a sensor fault (≥ 1).
        track_error_rad, track_time_s: tracking window (default 10° for 0.5 s; a full-travel step
            takes ~0.1 s, so only a plate that cannot follow trips it).
        stuck_u_pct, stuck_error_rad, stuck_move_rad, stuck_time_s: stuck-plate detection (default
            ≥ 60 % duty and > 2° error for 0.1 s with < 0.3° of motion; at 60 % the free plate
            moves tens of degrees in 0.1 s).
        stop_margin_rad: within this of an end stop, a plate pushed into it is not "stuck".
        overrun_s: how far past its deadline a cycle may start or end before it counts as an
            overrun (default 4 ms: two periods at 500 Hz).
        link_timeout_s: host silence that counts as link loss (``None``: no link supervision).
    """

    v_min_V: float = 0.25
    v_max_V: float = 4.85
    disagree_rad: float = math.radians(3.0)
    debounce: int = 2
    track_error_rad: float = math.radians(10.0)
    track_time_s: float = 0.5
    stuck_u_pct: float = 60.0
    stuck_error_rad: float = math.radians(2.0)
    stuck_move_rad: float = math.radians(0.3)
    stuck_time_s: float = 0.1
    stop_margin_rad: float = math.radians(1.0)
    overrun_s: float = 0.004
    link_timeout_s: float | None = 0.1

    def __post_init__(self) -> None:
        if not self.v_min_V < self.v_max_V:
            raise SafetyError(f"need v_min_V < v_max_V, got {self.v_min_V} and {self.v_max_V}")
        if not (isinstance(self.debounce, int) and self.debounce >= 1):
            raise SafetyError(f"debounce must be an int ≥ 1 sample, got {self.debounce!r}")
        for name in ("disagree_rad", "track_error_rad", "track_time_s", "stuck_u_pct", "stuck_error_rad",
                     "stuck_move_rad", "stuck_time_s", "overrun_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise SafetyError(f"{name} must be finite and > 0, got {v!r}")
        if self.link_timeout_s is not None and not self.link_timeout_s > 0:
            raise SafetyError(f"link_timeout_s must be > 0 s or None, got {self.link_timeout_s!r}")


@dataclass(frozen=True)
class FaultReport:
    """What tripped, when, and the values that tripped it."""

    fault: Fault
    cycle: int
    time_s: float
    detail: str


class SafetyMonitor:
    """Level-2 monitor: call :meth:`check_sensors` before the controller and :meth:`check_output` after.

    Args:
        settings: thresholds.
        theta_min, theta_max: the end stops [rad] (for the stuck test).
    """

    def __init__(self, settings: SafetySettings, theta_min: float, theta_max: float):
        self.s = settings
        self.theta_min, self.theta_max = theta_min, theta_max
        self.latched = Fault.NONE
        self.reports: list[FaultReport] = []
        self._reset_windows()

    def _reset_windows(self) -> None:
        self._bad = {Fault.SENSOR1_RANGE: 0, Fault.SENSOR2_RANGE: 0, Fault.SENSOR_DISAGREE: 0}
        self._track_t0: float | None = None
        self._stuck_t0: float | None = None
        self._stuck_lo = self._stuck_hi = 0.0

    @property
    def ok(self) -> bool:
        return self.latched == Fault.NONE

    def trip(self, fault: Fault, cycle: int, t: float, detail: str) -> None:
        """Latch a fault (the first report of each kind is kept)."""
        if not self.latched & fault:
            self.reports.append(FaultReport(fault, cycle, t, detail))
        self.latched |= fault

    def clear(self) -> Fault:
        """The explicit restart: clear the latch and all windows; returns what was latched."""
        was = self.latched
        self.latched = Fault.NONE
        self._reset_windows()
        return was

    def _debounced(self, fault: Fault, bad: bool, cycle: int, t: float, detail: str) -> None:
        n = self._bad[fault] + 1 if bad else 0
        self._bad[fault] = n
        if n >= self.s.debounce:
            self.trip(fault, cycle, t, detail)

    def check_sensors(self, cycle: int, t: float, v1: float, v2: float, a1: float, a2: float) -> bool:
        """Range and agreement of both potentiometers; True when driving may go on."""
        s = self.s
        bad1 = not (s.v_min_V <= v1 <= s.v_max_V)
        bad2 = not (s.v_min_V <= v2 <= s.v_max_V)
        self._debounced(Fault.SENSOR1_RANGE, bad1, cycle, t, f"sensor 1 at {v1:.3f} V")
        self._debounced(Fault.SENSOR2_RANGE, bad2, cycle, t, f"sensor 2 at {v2:.3f} V")
        d = abs(a1 - a2)
        self._debounced(Fault.SENSOR_DISAGREE, not d <= s.disagree_rad, cycle, t,
                        f"sensors disagree by {math.degrees(d):.2f}°")
        return self.ok

    def check_output(self, cycle: int, t: float, r: float | None, y: float, u: float,
                     lateness_s: float, link_age_s: float | None) -> bool:
        """Controller output, tracking, stuck plate, overrun and link; True when u may be applied."""
        s = self.s
        if not (math.isfinite(u) and abs(u) <= 100.0 + 1e-9):
            self.trip(Fault.OUTPUT, cycle, t, f"controller output u = {u!r} %")
        if lateness_s > s.overrun_s:
            self.trip(Fault.OVERRUN, cycle, t, f"cycle started {lateness_s * 1e3:.2f} ms late")
        if s.link_timeout_s is not None and link_age_s is not None and link_age_s > s.link_timeout_s:
            self.trip(Fault.LINK, cycle, t, f"no frame from the host for {link_age_s * 1e3:.0f} ms")
        if r is not None and math.isfinite(u):
            e = r - y
            if abs(e) > s.track_error_rad:
                if self._track_t0 is None:
                    self._track_t0 = t
                elif t - self._track_t0 >= s.track_time_s:
                    self.trip(Fault.TRACKING, cycle, t, f"tracking error {math.degrees(e):.1f}° for "
                              f"{t - self._track_t0:.2f} s")
            else:
                self._track_t0 = None
            at_stop = (u > 0 and y >= self.theta_max - s.stop_margin_rad) or (
                u < 0 and y <= self.theta_min + s.stop_margin_rad)
            if abs(u) >= s.stuck_u_pct and abs(e) > s.stuck_error_rad and not at_stop:
                if self._stuck_t0 is None:
                    self._stuck_t0, self._stuck_lo, self._stuck_hi = t, y, y
                else:
                    self._stuck_lo, self._stuck_hi = min(self._stuck_lo, y), max(self._stuck_hi, y)
                    if self._stuck_hi - self._stuck_lo > s.stuck_move_rad:
                        self._stuck_t0, self._stuck_lo, self._stuck_hi = t, y, y  # it moves: restart
                    elif t - self._stuck_t0 >= s.stuck_time_s:
                        self.trip(Fault.STUCK, cycle, t, f"plate held at {math.degrees(y):.1f}° with "
                                  f"u = {u:.0f} % for {t - self._stuck_t0:.2f} s")
            else:
                self._stuck_t0 = None
        return self.ok
