"""The 500 Hz Pi loop: absolute deadlines, the safety monitor, the link, logging off the loop path.

Timing (why this form): each cycle k is released at t₀ + k·T (absolute deadlines, so errors do not
accumulate as with ``sleep(T)``); the loop sleeps until ``spin`` before the release and then spins
on ``perf_counter`` — Linux ``nanosleep`` overshoots by 50–100 µs (timer slack, wake-up latency),
the spin removes that.  Where permitted the loop thread runs SCHED_FIFO, pinned to one CPU, with
memory locked (``mlockall``); the cyclic garbage collector is frozen and disabled for the run (the
loop allocates only short-lived floats, freed by reference counting).  A cycle that starts more
than a whole period late skips the missed releases (counted) instead of running them back to back.

One cycle:

    read both sensors (ADS1115) → calibrated angles → safety: range, agreement
    → poll the link (reference / PWM / commands / parameters)
    → on-board: u = controller(r, θ)    remote I/O: u = host PWM
    → safety: output, tracking, stuck, overrun, link → apply u, or coast when not armed / faulted
    → telemetry frame; (t, u, θ) into the ring buffer (a writer thread makes the CSV)

Statistics: release jitter (start − release), compute time (end − start) and deadline misses
(a cycle ending after the next release, plus skipped releases).
"""

from __future__ import annotations

import ctypes
import gc
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from mpc_throttle.model.params import FIELD_UNITS, ParameterError, ThrottleParams
from mpc_throttle.model.sensors import Calibration
from mpc_throttle.model.timing import CONTROL_PERIOD_S

from .link import STATUS_ARMED, STATUS_MISS, STATUS_ONBOARD, STATUS_REFUSED, PiLink
from .protocol import Command
from .reference import LoopReference
from .ring import LogRing, StatsRing
from .safety import Fault, SafetyMonitor

__all__ = ["LoopSettings", "ControlLoop", "LoopError", "LoopStats", "PiIO", "make_runner"]

_PARAM_NAMES = tuple(FIELD_UNITS)


class LoopError(ValueError):
    """Loop settings or wiring that cannot work."""


@dataclass(frozen=True)
class LoopSettings:
    """Settings of the real-time loop.

    Attributes:
        period_s: control period [s] (500 Hz: 0.002, spec §5.1).
        spin_s: busy-wait before each release [s] (absorbs the sleep's wake-up latency).
        realtime_priority: SCHED_FIFO priority 1…99, or None to stay SCHED_OTHER.
        cpu: CPU to pin the loop thread to, or None (on a Pi 3 B+: 3, with ``isolcpus=3``).
        lock_memory: ``mlockall`` when permitted (no page faults on the loop path).
        freeze_gc: ``gc.freeze`` + ``gc.disable`` for the run.
        telemetry_every: send a telemetry frame every this many cycles (1 = 500 Hz).
        mode: ``"onboard"`` (the Pi runs the controller) or ``"remote"`` (host sends PWM).
        armed: start driving at once (False: wait for ``Command.CLEAR_FAULTS``).
        command_timeout_s: remote I/O — a PWM older than this is not applied (duty 0 instead) until
            the next one arrives, so a host stall never holds a large duty (the link fault, which
            latches, comes later: SafetySettings.link_timeout_s).
        setpoint_limit: on-board, the law gets the target α_ref rate-limited by the throttle task's
            setpoint limit (400 °/s, :mod:`mpc_throttle.control.setpoint`) and α_ref itself as
            ``target=`` (:mod:`.reference`); False: α_ref as it comes, no target.
    """

    period_s: float = CONTROL_PERIOD_S
    spin_s: float = 250e-6
    realtime_priority: int | None = None
    cpu: int | None = None
    lock_memory: bool = False
    freeze_gc: bool = True
    telemetry_every: int = 1
    mode: str = "onboard"
    armed: bool = True
    command_timeout_s: float = 0.01
    setpoint_limit: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and 1e-4 <= self.period_s <= 0.1):
            raise LoopError(f"period_s must be 0.1 ms…100 ms, got {self.period_s!r} (500 Hz: 0.002)")
        if not 0 <= self.spin_s < self.period_s:
            raise LoopError(f"spin_s must be in [0, period_s), got {self.spin_s!r}")
        if self.realtime_priority is not None and not 1 <= self.realtime_priority <= 99:
            raise LoopError(f"realtime_priority must be 1…99 or None, got {self.realtime_priority!r}")
        if self.mode not in ("onboard", "remote"):
            raise LoopError(f"mode must be 'onboard' or 'remote', got {self.mode!r}")
        if not (isinstance(self.telemetry_every, int) and self.telemetry_every >= 1):
            raise LoopError(f"telemetry_every must be an int ≥ 1, got {self.telemetry_every!r}")


