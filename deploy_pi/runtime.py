"""The Pi runtime assembled once: a validated :class:`LoopConfig` (loop.json) and :func:`build_loop`.

``deploy-pi run`` (the service on the Pi, or ``--sim``), ``benchmarks.bench_loop`` and the tests
build the loop here, so the hardware, calibration, controller, safety monitor, link, log and
health file are wired the same way everywhere.

``loop.json`` (written by ``deploy-pi build``) holds :class:`LoopConfig`'s fields; an unknown key
is refused with one line naming it and the known ones (a misspelt key must not silently become
the default).  Relative paths in it are relative to the file's directory.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from mpc_throttle.model.jsonfile import read_json_object, short
from mpc_throttle.model.params import ThrottleParams

from .link import PiLink
from .loop import ControlLoop, LoopSettings
from .ring import LogDrain, LogRing
from .safety import Fault, SafetyMonitor, SafetySettings

__all__ = ["LoopConfig", "LoopConfigError", "Runtime", "build_loop", "reference_profile"]

_DEG = math.pi / 180.0


class LoopConfigError(ValueError):
    """A loop configuration that cannot work (one line: the key, what came, what is expected)."""


def _controllers() -> list[str]:
    from mpc_throttle.control.catalog import controller_names

    return controller_names()


@dataclass(frozen=True)
class LoopConfig:
    """The loop's configuration (the keys of loop.json; times in ms as named).

    Attributes:
        controller: catalogue name (``pid``, ``mpc``, ``empc``, ``str``, ``mrac``).
        params: params.json of the throttle (None: ``preset``).  preset: preset name (default new).
        mode: ``onboard`` (the Pi runs the controller) or ``remote`` (the host sends PWM).
        port, baudrate: the UART to the host (None: no link).
        rt_priority: SCHED_FIFO priority 1…99 (None: SCHED_OTHER).  cpu: CPU to pin to.
        lock_memory: ``mlockall``.
        pwm: ``hardware`` (kernel sysfs PWM) or ``software`` (RPi.GPIO).  rate_sps: 475 or 860.
        telemetry_every: a telemetry frame every this many cycles.
        log: CSV log path (None: none).  health: health.json path (None: none).
        calibration: calibration.json from ``deploy-pi calibrate`` (hardware only).
        c_library: the bundle's compiled MPC library (``mpc``), used when present.
        estimator: run the online estimator on the loop (PID).
        reference: without a link, ``steps``, ``sine``, ``hold:DEG`` or ``none`` (no reference:
            the law holds the angle and the tracking and stuck windows do not run).
        overrun_ms: overrun fault threshold.  link_timeout_ms: host silence that latches LINK.
        return_check: run the limp-home return check before the loop arms (a failure latches
            RETURN: the loop stays coasted).
        runtime: ``auto`` (the C runtime for the laws it has, on-board: pid, mpc, empc; else the
            Python loop), ``c``, ``c-daqp`` (the online MPC on DAQP) or ``python``.
        setpoint_limit: on-board, the reference (host frames or ``reference``) is the target α_ref,
            rate-limited at 400 °/s as in the benchmarks, and the law gets α_ref as ``target=``
            (deploy_pi/reference.py); false: the reference as it comes, no target.
    """

    controller: str = "pid"
    params: str | None = None
    preset: str | None = None
    mode: str = "onboard"
    port: str | None = None
    baudrate: int = 115200
    rt_priority: int | None = None
    cpu: int | None = None
    lock_memory: bool = False
    pwm: str = "hardware"
    rate_sps: int = 860
    telemetry_every: int = 1
    log: str | None = None
    health: str | None = None
    calibration: str = "calibration.json"
    c_library: str | None = None
    estimator: bool = False
    reference: str = "steps"
    overrun_ms: float = 4.0
    link_timeout_ms: float = 100.0
    return_check: bool = False
    runtime: str = "auto"
    setpoint_limit: bool = True

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, expected: str) -> None:
            if not ok:
                raise LoopConfigError(f"{name} must be {expected}, got {short(getattr(self, name))}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def is_num(v: Any) -> bool:
            return (is_int(v) or isinstance(v, float)) and math.isfinite(v)

        def opt_str(name: str) -> None:
            v = getattr(self, name)
            need(v is None or (isinstance(v, str) and 0 < len(v) <= 4096 and "\0" not in v), name,
                 "a path or name (text) or null")

        need(isinstance(self.controller, str) and self.controller in _controllers(), "controller",
             f"one of {_controllers()}")
        for name in ("params", "preset", "port", "log", "health", "c_library"):
            opt_str(name)
        need(isinstance(self.calibration, str) and 0 < len(self.calibration) <= 4096, "calibration", "a path")
        need(self.mode in ("onboard", "remote"), "mode", "'onboard' or 'remote'")
        need(is_int(self.baudrate) and self.baudrate > 0, "baudrate", "a positive integer (e.g. 115200)")
        need(self.rt_priority is None or (is_int(self.rt_priority) and 1 <= self.rt_priority <= 99),
             "rt_priority", "an integer 1…99 or null")
        need(self.cpu is None or (is_int(self.cpu) and 0 <= self.cpu < 1024), "cpu", "a CPU number ≥ 0 or null")
        for name in ("lock_memory", "estimator", "return_check", "setpoint_limit"):
            need(isinstance(getattr(self, name), bool), name, "true or false")
        need(self.pwm in ("hardware", "software"), "pwm", "'hardware' or 'software'")
        need(is_int(self.rate_sps) and self.rate_sps in (475, 860), "rate_sps", "475 or 860")
        need(is_int(self.telemetry_every) and self.telemetry_every >= 1, "telemetry_every", "an integer ≥ 1")
        need(isinstance(self.reference, str) and _reference_ok(self.reference), "reference",
             "'steps', 'sine', 'hold:DEG' or 'none'")
        need(is_num(self.overrun_ms) and self.overrun_ms > 0, "overrun_ms", "a number of ms > 0")
        need(is_num(self.link_timeout_ms) and self.link_timeout_ms > 0, "link_timeout_ms", "a number of ms > 0")
        need(self.runtime in ("auto", "c", "c-daqp", "python"), "runtime", "'auto', 'c', 'c-daqp' or 'python'")

    @classmethod
    def keys(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "the loop configuration") -> LoopConfig:
        """From a mapping of loop.json keys; an unknown key is an error naming it and the known ones."""
        known = cls.keys()
        for key in data:
            if key not in known:
                raise LoopConfigError(f"{source}: unknown key {short(key, 40)}; the keys are {', '.join(known)}")
        try:
            return cls(**data)
        except LoopConfigError as exc:
            raise LoopConfigError(f"{source}: {exc}") from None

    @classmethod
    def from_json(cls, path: str | os.PathLike[str]) -> LoopConfig:
        """Read loop.json strictly (see :mod:`mpc_throttle.model.jsonfile`)."""
        return cls.from_dict(read_json_object(path, LoopConfigError, "loop.json"), os.fspath(path))

    def replace(self, **changes: Any) -> LoopConfig:
        """A copy with the given keys changed (``None`` values are ignored: 'not given')."""
        given = {k: v for k, v in changes.items() if v is not None}
        unknown = sorted(set(given) - set(self.keys()))
        if unknown:
            raise LoopConfigError(f"unknown loop setting(s) {unknown}; the keys are {', '.join(self.keys())}")
        return dataclasses.replace(self, **given)


def _reference_ok(spec: str) -> bool:
    if spec == "none":
        return True
    try:
        reference_profile(spec)
    except LoopConfigError:
        return False
    return True


def reference_profile(spec: str) -> Callable[[float], float]:
    """r(t) [rad] from ``steps`` (20/45/75/30/10.5° every 2 s, repeating), ``sine`` (40 ± 25° at
    0.5 Hz) or ``hold:DEG``."""
    if spec == "steps":
        levels = (20.0, 45.0, 75.0, 30.0, 10.5)
        return lambda t: levels[int(t / 2.0) % len(levels)] * _DEG
    if spec == "sine":
        return lambda t: (40.0 + 25.0 * math.sin(2 * math.pi * 0.5 * t)) * _DEG
    if spec.startswith("hold:"):
        try:
            v = float(spec[5:]) * _DEG
        except ValueError:
            raise LoopConfigError(f"reference hold:DEG needs a number, got {short(spec)}") from None
        if not math.isfinite(v):
            raise LoopConfigError(f"reference hold:DEG needs a finite angle, got {short(spec)}")
        return lambda t: v
    raise LoopConfigError(f"reference must be steps, sine or hold:DEG, got {short(spec)}")


@dataclass
class Runtime:
    """An assembled loop and what belongs to it; :meth:`run` runs it with its log and health file."""

    config: LoopConfig
    params: ThrottleParams
    loop: ControlLoop
    monitor: SafetyMonitor
    ring: LogRing
    link: PiLink | None
    io: Any
    calibration: Any
    rig: Any = None  # the simulated rig (sim only)
    log_path: str | None = None
    health_path: str | None = None
    return_check_result: Any = None

    def health(self) -> dict[str, Any]:
        """What health.json holds (also while the loop runs: read from the loop thread's fields)."""
        loop, m = self.loop, self.monitor
        t = loop.timing
        return {"cycles": t.count, "misses": t.misses, "max_jitter_us": round(t.max_jitter * 1e6, 1),
                "faults": int(m.latched), "fault_names": [f.name for f in Fault if f and m.latched & f],
                "fault_reports": [r.detail for r in m.reports],
                "armed": bool(loop.armed and m.ok), "mode": loop.mode,
                "theta_deg": round(loop.theta / _DEG, 3) if math.isfinite(loop.theta) else None,
                "u_pct": round(loop.u, 3), "controller": self.config.controller,
                "law": getattr(loop.law, "name", None), "realtime": loop.stats.realtime,
                "adc_retries": loop.adc_retries, "refused_references": loop.refused_references}

    def check_return(self, clock: Callable[[], float] = time.perf_counter,
                     sleep: Callable[[float], None] = time.sleep) -> bool:
        """The limp-home return check on this hardware; a failure latches RETURN (never armed)."""
        from .return_check import return_check

        self.io.start()
        try:
            res = return_check(self.io, self.calibration, self.params, clock=clock, sleep=sleep)
        except Exception as exc:  # the check could not run: that is a failed check
            res = None
            self.monitor.trip(Fault.RETURN, 0, 0.0, f"limp-home return check could not run: "
                              f"{type(exc).__name__}: {str(exc)[:120]}")
        finally:
            self.io.close()
        self.return_check_result = res
        if res is not None and not res.passed:
            self.monitor.trip(Fault.RETURN, 0, 0.0, res.detail)
        return self.monitor.ok

    def run(self, duration_s: float | None = None, comments: tuple[str, ...] = (),
            keep_log_on_fault: bool = True) -> Any:
        """Run the loop with the log/health writer thread; returns the loop's statistics.

        The log takes its name when the run ends; with ``keep_log_on_fault`` False a run that
        ended with a latched fault (or raised) leaves the previous log in place instead."""
        if self.config.return_check:
            self.check_return(self.loop.clock, self.loop.sleep)
        drain = LogDrain(self.ring, self.log_path, health=self.health, health_path=self.health_path,
                         comments=(f"controller {self.config.controller}", f"mode {self.config.mode}") + comments)
        drain.start()
        try:
            stats = self.loop.run(duration_s)
        except BaseException:
            if keep_log_on_fault:
                drain.close()
            else:
                drain.discard()
            raise
        if keep_log_on_fault or self.monitor.ok:
            drain.close()
        else:
            drain.discard()
        return stats


def _resolve(path: str | None, base: Path | None) -> str | None:
    if path is None or base is None or os.path.isabs(path):
        return path
    return str(base / path)


def build_loop(config: LoopConfig = LoopConfig(), *, base_dir: str | os.PathLike[str] | None = None,
               sim: bool = False, seed: int = 0, params: ThrottleParams | None = None, law: Any = None,
               reference: Callable[[float], float] | None = None, link: PiLink | None = None,
               safety: SafetySettings | None = None, period_s: float | None = None, spin_s: float | None = None,
               freeze_gc: bool = True, armed: bool | None = None, clock: Callable[[], float] = time.perf_counter,
               sleep: Callable[[float], None] = time.sleep, on_cycle: Callable[..., None] | None = None,
               sim_params: ThrottleParams | None = None, io: Any = None, calibration: Any = None,
               settings: LoopSettings | None = None, log_capacity: int = 1 << 15) -> Runtime:
    """Assemble the loop from ``config``.

    Args:
        config: the loop configuration (e.g. :meth:`LoopConfig.from_json` of a bundle's loop.json).
        base_dir: relative paths in ``config`` are relative to it (the bundle directory).
        sim: simulated hardware (plant + register-level ADS1115 + fake GPIO) on ``clock``; seed: its noise.
        params: the throttle the controller is given (default: ``config.params`` or ``config.preset``).
        sim_params: the simulated throttle (default: ``params``).
        law, reference: override the catalogue law / the reference profile (benchmarks and tests).
        link: the serial link (default: ``config.port`` opened with pyserial, when given and not sim).
        safety: monitor thresholds (default: from ``config``'s overrun and link timeout).
        period_s, spin_s, freeze_gc, armed: loop timing overrides (armed default: without a link).
        clock, sleep: the loop's (and the simulated rig's) time source.
        on_cycle: the loop's per-cycle hook.
        io, calibration: hardware already opened (with its sensor calibration), e.g. by
            ``deploy-pi calibrate``; then neither the simulated rig nor the Pi's is built.
        settings: the loop's timing settings as a whole (instead of ``config``'s and the overrides).
    """
    from mpc_throttle.model.presets import preset as preset_params

    base = Path(base_dir) if base_dir is not None else None
    c = config
    if params is None:
        params = (ThrottleParams.from_json(_resolve(c.params, base)) if c.params is not None
                  else preset_params(c.preset or "new"))
    if link is None and c.port is not None and not sim:
        from .link import open_serial

        link = PiLink(open_serial(c.port, c.baudrate))
    rig = None
    if io is not None:
        if calibration is None:
            raise LoopConfigError("build_loop(io=...) needs the sensor calibration of that hardware too")
        cal = calibration
    elif sim:
        from .rig import sim_rig

        rig = sim_rig(sim_params or params, seed=seed, clock=clock, rate_sps=c.rate_sps)
        io, cal = rig.io, rig.calibration
    else:
        from mpc_throttle.model.sensors import Calibration

        from .rig import pi_io

        cal_path = _resolve(c.calibration, base)
        data = read_json_object(cal_path, LoopConfigError, "calibration.json (from deploy-pi calibrate)")
        try:
            cal = Calibration(**data["calibration"])
        except (KeyError, TypeError, ValueError) as exc:
            raise LoopConfigError(f"{cal_path}: not a calibration.json from deploy-pi calibrate "
                                  f"({type(exc).__name__}: {short(str(exc))})") from None
        io, _ = pi_io(pwm=c.pwm, rate_sps=c.rate_sps)
    s_kw: dict[str, Any] = {"realtime_priority": c.rt_priority, "cpu": c.cpu, "lock_memory": c.lock_memory,
                            "mode": c.mode, "telemetry_every": c.telemetry_every, "freeze_gc": freeze_gc,
                            "armed": (link is None) if armed is None else armed,
                            "setpoint_limit": c.setpoint_limit}
    if period_s is not None:
        s_kw["period_s"] = period_s
    if spin_s is not None:
        s_kw["spin_s"] = spin_s
    settings = settings if settings is not None else LoopSettings(**s_kw)
    if safety is None:
        safety = SafetySettings(link_timeout_s=c.link_timeout_ms * 1e-3 if link is not None else None,
                                overrun_s=c.overrun_ms * 1e-3)
    monitor = SafetyMonitor(safety, params.theta_min, params.theta_max)
    if law is None and c.mode == "onboard":
        law = _catalogue_law(c, base)
    estimator = None
    if c.estimator:
        from identification.online import OnlineEstimator

        estimator = OnlineEstimator(params)
    if reference is None and link is None and c.reference != "none":
        reference = reference_profile(c.reference)
    ring = LogRing(log_capacity)
    loop = ControlLoop(io, cal, params, monitor, settings, law=law, reference=reference, link=link, log=ring,
                       on_cycle=on_cycle, clock=clock, sleep=sleep, estimator=estimator)
    return Runtime(config=c, params=params, loop=loop, monitor=monitor, ring=ring, link=link, io=io,
                   calibration=cal, rig=rig, log_path=_resolve(c.log, base), health_path=_resolve(c.health, base))


def _catalogue_law(c: LoopConfig, base: Path | None) -> Any:
    """The catalogue's deployable law; ``mpc`` on the bundle's compiled OSQP C when it is there."""
    from mpc_throttle.control.catalog import pi_law

    if c.c_library is not None:  # given: used, or a clear error (never a silent fallback to Python OSQP)
        if c.controller != "mpc":
            raise LoopConfigError(f"c_library is the generated OSQP library of the online MPC (controller 'mpc'), "
                                  f"the controller is {c.controller!r}: drop --c-library (loop.json: c_library)")
        from .compiled import GeneratedLibraryError, GeneratedMPC

        try:
            return GeneratedMPC(_resolve(c.c_library, base))
        except GeneratedLibraryError as exc:
            raise LoopConfigError(str(exc)) from None
    try:
        return pi_law(c.controller)
    except ImportError as exc:
        raise LoopConfigError(f"controller {c.controller!r} is not available in this install ({exc})") from None
