"""The safety monitor of the Pi loop, in the spirit of the E-Gas level-2 monitoring concept.

E-Gas (the German OEMs' standardised monitoring concept for electronic throttle control) splits
the ECU into level 1 (the function: here the controller), level 2 (function monitoring: plausible
inputs, plausible outputs, the plant answering as it should) and level 3 (processor monitoring).
This monitor is level 2 plus the parts of level 3 a Linux process can see (its own overruns and
its own exceptions):

==================  =====  =====================================================  =================
fault               code   condition                                              confirmed after
==================  =====  =====================================================  =================
SENSOR1/2_RANGE     1, 2   sensor voltage outside [v_min, v_max] (open or short)  ``debounce`` samples
SENSOR_DISAGREE     4      |θ₁ − θ₂| > disagree (the complementary pair)          ``debounce`` samples
TRACKING            8      |r − θ| > track_error for track_time (on-board mode)   the window
STUCK               16     |u| ≥ stuck_u, |r − θ| > stuck_error, not at a stop    the window
                           in the driven direction, and θ moved < stuck_move
OUTPUT              32     controller u not a finite number in [−100, 100] %, or  at once
                           the law raised
OVERRUN             64     a cycle started, or the previous one ended, more than  at once
                           ``overrun`` after its deadline (whole periods lost)
LINK                128    no good frame from the host for ``link_timeout``       at once
ADC                 256    the I2C read failed twice in one cycle (one retry)     at once
INTERNAL            512    any other exception on the loop path                   at once
RETURN              1024   the limp-home return check failed (power-up, or         at once
                           ``deploy-pi calibrate``)
SENSOR_DRIFT        2048   low-pass (τ = drift_time) of θ₁ − θ₂ beyond drift      the filter
==================  =====  =====================================================  =================

The codes are the bits of the FAULT frame and of the telemetry status (bits 0…11).

**Suspect samples.**  A sensor sample that fails a range or agreement check but is not yet
confirmed (fewer than ``debounce`` bad samples in a row) is *suspect*: :meth:`check_sensors`
returns False and :attr:`SafetyMonitor.suspect` is True.  The loop then neither runs the law on it
(its state does not integrate it) nor applies anything computed from it: the motor keeps the last
good cycle's duty (or keeps coasting), and the tracking, stuck and drift windows are not fed.

Any confirmed fault latches (:attr:`SafetyMonitor.latched`), the motor coasts on the same cycle
(a sensor fault present from cycle k coasts at k + debounce − 1, and in between the last good duty
is held), the springs return the plate to limp-home, and nothing drives again until
:meth:`SafetyMonitor.clear` — the explicit restart (``Command.CLEAR_FAULTS`` on the link).  While a
fault is latched the tracking and stuck windows are not run (a coasting plate is far from its
reference by design), so the report names the primary fault and not its consequences.

Times are the loop's nominal cycle times (k·period), so the monitor is deterministic in tests.
docs/pi.md lists what the monitor cannot see.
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
    INTERNAL = 1 << 9
    RETURN = 1 << 10
    SENSOR_DRIFT = 1 << 11


@dataclass(frozen=True)
class SafetySettings:
    """Thresholds of the monitor (angles in rad, voltages in V, times in s, duty in %).

    Attributes:
        v_min_V, v_max_V: valid potentiometer voltage (the typical pair spans 0.5…4.6 V; an open
            wiper is pulled to 0 V or 5 V).
        disagree_rad: allowed |θ₁ − θ₂| (default 3°: calibration error plus noise is < 0.3°).
        drift_rad, drift_time_s: the slow agreement check — a first-order low-pass with time
            constant ``drift_time_s`` of θ₁ − θ₂ must stay within ±``drift_rad`` (default 1.5° and
            0.5 s).  1.5° is half the fast threshold and above what a healthy pair can show for
            long: the calibration budget (0.3°) plus the linearity of a production potentiometer
            pair (±0.5 % of 85° each, ≈ 0.85° together).  0.5 s averages out the disagreement that
            the two converters' sampling skew (≤ 1/860 s) makes during a fast move (≤ 1.2° for the
            ≤ 0.1 s of a full-travel step: ≤ 0.25° after the filter).  A drift of one potentiometer
            at v [rad/s] trips after ≈ drift_rad/v + drift_time_s, with the plate then ≈ drift_rad/2
            off (the loop uses the mean of the two angles).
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
    drift_rad: float = math.radians(1.5)
    drift_time_s: float = 0.5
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
        for name in ("disagree_rad", "drift_rad", "drift_time_s", "track_error_rad", "track_time_s",
                     "stuck_u_pct", "stuck_error_rad", "stuck_move_rad", "stuck_time_s", "overrun_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise SafetyError(f"{name} must be finite and > 0, got {v!r}")
        if not self.drift_rad < self.disagree_rad:
            raise SafetyError(f"drift_rad ({self.drift_rad!r}) must be below disagree_rad ({self.disagree_rad!r}): "
                              "the slow check catches what the fast one cannot")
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
        self.suspect = False
        self._drift = 0.0
        self._drift_t: float | None = None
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
        """The explicit restart: clear the latch and all windows; returns what was latched.

        RETURN stays latched: a throttle whose springs do not bring it back has no safe state, and
        only a new check (a restart of the loop with ``return_check``) can show that they do."""
        was = self.latched
        self.latched = was & Fault.RETURN
        self._reset_windows()
        return was

    def _debounced(self, fault: Fault, bad: bool, cycle: int, t: float, detail: str) -> None:
        n = self._bad[fault] + 1 if bad else 0
        self._bad[fault] = n
        if n >= self.s.debounce:
            self.trip(fault, cycle, t, detail)

    def plausible(self, v1: float, v2: float, a1: float, a2: float) -> bool:
        """Both voltages in range and the angles agreeing, without debounce or any state (the
        reading a law's first state may be built from: an ADS1115 just configured has no
        conversion yet and reads 0 V)."""
        s = self.s
        return (s.v_min_V <= v1 <= s.v_max_V and s.v_min_V <= v2 <= s.v_max_V
                and abs(a1 - a2) <= s.disagree_rad)

    def check_sensors(self, cycle: int, t: float, v1: float, v2: float, a1: float, a2: float) -> bool:
        """Range and agreement of both potentiometers.

        Returns True when this sample is good and nothing is latched: only then may a law see it
        and its output reach the motor.  A bad sample that is not yet confirmed leaves
        :attr:`suspect` True (the loop holds the last good duty); a confirmed one latches.
        """
        s = self.s
        bad1 = not (s.v_min_V <= v1 <= s.v_max_V)
        bad2 = not (s.v_min_V <= v2 <= s.v_max_V)
        self._debounced(Fault.SENSOR1_RANGE, bad1, cycle, t, f"sensor 1 at {v1:.3f} V")
        self._debounced(Fault.SENSOR2_RANGE, bad2, cycle, t, f"sensor 2 at {v2:.3f} V")
        d = a1 - a2
        disagree = not abs(d) <= s.disagree_rad
        if bad1 or bad2:
            disagree = False  # an out-of-range sensor is reported as such, not as a disagreement
            self._bad[Fault.SENSOR_DISAGREE] = 0
        else:
            self._debounced(Fault.SENSOR_DISAGREE, disagree, cycle, t,
                            f"sensors disagree by {math.degrees(abs(d)):.2f}°")
        bad = bad1 or bad2 or disagree
        if not bad:
            self._drift_update(cycle, t, d)
        self.suspect = bad and self.ok
        return not bad and self.ok

    def _drift_update(self, cycle: int, t: float, d: float) -> None:
        """First-order low-pass of θ₁ − θ₂ on good samples (exact discretisation for any step)."""
        dt = 0.0 if self._drift_t is None else t - self._drift_t
        self._drift_t = t
        self._drift += (d - self._drift) * (-math.expm1(-max(dt, 0.0) / self.s.drift_time_s))
        if abs(self._drift) > self.s.drift_rad:
            self.trip(Fault.SENSOR_DRIFT, cycle, t, f"sensors drift apart: low-pass of θ1 − θ2 at "
                      f"{math.degrees(self._drift):.2f}° (limit ±{math.degrees(self.s.drift_rad):.2f}°)")

    def check_output(self, cycle: int, t: float, r: float | None, y: float, u: float,
                     lateness_s: float, link_age_s: float | None) -> bool:
        """Controller output, tracking, stuck plate, overrun and link; True when u may be applied.

        ``r`` is None when the loop is not driving to a reference (coasting, remote I/O, not
        armed); the tracking and stuck windows then restart, and they are not fed while the sample
        is suspect or a fault is latched.
        """
        s = self.s
        if not (isinstance(u, float) and math.isfinite(u) and abs(u) <= 100.0 + 1e-9):
            self.trip(Fault.OUTPUT, cycle, t, f"controller output u = {_show(u)} % (need a finite "
                      "float in [−100, 100])")
        if lateness_s > s.overrun_s:
            self.trip(Fault.OVERRUN, cycle, t, f"cycle started {lateness_s * 1e3:.2f} ms late")
        if s.link_timeout_s is not None and link_age_s is not None and link_age_s > s.link_timeout_s:
            self.trip(Fault.LINK, cycle, t, f"no frame from the host for {link_age_s * 1e3:.0f} ms")
        if self.suspect:
            return self.ok
        if r is None or not self.ok or not math.isfinite(u):
            self._track_t0 = self._stuck_t0 = None
            return self.ok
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


def _show(value: object, limit: int = 60) -> str:
    """A short, plain rendering of a value for a fault report (floats as floats, long text cut)."""
    if isinstance(value, float):
        return f"{value:g}"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"