class PiIO:
    """The loop's hardware: two ADS1115 drivers (one per potentiometer) and the H-bridge."""

    def __init__(self, adc1: Any, adc2: Any, bridge: Any):
        self.adc1, self.adc2, self.bridge = adc1, adc2, bridge

    def start(self) -> None:
        self.adc1.configure()
        if self.adc2 is not self.adc1:
            self.adc2.configure()
        self.bridge.start()

    def read(self) -> tuple[float, float]:
        return self.adc1.read_volts(), self.adc2.read_volts()

    def apply(self, u: float) -> None:
        self.bridge.apply(u)

    def coast(self) -> None:
        self.bridge.coast()

    def close(self) -> None:
        self.bridge.close()


def make_runner(law: Any, params: ThrottleParams, y0: float, r0: float) -> Any:
    """A :class:`~mpc_throttle.control.base.ControllerRunner` using the law's plain-Python form
    (``init_py``/``step_py``/``set_params_py``) when it has one — no JAX on the loop path."""
    from mpc_throttle.control.base import ControllerRunner

    step = getattr(law, "step_py", None)
    setp = getattr(law, "set_params_py", None)
    init_py = getattr(law, "init_py", None)
    return ControllerRunner(law, params, y0, r0, step_fn=step, set_params_fn=setp, init_fn=init_py)


def takes_target(law: Any) -> bool:
    """The law's step (its plain-Python form when it has one) takes ``target=`` (by name or through
    ``**kwargs``): the Pi loop passes it the target α_ref then."""
    import inspect

    fn = getattr(law, "step_py", None) or getattr(law, "step", None)
    try:
        ps = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == "target" or p.kind is inspect.Parameter.VAR_KEYWORD for p in ps)


@dataclass
class LoopStats:
    """What a run measured (times in s)."""

    cycles: int = 0
    misses: int = 0  # cycles that ended after the next release, plus skipped releases
    skipped: int = 0
    jitter_s: list[float] = field(default_factory=list)  # release → start, per cycle (last ring)
    compute_s: list[float] = field(default_factory=list)  # start → end of the work, per cycle
    faults: int = 0
    fault_reports: list[Any] = field(default_factory=list)
    realtime: str = ""
    log_dropped: int = 0
    first_coast_cycle: int | None = None
    adc_retries: int = 0
    refused_references: int = 0

    def summary(self) -> dict[str, float]:
        import numpy as np

        j = np.asarray(self.jitter_s) * 1e6
        c = np.asarray(self.compute_s) * 1e6
        q = (lambda a, p: float(np.percentile(a, p)) if a.size else math.nan)
        return {"cycles": self.cycles, "misses": self.misses, "jitter_median_us": q(j, 50),
                "jitter_p99_us": q(j, 99), "jitter_max_us": float(j.max()) if j.size else math.nan,
                "compute_median_us": q(c, 50), "compute_p99_us": q(c, 99),
                "compute_max_us": float(c.max()) if c.size else math.nan}


