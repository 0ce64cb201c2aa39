"""The Python supervisor of the C loop: everything that is not on the 2 ms path.

The C runtime (:mod:`deploy_pi.runtime_c`, the program ``throttle-rt``) runs the 500 Hz cycle.
This process creates the shared block (a file under /dev/shm), writes the configuration and the
first parameter set, starts the program on it and then, every few milliseconds:

* beats its heartbeat (the loop latches SUPERVISOR and coasts when the beat is older than
  ``sup_timeout_s``; the loop also gets SIGTERM from the kernel when this process dies, via
  ``PR_SET_PDEATHSIG``, and coasts on its way out);
* watches the loop's heartbeat: older than ``loop_timeout_s`` (SIGKILL, the OOM killer, a hang —
  a hung loop is killed first, so it cannot drive on) or the program gone, it coasts the bridge
  itself (``hal_emergency_coast``: GPIO17/27 requested low and held, the kernel PWM's duty 0 and
  disabled — the PWM keeps its last duty when its user dies);
* drains the log ring into the identification CSV and ``health.json`` (deploy_pi.ring.LogDrain);
* serves the serial link: host references → REF commands (range-checked in the loop),
  CLEAR_FAULTS/STOP → commands, every good frame stamps the link's age for the LINK check;
  FAULT frames on a change and telemetry from the log samples;
* feeds the online estimator with (u, θ) and offers its parameters to the loop through the
  double-buffered parameter block (swapped at a cycle boundary, with the laws' set_params
  semantics: bumpless).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import runtime_c as R

__all__ = ["Supervisor", "SupervisorError", "SupervisorStats", "prepare_runtime"]


class SupervisorError(RuntimeError):
    """The C loop could not be started or supervised (the message says why)."""


@dataclass
class SupervisorStats:
    """What a supervised run saw."""

    cycles: int = 0
    misses: int = 0
    skipped: int = 0
    faults: int = 0
    param_offers: int = 0
    param_swaps: int = 0
    watchdog_coasts: int = 0
    watchdog_coast_ns: int | None = None  # CLOCK_MONOTONIC when the supervisor coasted the bridge
    loop_exit: int | None = None
    samples: int = 0
    jitter_s: list[float] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)


def prepare_runtime(controller: str, params: Any, folder: str | os.PathLike[str], *, hal: str = "sim",
                    law: Any = None, cc: str = "gcc", cflags: tuple[str, ...] = ()) -> tuple[Path, Path]:
    """Generate and build the runtime for ``controller`` into ``folder``: (program, library)."""
    folder = Path(folder)
    gen = R.generate_sources(controller, params, folder / "gen", law=law)
    prog = R.build(gen, folder, hal=hal, cc=cc, cflags=cflags)
    lib = R.build(gen, folder, hal=hal, shared=True, cc=cc, cflags=cflags)
    return prog, lib


def _shm_dir() -> str:
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()


class Supervisor:
    """Start and supervise one C loop.

    Args:
        program: the built ``throttle-rt`` / ``throttle-rt-sim``.
        library: the matching ``libthrrt-*.so`` (ring helpers, emergency coast).
        config: the block's configuration (:func:`deploy_pi.runtime_c.make_config`).
        params: the first parameter set (:func:`deploy_pi.runtime_c.pack_params`).
        loop_timeout_s: the loop's heartbeat older than this → the supervisor coasts the bridge.
        period_s: how often the supervisor runs (heartbeat, rings, link, watchdog).
        log_path, health_path, comments: the identification CSV and health.json.
        link: a :class:`deploy_pi.link.PiLink` to the host, or None.
        estimator: an online estimator (``update(u, θ)`` → new ThrottleParams or None).
        repack: ThrottleParams → parameter set (for the estimator's offers).
        program_args: extra arguments for the program (``--i2c`` …).
        law_name: the law as health.json names it.
    """

    def __init__(self, program: str | os.PathLike[str], library: str | os.PathLike[str], config: R.RtConfig,
                 params: np.ndarray, *, loop_timeout_s: float = 0.02, period_s: float = 0.004,
                 log_path: str | None = None, health_path: str | None = None, comments: tuple[str, ...] = (),
                 link: Any = None, estimator: Any = None, repack: Callable[[Any], np.ndarray] | None = None,
                 program_args: tuple[str, ...] = (), name: str = "throttle", law_name: str | None = None):
        if not (config.period_s <= loop_timeout_s <= 1.0):
            raise SupervisorError(f"loop_timeout_s must be one loop period…1 s, got {loop_timeout_s!r}")
        if config.sup_timeout_s > 0 and not period_s < config.sup_timeout_s / 2:
            raise SupervisorError(f"the supervisor period ({period_s} s) must be well below the loop's "
                                  f"supervisor timeout ({config.sup_timeout_s} s)")
        self.program, self.config, self.params0 = os.fspath(program), config, np.asarray(params, dtype=float)
        self.lib = R.load_library(library)
        self.loop_timeout_s, self.period_s = loop_timeout_s, period_s
        self.link, self.estimator, self.repack = link, estimator, repack
        self.program_args = tuple(program_args)
        self.stats = SupervisorStats()
        self.controller = {v: k for k, v in R.CONTROLLERS.items()}.get(config.controller, str(config.controller))
        self.law_name = law_name or f"{self.controller} (C runtime)"
        self.block: R.SharedBlock | None = None
        self.proc: subprocess.Popen[bytes] | None = None
        self._path = os.path.join(_shm_dir(), f"{name}-{os.getpid()}-{time.monotonic_ns()}.rt")
        self._pending: np.ndarray | None = None
        self._fault_sent = 0
        self._quit_sent = False
        self._coasted = False
        self._last_sample: Any = None
        self._drain: Any = None
        self._ring: Any = None
        if log_path is not None or health_path is not None:
            from .ring import LogDrain, LogRing

            self._ring = LogRing(1 << 15)
            self._drain = LogDrain(self._ring, log_path, comments=comments, health=self.health,
                                   health_path=health_path)

    # ------------------------------------------------------------------ lifecycle
    def start(self, startup_timeout_s: float = 5.0) -> None:
        """Create the block, start the program, wait for its first heartbeat."""
        self.block = R.SharedBlock(self.lib, self._path)
        self.block.init(self.config, self.params0)
        self.block.beat()
        try:
            self.proc = subprocess.Popen([self.program, self._path, *self.program_args], stdin=subprocess.DEVNULL,
                                         stderr=subprocess.PIPE)
        except OSError as exc:
            raise SupervisorError(f"cannot start {self.program}: {exc.strerror}") from None
        if self._drain is not None:
            self._drain.start()
        deadline = time.monotonic() + startup_timeout_s
        while self.block.loop_beat_ns() == 0:
            self.block.beat()
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode(errors="replace").strip() if self.proc.stderr else ""
                self.stop()
                raise SupervisorError(f"the C loop exited with {self.proc.returncode} before its first cycle: "
                                      f"{err.splitlines()[-1] if err else 'no message'}")
            if time.monotonic() > deadline:
                self.stop()
                raise SupervisorError(f"the C loop gave no heartbeat within {startup_timeout_s} s")
            time.sleep(0.001)

    def poll(self) -> bool:
        """One supervision step; False once the loop has ended."""
        blk = self.block
        if blk is None or self.proc is None:
            return False
        blk.beat()
        now = time.monotonic_ns()
        samples = blk.pop_log()
        self._consume(samples)
        if self.link is not None:
            self._serve_link(now)
        if self._pending is not None and blk.offer_params(self._pending):
            self._pending = None
            self.stats.param_offers += 1
        exited = self.proc.poll() is not None
        beat = blk.loop_beat_ns()
        stale = beat != 0 and now - beat > self.loop_timeout_s * 1e9
        if stale and not exited:  # hung (or starved): it must not drive on after the coast below
            self.proc.kill()
            self.proc.wait()
            exited = True
        if (stale or exited) and not self._coasted:
            st = blk.status()
            if not (exited and self._quit_sent and int(st["state"]) & R.STATE["exited"]):
                self.coast_bridge()
        if exited:
            self.stats.loop_exit = self.proc.returncode
        return not exited

    def coast_bridge(self) -> None:
        """The loop stopped without coasting: coast the bridge from here (once)."""
        if self.block is None:
            return
        self.block.emergency_coast()
        self._coasted = True
        self.stats.watchdog_coasts += 1
        self.stats.watchdog_coast_ns = time.monotonic_ns()

    def offer_params(self, params: np.ndarray) -> None:
        """Queue a parameter set; it is published as soon as the loop took the previous one."""
        self._pending = np.asarray(params, dtype=float)

    def run(self, duration_s: float | None = None, stop: Callable[[], bool] | None = None) -> SupervisorStats:
        """Supervise until ``duration_s`` elapsed, ``stop()`` is true or the loop ends; then stop."""
        t_end = None if duration_s is None else time.monotonic() + duration_s
        try:
            while self.poll():
                if (t_end is not None and time.monotonic() >= t_end) or (stop is not None and stop()):
                    break
                time.sleep(self.period_s)
        finally:
            self.stop()
        return self.stats

    def stop(self, timeout_s: float = 2.0) -> None:
        """QUIT the loop (it coasts and exits), or SIGTERM/SIGKILL it; coast; remove the block."""
        blk, proc = self.block, self.proc
        if proc is not None and proc.poll() is None and blk is not None:
            self._quit_sent = blk.push_cmd("quit")
            t_end = time.monotonic() + timeout_s
            while proc.poll() is None and time.monotonic() < t_end:
                blk.beat()
                time.sleep(0.005)
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        if blk is not None:
            self._consume(blk.pop_log())
            st = blk.status()
            self.stats.misses, self.stats.skipped = int(st["misses"]), int(st["skipped"])
            self.stats.cycles = int(st["cycles_run"])
            self.stats.faults, self.stats.param_swaps = int(st["fault"]), int(st["param_swaps"])
            if not int(st["state"]) & R.STATE["exited"] and not self._coasted:
                self.coast_bridge()  # it did not get to its own coast
        if proc is not None:
            self.stats.loop_exit = proc.returncode
            if proc.stderr is not None:
                proc.stderr.close()
        if self._drain is not None:
            self._drain.close()
            self._drain = None
        if blk is not None:
            self.status_at_stop = blk.status()
            blk.close()
            self.block = None
            try:
                os.unlink(self._path)
            except FileNotFoundError:
                pass

    # ------------------------------------------------------------------ work
    def _consume(self, samples: list[Any]) -> None:
        if not samples:
            return
        self.stats.samples += len(samples)
        if len(self.stats.jitter_s) < 1_000_000:
            self.stats.jitter_s.extend(s.late_s for s in samples)
            self.stats.compute_s.extend(s.compute_s for s in samples)
        for s in samples:
            if self._ring is not None:
                self._ring.push(s.t, s.u, s.theta)
            if self.estimator is not None and s.fault == 0 and s.flags & R.STATE["armed"] and math.isfinite(s.theta):
                new = self.estimator.update(s.u, s.theta)
                if new is not None and self.repack is not None:
                    self.offer_params(self.repack(new))
        self._last_sample = samples[-1]

    def _serve_link(self, now_ns: int) -> None:
        from .protocol import Command

        blk, link = self.block, self.link
        before = link.last_rx
        link.poll(now_ns * 1e-9)
        if link.last_rx != before:  # a good frame: the loop's LINK check measures from here
            blk.link_frame(now_ns)
        if link.reference_pct is not None:
            span = self.config.theta_max - self.config.theta_min
            blk.push_cmd("ref", self.config.theta_min + link.reference_pct * span / 100.0)
            link.reference_pct = None
        while link.commands:
            c = link.commands.popleft()
            if c == Command.CLEAR_FAULTS:
                blk.push_cmd("clear")
            elif c == Command.STOP:
                blk.push_cmd("stop")
        st = blk.status()
        fault = int(st["fault"])
        if fault != self._fault_sent:
            link.send_fault(fault & 0xFFF, int(st["cycle"]))
            self._fault_sent = fault
        s = self._last_sample
        if s is not None and math.isfinite(s.theta):
            span = self.config.theta_max - self.config.theta_min
            link.send_telemetry((s.theta - self.config.theta_min) * 100.0 / span, s.u, fault & 0xFFF)

    def health(self) -> dict[str, Any]:
        blk = self.block
        if blk is None:
            return {}
        st = blk.status()
        from .safety import Fault

        fault = int(st["fault"])
        names = [f.name for f in Fault if f and fault & f] + (["SUPERVISOR"] if fault & R.FAULT_SUPERVISOR else [])
        return {"runtime": "c", "controller": "mpc" if self.controller == "mpc-daqp" else self.controller,
                "law": self.law_name, "cycles": int(st["cycles_run"]), "misses": int(st["misses"]), "faults": fault,
                "fault_names": names, "armed": bool(int(st["state"]) & R.STATE["armed"] and fault == 0),
                "theta_deg": round(math.degrees(st["theta"]), 3) if math.isfinite(st["theta"]) else None,
                "u_pct": round(st["u"], 3), "param_swaps": int(st["param_swaps"]),
                "refused_references": int(st["refused"]), "adc_retries": int(st["adc_retries"]),
                "watchdog_coasts": self.stats.watchdog_coasts}

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid
