"""``deploy-pi calibrate``: the sensors at the stops, then the identification sweep, to params.json.

1. **Sensors** (spec §3.1: "measure and calibrate [the offsets] before starting any measurements").
   Drive the plate closed (u = −``stop_duty``) and hold it on the stop for ``hold_s``, averaging
   both potentiometers' voltages over the second half of the hold; the same open (+``stop_duty``).
   With the stop angles of the prior parameters, :meth:`Calibration.from_stops` gives each
   sensor's offset and gain (two-point line).  Both sensors must move between the stops and stay
   in the valid voltage range, or calibration stops with the reading that failed.
2. **Identification** (spec ch. 4).  An open-loop triangular duty sweep (default ±40 % over 20 s,
   two periods) through the 500 Hz loop — with the safety monitor and the ring-buffer log — gives
   the ``time_s,u_pct,theta_deg`` log, and the six-region hysteresis method
   (:func:`identification.hysteresis.fit_hysteresis`, with the dynamic terms because such a
   sweep is not quasi-static above limp-home) gives the parameters, K held at the prior's value
   (only torques relative to K are identifiable from (u, θ)).
3. **The limp-home return check** (:mod:`.return_check`) on the identified throttle: coasted from
   above and from below its limp-home region, the plate must be back inside within 1 s.  A
   throttle that fails it (friction above a spring preload: the safe state does not work) is
   refused: :class:`CalibrationError` with the RETURN fault's reason, and no ``params.json``.
4. Write ``params.json`` (ThrottleParams), ``calibration.json`` and the sweep log.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.sensors import Calibration
from mpc_throttle.model.static_map import triangle_sweep
from mpc_throttle.model.timing import CONTROL_PERIOD_S

from .loop import LoopSettings, PiIO
from .return_check import ReturnCheckSettings, return_check
from .safety import Fault, SafetySettings

__all__ = ["CalibrationSettings", "CalibrationError", "calibrate_sensors", "run_sweep", "calibrate", "SweepLaw"]


class CalibrationError(RuntimeError):
    """The rig did not behave as calibration needs (the message has the readings).

    ``fault`` is the safety fault it amounts to (``Fault.RETURN`` for a failed limp-home return
    check), or ``Fault.NONE``."""

    def __init__(self, message: str, fault: Fault = Fault.NONE):
        super().__init__(message)
        self.fault = fault


@dataclass(frozen=True)
class CalibrationSettings:
    """Attributes:
        stop_duty_pct: duty that holds the plate on a stop [%] (above the spring + friction there).
        hold_s: time on each stop [s] (the second half is averaged).
        sweep_amplitude_pct, sweep_period_s, sweep_periods: the triangular sweep.
        v_min_V, v_max_V: valid sensor voltage.
    """

    stop_duty_pct: float = 60.0
    hold_s: float = 0.6
    sweep_amplitude_pct: float = 40.0
    sweep_period_s: float = 20.0
    sweep_periods: float = 2.0
    v_min_V: float = 0.1
    v_max_V: float = 4.95


def _hold(io: PiIO, u: float, hold_s: float, period_s: float, clock: Callable[[], float],
          sleep: Callable[[float], None]) -> tuple[float, float]:
    n = int(round(hold_s / period_s))
    acc1, acc2, m = 0.0, 0.0, 0
    t0 = clock()
    for k in range(n):
        wait = t0 + (k + 1) * period_s - clock()
        if wait > 0:
            sleep(wait)
        io.apply(u)
        v1, v2 = io.read()
        if k >= n // 2:
            acc1, acc2, m = acc1 + v1, acc2 + v2, m + 1
    return acc1 / m, acc2 / m


def calibrate_sensors(io: PiIO, prior: ThrottleParams, s: CalibrationSettings = CalibrationSettings(),
                      period_s: float = CONTROL_PERIOD_S, clock: Callable[[], float] = time.perf_counter,
                      sleep: Callable[[float], None] = time.sleep) -> tuple[Calibration, dict[str, Any]]:
    """Both sensors' offsets and gains from the closed and open stops (io must be started)."""
    try:
        v_closed = _hold(io, -s.stop_duty_pct, s.hold_s, period_s, clock, sleep)
        v_open = _hold(io, s.stop_duty_pct, s.hold_s, period_s, clock, sleep)
    finally:
        io.coast()
    for name, v in (("closed", v_closed), ("open", v_open)):
        for i, vi in enumerate(v, start=1):
            if not s.v_min_V <= vi <= s.v_max_V:
                raise CalibrationError(f"sensor {i} reads {vi:.3f} V at the {name} stop, outside "
                                       f"[{s.v_min_V}, {s.v_max_V}] V: check its wiring and 5 V supply")
    cal = Calibration.from_stops(v_closed, v_open, float(prior.theta_min), float(prior.theta_max))
    return cal, {"v_closed_V": list(v_closed), "v_open_V": list(v_open)}