class ControlLoop:
    """The loop.  Build it with the hardware, calibration and safety monitor; :meth:`run` it.

    Args:
        io: :class:`PiIO` (real or simulated hardware).
        calibration: volts → both sensors' angles [rad].
        params: the throttle (angle % = 100·(θ − θ_min)/(θ_max − θ_min)).
        safety: the monitor.
        law: a controller law (on-board mode), e.g. ``mpc_throttle.PID()``.
        reference: r(t) [rad] when no host reference arrives (on-board mode), or None.
        link: the serial link, or None.
        log: ring buffer for (t, u, θ) (a :class:`~.ring.LogRing`), or None.
        settings: timing and mode.
        on_cycle: optional callback(loop, k) after each cycle (tests inject faults with it).
        clock, sleep: the time source [s] and sleep function (default ``time.perf_counter`` and
            ``time.sleep``; a test may run the loop on virtual time with both).
        estimator: an online estimator (``identification.online.OnlineEstimator``) fed (u, θ) every
            cycle on the loop thread; the parameters it offers go to the controller's
            ``set_params`` at once, so the law needs a cheap one (``set_params_py``, e.g. the PID).

    The rules the loop keeps (docs/pi.md, "Safety monitor"):

    * only a sample the monitor calls good reaches the law; while a sample is suspect (bad, not yet
      confirmed) the motor keeps the last good cycle's duty, or keeps coasting;
    * a reference outside the travel [θ_min, θ_max] (or not finite) is refused — the previous one
      stays — and counted (:attr:`refused_references`, the telemetry status bit 12, health.json);
    * any exception on the loop path latches a fault with its reason (ADC for the sensor read,
      after one retry in the same cycle; OUTPUT for the law; INTERNAL for everything else), the
      motor coasts and the loop runs on, coasted, reporting it until the explicit restart.
    """

    def __init__(self, io: PiIO, calibration: Calibration, params: ThrottleParams, safety: SafetyMonitor,
                 settings: LoopSettings = LoopSettings(), law: Any = None,
                 reference: Callable[[float], float] | None = None, link: PiLink | None = None,
                 log: LogRing | None = None, on_cycle: Callable[[ControlLoop, int], None] | None = None,
                 clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep,
                 estimator: Any = None):
        if settings.mode == "onboard" and law is None:
            raise LoopError("on-board mode needs a controller law (e.g. law=mpc_throttle.PID())")
        if settings.mode == "remote" and link is None:
            raise LoopError("remote-I/O mode needs a serial link (the host sends the PWM)")
        self.io, self.cal, self.params, self.safety = io, calibration, params, safety
        self.s, self.law, self.reference, self.link, self.log = settings, law, reference, link, log
        self.on_cycle = on_cycle
        if estimator is not None and (law is None or not hasattr(law, "set_params_py")):
            raise LoopError(
                f"the online estimator updates the controller on the loop thread, which needs a cheap "
                f"set_params_py (the PID has one); {getattr(law, 'name', law)!r} does not — run it without "
                "the estimator, or recompute its parameters off the loop"
            )
        self.estimator = estimator
        self.param_updates = 0
        self._clock, self._sleep = clock, sleep
        self.mode = settings.mode
        self.armed = settings.armed
        self.runner: Any = None
        self._new_runner: Any = None
        self.stats = LoopStats()
        self.timing = StatsRing(1 << 16)
        self.theta = math.nan
        self.u = 0.0
        self.coasting = True
        self.adc_retries = 0  # sensor reads that failed once and succeeded on the retry
        self.ref = LoopReference(params, reference, link, settings.period_s, settings.setpoint_limit)
        self._law_target = law is not None and takes_target(law)  # the step gets target=α
        self._u_good = 0.0  # the duty of the last cycle driven on a good sample [%]
        self._arm_error: BaseException | None = None  # the re-arming thread's law failed to start
        self._stop = threading.Event()
        self._fault_sent = Fault.NONE
        span = params.theta_max - params.theta_min
        self._to_pct, self._th0 = 100.0 / span, params.theta_min

    # ------------------------------------------------------------------ helpers
    @property
    def clock(self) -> Callable[[], float]:
        """The loop's time source [s] (real or virtual)."""
        return self._clock

    @property
    def sleep(self) -> Callable[[float], None]:
        """The loop's sleep function."""
        return self._sleep

    def stop(self) -> None:
        """Ask the loop to end after the current cycle (thread-safe)."""
        self._stop.set()

    def _setup_realtime(self) -> str:
        notes = []
        if self.s.cpu is not None:
            try:
                os.sched_setaffinity(0, {self.s.cpu})
                notes.append(f"cpu {self.s.cpu}")
            except OSError as exc:
                notes.append(f"affinity not permitted ({exc.strerror})")
        if self.s.realtime_priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.s.realtime_priority))
                notes.append(f"SCHED_FIFO {self.s.realtime_priority}")
            except OSError as exc:
                notes.append(f"SCHED_FIFO not permitted ({exc.strerror})")
        if self.s.lock_memory:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.mlockall(3) == 0:  # MCL_CURRENT | MCL_FUTURE
                notes.append("memory locked")
            else:
                notes.append(f"mlockall not permitted (errno {ctypes.get_errno()})")
        return ", ".join(notes) or "SCHED_OTHER"

    def _handle_commands(self, y: float) -> None:
        link = self.link
        while link.commands:
            c = link.commands.popleft()
            if c == Command.CLEAR_FAULTS:
                self.safety.clear()  # the next FAULT frame (bits 0) tells the host
                self._u_good = 0.0
                self._arm(y, self.ref.last)
            elif c == Command.STOP:
                self.armed = False
            elif c == Command.MODE_REMOTE_IO:
                self.mode, self.armed, link.pwm_pct = "remote", False, None
            elif c == Command.MODE_ONBOARD and self.law is not None:
                self.mode, self.armed, link.reference_pct = "onboard", False, None
        while link.param_updates:
            idx, value = link.param_updates.popleft()
            if 0 <= idx < len(_PARAM_NAMES):
                try:
                    new = self.params.replace(**{_PARAM_NAMES[idx]: float(value)})
                except ParameterError:
                    continue  # an implausible parameter is refused, the old set stays
                self.params = new
                if self.runner is not None:
                    self.runner.set_params(new)

    def _arm(self, y: float, r: float | None) -> None:
        """Arm: in remote-I/O mode at once; on-board after a fresh controller state at the current
        angle (a bumpless restart) has been built off the loop thread (an MPC's solver setup takes
        tens of ms — longer than a period)."""
        if self.mode == "remote":
            self.armed = True
            return
        self.armed = False
        y0 = y if math.isfinite(y) else float(self.params.theta_lh)
        r0 = y0 if (r is None or self.s.setpoint_limit) else r  # shaped: r restarts at the plate
        params = self.params

        def build() -> None:
            try:
                self._new_runner = (make_runner(self.law, params, y0, r0), r0)
            except Exception as exc:  # the law cannot start: latched by the next cycle
                self._arm_error = exc

        self._arm_error = None
        threading.Thread(target=build, name="throttle-arm", daemon=True).start()

    # ------------------------------------------------------------------ the loop
    def run(self, duration_s: float | None = None) -> LoopStats:
        """Run until ``duration_s`` [s] elapsed (None: until :meth:`stop`)."""
        n_max = None if duration_s is None else int(round(duration_s / self.s.period_s))
        restore = (gc.isenabled(), sys.getswitchinterval())
        try:
            self._enter()
            self._cycles(n_max)
        finally:
            self._leave(restore)
        return self._collect_stats()

    def _enter(self) -> None:
        """Real-time setup, the GC frozen, the hardware started and coasting, the law's first state."""
        s = self.s
        self.stats.realtime = self._setup_realtime()
        if s.freeze_gc:
            gc.collect()
            gc.freeze()
            gc.disable()
        self.io.start()
        self.io.coast()
        self.coasting = True
        if self.law is not None and self.runner is None:  # built before the first deadline
            try:
                v1, v2 = self.io.read()
                a1, a2 = _angles(self.cal, float(v1), float(v2))
                # an implausible reading (no conversion yet: 0 V) is no start: the coasted plate rests at limp-home
                y0 = 0.5 * (a1 + a2) if self.safety.plausible(float(v1), float(v2), a1, a2) else math.nan
            except Exception:  # the first cycle's read reports it
                y0 = math.nan
            if not math.isfinite(y0):
                y0 = float(self.params.theta_lh)
            try:
                r0 = None if self.s.setpoint_limit else self.ref.first(self.params)
                r0 = y0 if r0 is None else r0  # shaped: the reference starts at the plate
                self.runner = make_runner(self.law, self.params, y0, r0)
                self.ref.restart(r0)
            except Exception as exc:  # latched and reported; the loop runs on, coasted
                self.safety.trip(Fault.OUTPUT, 0, 0.0, f"controller could not start: {_exc_text(exc)}")
        # Other threads (log writer, arming) must hand the GIL back quickly: 200 µs, not 5 ms.
        sys.setswitchinterval(200e-6)

    def _leave(self, restore: tuple[bool, float]) -> None:
        """Coast and release the hardware, undo the real-time setup (every exit path)."""
        s = self.s
        gc_was, switch_was = restore
        sys.setswitchinterval(switch_was)
        try:
            self.io.coast()
        finally:
            self.coasting = True
            self.io.close()
            if s.freeze_gc:
                gc.unfreeze()
                if gc_was:
                    gc.enable()
            if s.lock_memory:
                ctypes.CDLL(None).munlockall()
            if s.realtime_priority is not None:
                try:
                    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                except OSError:
                    pass

    def _collect_stats(self) -> LoopStats:
        stats, timing = self.stats, self.timing
        stats.cycles = timing.count
        stats.misses = timing.misses
        stats.jitter_s, stats.compute_s = timing.jitter(), timing.compute()
        stats.faults = int(self.safety.latched)
        stats.fault_reports = list(self.safety.reports)
        stats.log_dropped = self.log.dropped if self.log is not None else 0
        stats.adc_retries = self.adc_retries
        stats.refused_references = self.refused_references
        return stats

    def _cycles(self, n_max: int | None) -> None:
        """Release cycle k at t₀ + k·T (sleep, then spin), run it, account for its timing."""
        s, pc, sleep, timing = self.s, self._clock, self._sleep, self.timing
        P = s.period_s
        t0 = pc() + 5 * P
        k = 0
        overran = 0.0
        while not self._stop.is_set() and (n_max is None or k < n_max):
            release = t0 + k * P
            wait = release - s.spin_s - pc()
            if wait > 0:
                sleep(wait)
            while pc() < release:
                pass
            start = pc()
            late = start - release
            try:
                # this start, or the previous cycle's end, past its deadline
                self._cycle(k, start, max(late, overran))
            except Exception as exc:
                self._internal_fault(k, exc)
            end = pc()
            miss = end > release + P
            overran = end - release - P
            timing.push(late, end - start, miss)
            k += 1
            if end > release + 2 * P:  # whole periods lost: skip to the next release after now
                skip = math.ceil((end - release) / P) - 1
                k += skip
                self.stats.skipped += skip
                timing.misses += skip

    def _cycle(self, k: int, start: float, lateness_s: float) -> None:
        """One period: sense → link → output → monitor → apply or coast → estimator → report."""
        t = k * self.s.period_s
        y, good = self._sense(k, t)
        if self.link is not None:
            self.link.poll(start)
            self._handle_commands(y if good else math.nan)  # a re-armed law never starts from a suspect angle
        r, u = self._output(k, t, start, y, good)
        link = self.link
        age = link.link_age(start) if (link is not None and self.armed) else None
        ok = self.safety.check_output(k, t, r if self.armed else None, y, u, lateness_s, age)
        u = self._actuate(k, ok, good, u)
        if self.estimator is not None and good and ok and self.armed:
            new = self.estimator.update(u, y)
            if new is not None and self.runner is not None:
                self.params = new
                self.runner.set_params(new)
                self.param_updates += 1
        self._report(k, t, y, u, ok)

    def _sense(self, k: int, t: float) -> tuple[float, bool]:
        """Both sensors → the angle [rad] and whether the sample is good (read, range, agreement)."""
        try:
            v1, v2 = self._read()
        except Exception as exc:
            self.safety.trip(Fault.ADC, k, t, f"sensor read failed twice in one cycle: {_exc_text(exc)}")
            self.theta = math.nan
            return math.nan, False
        a1, a2 = _angles(self.cal, v1, v2)
        y = 0.5 * (a1 + a2)
        self.theta = y
        return y, self.safety.check_sensors(k, t, v1, v2, a1, a2)

    def _read(self) -> tuple[float, float]:
        """Both voltages [V]; a failed read (an I2C NACK, a short transfer) is retried once — the
        two 2-byte reads take ~0.2 ms of the 2 ms period, so one retry fits the cycle."""
        try:
            v1, v2 = self.io.read()
            return float(v1), float(v2)
        except Exception:
            self.adc_retries += 1
        v1, v2 = self.io.read()
        return float(v1), float(v2)

    @property
    def refused_references(self) -> int:
        """References refused so far: host frames outside [0, 100] % plus r(t) samples outside the travel."""
        return self.ref.refused

    def _output(self, k: int, t: float, start: float, y: float, good: bool) -> tuple[float | None, float]:
        """(r, u): the reference (on-board) and the duty [%] before the output check.  A suspect
        sample gives the last good duty; the law never sees it."""
        if self.mode == "onboard":
            alpha = self.ref.at(t, self.params)
            if self._new_runner is not None:
                (self.runner, r0), self._new_runner, self.armed = self._new_runner, None, True
                self.ref.restart(r0)
            r, target = self.ref.shape(alpha, y, good)
            if self._arm_error is not None:
                exc, self._arm_error = self._arm_error, None
                self.safety.trip(Fault.OUTPUT, k, t, f"controller could not restart: {_exc_text(exc)}")
            if not (self.armed and self.safety.ok):
                return r, 0.0
            if not good:
                return r, self._u_good
            try:
                return r, self.runner.update(y if r is None else r, y, target if self._law_target else None)
            except Exception as exc:  # a failing law faults
                self.safety.trip(Fault.OUTPUT, k, t, f"controller raised {_exc_text(exc)}")
                return r, math.nan
        link = self.link
        if not good:
            return None, self._u_good
        if link.pwm_pct is not None and start - link.pwm_time <= self.s.command_timeout_s:
            return None, float(link.pwm_pct)
        return None, 0.0

    def _actuate(self, k: int, ok: bool, good: bool, u: float) -> float:
        """Apply u when the monitor and the mode allow it; otherwise coast.  Returns the duty applied."""
        if ok and self.armed and (good or not self.coasting):
            self.io.apply(u)
            self.coasting = False
            if good:
                self._u_good = u
            self.u = u
            return u
        if not self.coasting or k == 0:
            self.io.coast()
            self.coasting = True
            if self.stats.first_coast_cycle is None and not ok:
                self.stats.first_coast_cycle = k
        if not ok:
            self._u_good = 0.0
        self.u = 0.0
        return 0.0

    def _internal_fault(self, k: int, exc: BaseException) -> None:
        """An exception escaped a cycle: latch INTERNAL, coast, and tell the host if the link works."""
        self.safety.trip(Fault.INTERNAL, k, k * self.s.period_s,
                         f"loop cycle raised {_exc_text(exc)} ({_where(exc)})")
        self._u_good = 0.0
        self.u = 0.0
        try:
            self.io.coast()
        finally:
            self.coasting = True
            if self.stats.first_coast_cycle is None:
                self.stats.first_coast_cycle = k
        if self.link is not None and self.safety.latched != self._fault_sent:
            try:
                self.link.send_fault(int(self.safety.latched), k)
                self._fault_sent = self.safety.latched
            except Exception:  # the link itself failed: health.json and the summary still report it
                pass

    def _report(self, k: int, t: float, y: float, u: float, ok: bool) -> None:
        """FAULT frame on a change, heartbeat, telemetry; (t, u, θ) into the log ring; the test hook."""
        link, safety = self.link, self.safety
        if link is not None:
            if safety.latched != self._fault_sent:
                link.send_fault(int(safety.latched), k)
                self._fault_sent = safety.latched
            if k % 500 == 0:
                link.send_heartbeat(int(round(t * 1000.0)))
            if k % self.s.telemetry_every == 0:
                status = int(safety.latched) | (STATUS_ARMED if (ok and self.armed) else 0)
                status |= STATUS_ONBOARD if self.mode == "onboard" else 0
                status |= STATUS_REFUSED if self.ref.refused_latest else 0
                angle_pct = (y - self._th0) * self._to_pct if math.isfinite(y) else math.nan
                link.send_telemetry(angle_pct, u, status | (STATUS_MISS if self.timing.last_miss else 0))
        if self.log is not None:
            self.log.push(t, u, y)
        if self.on_cycle is not None:
            self.on_cycle(self, k)


def _exc_text(exc: BaseException, limit: int = 160) -> str:
    """``Type: message`` of an exception, cut to ``limit`` characters (a report is one line)."""
    text = f"{type(exc).__name__}: {exc}".replace("\n", " ")
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _where(exc: BaseException) -> str:
    """The innermost frame of an exception's traceback, as ``file:line in function``."""
    tb = exc.__traceback__
    if tb is None:
        return "no traceback"
    while tb.tb_next is not None:
        tb = tb.tb_next
    code = tb.tb_frame.f_code
    return f"{os.path.basename(code.co_filename)}:{tb.tb_lineno} in {code.co_name}"


def _angles(cal: Calibration, v1: float, v2: float) -> tuple[float, float]:
    """Both sensors' angles [rad] from their voltages (plain floats; the loop path)."""
    return (v1 - cal.offset1_V) / cal.gain1_V_per_rad, (v2 - cal.offset2_V) / cal.gain2_V_per_rad
