"""The host side of hardware-in-the-loop (spec §7.1): stream α_ref to the Pi, record the angle.

The host paces itself at the loop rate with absolute deadlines and, every period, sends one frame
and reads whatever telemetry arrived:

* on-board mode (default): a REFERENCE frame with α_ref in % of travel; the Pi runs the controller.
* remote-I/O mode (the spec's original): the host runs the controller on the returned angle and
  sends a PWM frame (−100…100 %); the Pi only does I/O and the safety monitor.

A session starts with ``MODE_*`` then ``CLEAR_FAULTS`` (the explicit arm) and ends with ``STOP``.
:class:`HILResult` holds, per host period, the reference, the last angle and u the Pi reported,
its status bits and the link counters; :meth:`HILResult.figures` gives the tracking figures.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.timing import CONTROL_PERIOD_S

from . import protocol as P
from .link import FdPort

__all__ = ["HILClient", "HILResult", "HILError"]


class HILError(ValueError):
    """A HIL session that cannot run as asked."""


@dataclass
class HILResult:
    """One session, one row per host period (angles in rad, u in %)."""

    t: np.ndarray
    alpha_ref: np.ndarray
    theta: np.ndarray  # last angle reported by the Pi (NaN before the first telemetry)
    u: np.ndarray
    status: np.ndarray
    u_cmd: np.ndarray | None = None  # remote-I/O: the PWM the host sent each period [%]
    telemetry_frames: int = 0
    fault_frames: list[tuple[int, int]] = field(default_factory=list)  # (fault bits, Pi cycle)
    decoder: P.DecoderStats = field(default_factory=P.DecoderStats)
    late_periods: int = 0
    late_s: np.ndarray | None = None  # how late the host began each period [s] (0: on its deadline)

    def on_time(self, periods: int = 0) -> np.ndarray:
        """Host periods begun less than a period late, with the ``periods`` before them too: the
        rows where the host kept the loop's schedule (a host stalled by its machine sends late,
        then catches up back to back: then its period index is no clock)."""
        if self.late_s is None or self.t.size < 2:
            return np.ones(self.t.size, dtype=bool)
        ok = self.late_s < self.t[1] - self.t[0]
        if periods > 0:
            bad = np.concatenate([[0], np.cumsum(~ok)])
            lo = np.maximum(np.arange(ok.size) - periods, 0)
            ok = (bad[np.arange(ok.size) + 1] - bad[lo]) == 0
        return ok

    def figures(self, settle_s: float = 0.0) -> dict[str, float]:
        sel = np.isfinite(self.theta) & (self.t >= settle_s)
        e = np.degrees(self.theta[sel] - self.alpha_ref[sel])
        return {"rms_error_deg": float(np.sqrt(np.mean(e**2))) if e.size else math.nan,
                "max_error_deg": float(np.max(np.abs(e))) if e.size else math.nan,
                "telemetry_frames": self.telemetry_frames, "crc_errors": self.decoder.crc_errors,
                "seq_gaps": self.decoder.seq_gaps, "late_periods": self.late_periods}


class HILClient:
    """Runs HIL sessions over a non-blocking port.

    Args:
        port: the link (:class:`~.link.FdPort`; a UART opened with :func:`~.link.open_serial`).
        params: the throttle (its travel maps angle % ↔ rad, as on the Pi).
        period_s: host period [s] (500 Hz).
    """

    def __init__(self, port: FdPort, params: ThrottleParams, period_s: float = CONTROL_PERIOD_S):
        self.port, self.params, self.period_s = port, params, period_s
        self._span = float(params.theta_max - params.theta_min)
        self._th0 = float(params.theta_min)
        self._seq = 0

    def _send(self, frame: bytes) -> None:
        self.port.write(frame)

    def _next(self) -> int:
        s = self._seq
        self._seq = (s + 1) & 0xFF
        return s

    def pct(self, theta: float) -> float:
        return 100.0 * (theta - self._th0) / self._span

    def rad(self, pct: float) -> float:
        return self._th0 + pct * self._span / 100.0

    def run(self, alpha_ref: np.ndarray, law: Any = None,
            progress: Callable[[float, dict[str, float]], None] | None = None,
            progress_every_s: float = 1.0, realtime_priority: int | None = None) -> HILResult:
        """Stream ``alpha_ref`` [rad, one value per period]; with ``law`` run remote-I/O mode.

        ``realtime_priority`` runs the calling thread SCHED_FIFO for the session (Linux, when
        permitted): in remote-I/O mode the host is part of the control loop.
        """
        rt = False
        if realtime_priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))
                rt = True
            except (OSError, AttributeError):
                rt = False
        try:
            return self._run(alpha_ref, law, progress, progress_every_s)
        finally:
            if rt:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    def _run(self, alpha_ref: np.ndarray, law: Any,
             progress: Callable[[float, dict[str, float]], None] | None, progress_every_s: float) -> HILResult:
        alpha_ref = np.asarray(alpha_ref, dtype=float)
        if alpha_ref.ndim != 1 or alpha_ref.size == 0 or not np.all(np.isfinite(alpha_ref)):
            raise HILError(f"alpha_ref must be a non-empty finite 1-D array [rad], got shape {alpha_ref.shape}")
        n = alpha_ref.size
        T = self.period_s
        theta = np.full(n, math.nan)
        u_rep = np.full(n, math.nan)
        status = np.zeros(n, dtype=np.int64)
        u_cmd = np.full(n, math.nan)
        dec = P.FrameDecoder()
        faults: list[tuple[int, int]] = []
        remote = law is not None
        runner = None
        if remote:  # imported before the link is armed: the first period must not wait for it
            from .loop import make_runner
        self._send(P.encode_command(self._next(), P.Command.MODE_REMOTE_IO if remote else P.Command.MODE_ONBOARD))
        self._send(P.encode_command(self._next(), P.Command.CLEAR_FAULTS))
        y_last, u_last, st_last, n_tel = math.nan, math.nan, 0, 0
        late = 0
        late_s = np.zeros(n)
        t0 = time.perf_counter() + 5 * T
        next_print = progress_every_s
        for k in range(n):
            release = t0 + k * T
            wait = release - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            else:
                late_s[k] = -wait
                if wait < -T:
                    late += 1
            for f in dec.feed(self.port.read()):
                if f.type == P.MsgType.TELEMETRY:
                    a, u_p, st = P.decode_payload(f)
                    y_last, u_last, st_last = self.rad(a), u_p, st
                    n_tel += 1
                elif f.type == P.MsgType.FAULT:
                    faults.append(P.decode_payload(f))
            r = float(alpha_ref[k])
            if remote:
                if runner is None and math.isfinite(y_last):
                    runner = make_runner(law, self.params, y_last, r)
                u_cmd[k] = runner.update(r, y_last) if runner is not None else 0.0
                self._send(P.encode_pwm(self._next(), u_cmd[k]))
            else:
                self._send(P.encode_reference(self._next(), self.pct(r)))
            theta[k], u_rep[k], status[k] = y_last, u_last, st_last
            if progress is not None and k * T >= next_print:
                next_print += progress_every_s
                lo = max(0, k - int(progress_every_s / T))
                seg = np.degrees(theta[lo:k + 1] - alpha_ref[lo:k + 1])
                seg = seg[np.isfinite(seg)]
                progress(k * T, {"ref_deg": math.degrees(r), "theta_deg": math.degrees(y_last),
                                 "u_pct": u_last, "rms_error_deg": float(np.sqrt(np.mean(seg**2))) if seg.size
                                 else math.nan, "frames": n_tel, "crc_errors": dec.stats.crc_errors,
                                 "status": st_last})
        self._send(P.encode_command(self._next(), P.Command.STOP))
        return HILResult(np.arange(n) * T, alpha_ref, theta, u_rep, status, u_cmd if remote else None, n_tel,
                         faults, dec.stats, late, late_s)