class SweepLaw:
    """An open-loop 'controller' that plays a duty sequence (one value per period), then holds 0."""

    name = "sweep"

    def __init__(self, u: np.ndarray):
        self.u = [float(x) for x in u]

    def init(self, params: ThrottleParams, y0: float, r0: float) -> int:
        return 0

    def step(self, state: int, r: float, y: float) -> tuple[int, float]:
        return state + 1, (self.u[state] if state < len(self.u) else 0.0)

    def set_params(self, state: int, params: ThrottleParams) -> int:
        return state


def run_sweep(io: PiIO, calibration: Calibration, prior: ThrottleParams, log_path: str,
              s: CalibrationSettings = CalibrationSettings(), settings: LoopSettings = LoopSettings(),
              clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep):
    """The sweep through the loop (safety on, no link); returns the loop statistics."""
    u = triangle_sweep(s.sweep_amplitude_pct, s.sweep_period_s, s.sweep_periods, dt=settings.period_s)
    # The sweep pushes the plate against the stops and away from any reference on purpose: the
    # tracking and stuck checks do not apply (no reference is given to the monitor), the rest does.
    from .runtime import LoopConfig, build_loop

    rt = build_loop(LoopConfig(reference="none", log=log_path), io=io, calibration=calibration, params=prior,
                    law=SweepLaw(u), settings=settings, clock=clock, sleep=sleep,
                    safety=SafetySettings(link_timeout_s=None, v_min_V=s.v_min_V, v_max_V=s.v_max_V))
    stats = rt.run(len(u) * settings.period_s, keep_log_on_fault=False,
                   comments=("deploy-pi calibrate: open-loop triangular sweep",
                             f"amplitude {s.sweep_amplitude_pct} %, period {s.sweep_period_s} s"))
    if not rt.monitor.ok:
        raise CalibrationError(f"the safety monitor stopped the sweep: {rt.monitor.reports}")
    return stats


def calibrate(io: PiIO, prior: ThrottleParams, out_dir: str, s: CalibrationSettings = CalibrationSettings(),
              settings: LoopSettings = LoopSettings(), clock: Callable[[], float] = time.perf_counter,
              sleep: Callable[[float], None] = time.sleep,
              returns: ReturnCheckSettings = ReturnCheckSettings()) -> dict[str, Any]:
    """Sensors, sweep, fit, the limp-home return check; writes params.json, calibration.json and
    sweep.csv into ``out_dir`` (params.json only for a throttle that passes the check)."""
    from identification.hysteresis import fit_hysteresis
    from identification.logs import read_log
    from mpc_throttle.model.files import check_output_paths

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    check_output_paths(params=out / "params.json", calibration=out / "calibration.json", sweep=out / "sweep.csv")
    # the sweep log is made under a temporary name and takes its name with params.json and
    # calibration.json only when the throttle passed: a failed calibration leaves the previous three
    staged = out / f".sweep.{os.getpid()}.partial.csv"
    io.start()
    try:
        cal, readings = calibrate_sensors(io, prior, s, settings.period_s, clock, sleep)
    finally:
        io.close()
    try:
        stats = run_sweep(io, cal, prior, str(staged), s, settings, clock, sleep)
        result = fit_hysteresis(read_log(staged), prior, K=float(prior.K))
        params = result.params
        io.start()
        try:
            check = return_check(io, cal, params, returns, settings.period_s, clock, sleep)
        finally:
            io.close()
        if not check.passed:
            raise CalibrationError(f"{Fault.RETURN.name} fault: {check.detail}; params.json not written",
                                   Fault.RETURN)
        report = {"calibration": asdict(cal), "readings": readings, "method": result.method,
                  "identified": list(result.identified), "sweep_cycles": stats.cycles,
                  "sweep_misses": stats.misses, "theta_lh_deg": math.degrees(float(params.theta_lh)),
                  "Tc_over_K_pct": float(params.T_c / params.K), "return_check": check.sides}
        _write_text(out / "params.json", params.to_json())
        _write_text(out / "calibration.json", json.dumps(report, indent=1) + "\n")
        os.replace(staged, out / "sweep.csv")
    finally:
        if staged.exists():
            staged.unlink()
    return report


def _write_text(path: Path, text: str) -> None:
    """Write to a temporary file beside ``path`` and rename it into place (never half-written)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
