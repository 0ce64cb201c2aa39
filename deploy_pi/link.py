"""The Pi end of the serial link: non-blocking port I/O and the frames' meaning for the loop.

:class:`FdPort` wraps a file descriptor in non-blocking mode — a pyserial port (opened by
:func:`open_serial`, which sets 115200 8N1 through termios) or one end of a pty pair in tests —
so a read on the loop path never waits and a full transmit buffer drops a telemetry frame
(counted) instead of stalling the loop.  :class:`PiLink` polls it once per cycle, decodes frames
(:mod:`.protocol`), keeps the latest reference / PWM, queues commands and parameter updates, and
sends telemetry, heartbeats and fault reports.
"""

from __future__ import annotations

import errno
import math
import os
from collections import deque
from typing import Any

from . import protocol as P

__all__ = ["FdPort", "PiLink", "open_serial", "open_pty_pair", "LinkError", "STATUS_ARMED", "STATUS_ONBOARD",
           "STATUS_MISS", "STATUS_REFUSED"]

STATUS_ARMED = 1 << 15  # telemetry status bit: the loop is driving the motor
STATUS_ONBOARD = 1 << 14  # on-board control mode (clear: remote I/O)
STATUS_MISS = 1 << 13  # the last cycle missed its deadline
STATUS_REFUSED = 1 << 12  # the latest reference was refused (outside the travel or not finite)
# bits 0…11: the latched Fault flags (deploy_pi.safety.Fault)


class LinkError(ValueError):
    """A port that cannot be opened or used."""


class FdPort:
    """Non-blocking byte I/O on a file descriptor (a serial port or a pty)."""

    def __init__(self, fd: int, keep: Any = None):
        self.fd = fd
        self._keep = keep  # e.g. the pyserial object that owns the fd
        os.set_blocking(fd, False)
        self.tx_dropped = 0
        self.closed = False

    def read(self) -> bytes:
        try:
            return os.read(self.fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:  # the other end of a pty went away
                return b""
            raise

    def write(self, data: bytes) -> bool:
        try:
            n = os.write(self.fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            if exc.errno != errno.EIO:  # EIO: no one has the other end of a pty open
                raise
            n = 0
        if n != len(data):
            self.tx_dropped += 1
            return False
        return True

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self._keep is not None:
                self._keep.close()
            else:
                os.close(self.fd)


def open_serial(device: str, baudrate: int = 115200) -> FdPort:
    """Open a UART (8N1) with pyserial and return it as a non-blocking :class:`FdPort`."""
    try:
        import serial
    except ImportError as exc:
        raise LinkError("pyserial is not installed: pip install pyserial") from exc
    try:
        ser = serial.Serial(device, baudrate=baudrate, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                            stopbits=serial.STOPBITS_ONE, timeout=0)
    except serial.SerialException as exc:
        raise LinkError(f"cannot open {device!r} ({exc}); on the Pi the UART is /dev/serial0 (enable it with "
                        "raspi-config → Interface Options → Serial, login shell off)") from exc
    return FdPort(ser.fileno(), keep=ser)


def open_pty_pair() -> tuple[FdPort, FdPort, str]:
    """A pseudo-terminal pair in raw mode (no line discipline, no echo), as a null-modem cable:
    returns (host end, Pi end, the Pi end's device name) — for tests and ``run --sim --pty``."""
    import tty

    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    return FdPort(master), FdPort(slave), os.ttyname(slave)


class PiLink:
    """Frames in and out for the loop.

    Attributes after :meth:`poll`: ``reference_pct`` and ``pwm_pct`` (latest, or None),
    ``commands`` (a deque of :class:`~.protocol.Command`), ``param_updates`` (deque of
    (field index, value)), ``last_rx`` (time of the last good frame).

    A REFERENCE outside [0, 100] % of the travel (or not finite) is refused: ``reference_pct``
    keeps the previous value, ``reference_refused`` counts it and ``reference_refused_latest`` is
    True until an acceptable reference arrives.  (A PWM outside ±100 % is passed on: the monitor's
    OUTPUT check faults on it at once.)
    """

    def __init__(self, port: FdPort):
        self.port = port
        self.decoder = P.FrameDecoder()
        self.reference_pct: float | None = None
        self.reference_refused = 0
        self.reference_refused_latest = False
        self.pwm_pct: float | None = None
        self.pwm_time = -math.inf  # when the latest PWM frame arrived
        self.commands: deque[int] = deque()
        self.param_updates: deque[tuple[int, float]] = deque()
        self.last_rx: float | None = None
        self._seq = 0

    def poll(self, now: float) -> None:
        data = self.port.read()
        if not data:
            return
        for f in self.decoder.feed(data):
            self.last_rx = now
            t = f.type
            if t == P.MsgType.REFERENCE:
                pct = P.decode_payload(f)[0]
                if 0.0 <= pct <= 100.0:  # False for NaN
                    self.reference_pct, self.reference_refused_latest = pct, False
                else:
                    self.reference_refused += 1
                    self.reference_refused_latest = True
            elif t == P.MsgType.PWM:
                self.pwm_pct = P.decode_payload(f)[0]
                self.pwm_time = now
            elif t == P.MsgType.COMMAND:
                self.commands.append(P.decode_payload(f)[0])
            elif t == P.MsgType.PARAM:
                self.param_updates.append(P.decode_payload(f))
            # HEARTBEAT only refreshes last_rx; Pi-side types from the host are ignored.

    def link_age(self, now: float) -> float | None:
        return None if self.last_rx is None else now - self.last_rx

    def _next(self) -> int:
        s = self._seq
        self._seq = (s + 1) & 0xFF
        return s

    def send_telemetry(self, angle_pct: float, u_pct: float, status: int) -> bool:
        return self.port.write(P.encode_telemetry(self._next(), angle_pct, u_pct, status))

    def send_fault(self, faults: int, cycle: int) -> bool:
        return self.port.write(P.encode_fault(self._next(), faults, cycle))

    def send_heartbeat(self, uptime_ms: int) -> bool:
        return self.port.write(P.encode_heartbeat(self._next(), uptime_ms, pi_side=True))
