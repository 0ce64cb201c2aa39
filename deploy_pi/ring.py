"""Ring buffers between the loop thread and the rest: the (t, u, θ) log and the timing statistics.

The loop thread only stores floats into preallocated ``array('d')`` slots and bumps an integer
(one producer, one consumer; under the GIL an int store is atomic, and the writer reads the
counter before the slots), so logging costs the loop well under a microsecond and never touches
the disk.  :class:`LogDrain` is the consumer thread: every ``interval_s`` it copies the new rows
into the identification CSV (``time_s,u_pct,theta_deg`` through
:class:`identification.logs.LogWriter`) and, optionally, writes a health snapshot as JSON.
If the writer falls a whole ring behind, the overwritten rows are counted in ``dropped``.
"""

from __future__ import annotations

import json
import os
import threading
from array import array
from collections.abc import Callable
from typing import Any

__all__ = ["LogRing", "StatsRing", "LogDrain"]


class LogRing:
    """Preallocated ring of (t [s], u [%], θ [rad]) rows."""

    def __init__(self, capacity: int = 1 << 15):
        if capacity < 16:
            raise ValueError(f"ring capacity must be ≥ 16 rows, got {capacity!r}")
        self.capacity = capacity
        self.t = array("d", bytes(8 * capacity))
        self.u = array("d", bytes(8 * capacity))
        self.y = array("d", bytes(8 * capacity))
        self.head = 0  # rows ever pushed
        self.tail = 0  # rows ever consumed (or dropped)
        self.dropped = 0

    def push(self, t: float, u: float, y: float) -> None:
        i = self.head % self.capacity
        self.t[i], self.u[i], self.y[i] = t, u, y
        self.head += 1

    def drain(self) -> list[tuple[float, float, float]]:
        """Rows pushed since the last drain (the consumer side)."""
        head = self.head
        if head - self.tail > self.capacity:
            self.dropped += head - self.tail - self.capacity
            self.tail = head - self.capacity
        c = self.capacity
        rows = [(self.t[i % c], self.u[i % c], self.y[i % c]) for i in range(self.tail, head)]
        self.tail = head
        return rows


class StatsRing:
    """Per-cycle release jitter and compute time [s] of the last ``capacity`` cycles, and counters."""

    def __init__(self, capacity: int = 1 << 16):
        self.capacity = capacity
        self.j = array("d", bytes(8 * capacity))
        self.c = array("d", bytes(8 * capacity))
        self.count = 0
        self.misses = 0
        self.last_miss = False
        self.max_jitter = 0.0

    def push(self, jitter: float, compute: float, miss: bool) -> None:
        i = self.count % self.capacity
        self.j[i], self.c[i] = jitter, compute
        self.count += 1
        self.last_miss = miss
        if miss:
            self.misses += 1
        if jitter > self.max_jitter:
            self.max_jitter = jitter

    def _window(self, a: array) -> list[float]:
        n = min(self.count, self.capacity)
        if self.count <= self.capacity:
            return list(a[:n])
        i = self.count % self.capacity
        return list(a[i:]) + list(a[:i])

    def jitter(self) -> list[float]:
        return self._window(self.j)

    def compute(self) -> list[float]:
        return self._window(self.c)


class LogDrain(threading.Thread):
    """The consumer thread: ring → CSV, and a health JSON every second.

    Args:
        ring: the loop's log ring.
        path: CSV path (``time_s,u_pct,theta_deg``), or None to only drain.
        comments: ``#`` lines for the CSV head (controller, preset, calibration).
        health: callable returning a JSON-able dict, written atomically to ``health_path``.
        interval_s: how often to drain.
    """

    def __init__(self, ring: LogRing, path: str | None = None, comments: tuple[str, ...] = (),
                 health: Callable[[], dict[str, Any]] | None = None, health_path: str | None = None,
                 interval_s: float = 0.1):
        super().__init__(name="throttle-log", daemon=True)
        self.ring, self.health, self.health_path, self.interval_s = ring, health, health_path, interval_s
        self._writer: Any = None
        self.path = path
        self._tmp: str | None = None
        if path is not None:
            import tempfile

            from identification.logs import LogWriter
            from mpc_throttle.model.files import check_output_path

            p = check_output_path(path, "log")
            if health_path is not None:
                check_output_path(health_path, "health file")
            # the log grows in a temporary file beside it and takes its name when the run ends, so
            # a previous run's log is never truncated by a run that then fails
            fd, self._tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".partial.csv")
            os.close(fd)
            self._writer = LogWriter(self._tmp, comments=comments, flush_every=1000)
        self._halt = threading.Event()
        self.rows = 0

    def _drain_once(self) -> None:
        rows = self.ring.drain()
        self.rows += len(rows)
        if self._writer is not None:
            for t, u, y in rows:
                self._writer.write(t, u, y)
            self._writer.flush()

    def _write_health(self) -> None:
        if self.health is None or self.health_path is None:
            return
        tmp = self.health_path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(self.health(), fh)
        os.replace(tmp, self.health_path)

    def run(self) -> None:
        ticks = 0
        while not self._halt.wait(self.interval_s):
            self._drain_once()
            ticks += 1
            if ticks % max(int(round(1.0 / self.interval_s)), 1) == 0:
                self._write_health()
        self._drain_once()
        self._write_health()
        self._finish()

    _discarding = False

    def _finish(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
            if self._discarding:
                os.unlink(self._tmp)
            else:
                os.replace(self._tmp, self.path)

    def discard(self) -> None:
        """Stop and drop the log written so far (the previous file at ``path`` stays)."""
        self._discarding = True
        self._halt.set()
        if self.is_alive():
            self.join()
        else:
            self._finish()

    def close(self) -> None:
        """Stop, drain what is left and close the file (it takes its name now)."""
        self._halt.set()
        if self.is_alive():
            self.join()
        else:
            self._drain_once()
            self._finish()
