"""``deploy-pi``: run the loop (on the Pi or ``--sim``), HIL from the host, calibrate, build, push, status.

    deploy-pi run --sim --controller pid --duration 10          # simulated hardware, real time
    deploy-pi run --sim --pty                                   # ... serving a pty as its UART
    deploy-pi run --config ~/mpc-throttle/loop.json             # on the Pi (what the service runs)
    deploy-pi hil --port /dev/ttyUSB0 --reference-csv wltc.csv  # host: stream α_ref, record θ
    deploy-pi calibrate [--sim] --out cal/                      # sensors at the stops + sweep → params.json
    deploy-pi build --controller mpc --params params.json       # bundle (+ generated C)
    deploy-pi push pi@raspberrypi --identity ~/.ssh/id_ed25519  # copy, venv, gcc, systemd unit
    deploy-pi status pi@raspberrypi
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from pathlib import Path
from typing import Any

from mpc_throttle.control.catalog import controller_names

__all__ = ["main", "make_law", "reference_profile"]

_DEG = math.pi / 180.0


def make_law(name: str, c_library: str | None = None) -> Any:
    """The deployable law of a catalogue controller (:mod:`mpc_throttle.control.catalog`); ``mpc``
    with ``c_library`` (the bundle's compiled ``lib/libthr_mpc.so``) solves its QP in the generated C."""
    from mpc_throttle.control.catalog import UnknownControllerError, pi_law

    if c_library is not None:
        from .compiled import GeneratedMPC

        if name != "mpc":
            raise SystemExit(f"deploy-pi: a generated MPC library is for the controller 'mpc', not {name!r}")
        return GeneratedMPC(c_library)
    try:
        return pi_law(name)
    except UnknownControllerError as exc:
        raise SystemExit(f"deploy-pi: {exc}") from None
    except ImportError as exc:
        raise SystemExit(f"deploy-pi: controller {name!r} is not available in this install ({exc})") from exc


def reference_profile(spec: str) -> Any:
    """r(t) [rad] from ``steps``, ``sine`` or ``hold:DEG`` (:func:`deploy_pi.runtime.reference_profile`)."""
    from .runtime import reference_profile as profile

    return profile(spec)


def _params(path: str | None, preset_name: str | None, base: Path | None = None) -> Any:
    from mpc_throttle.model.params import ThrottleParams
    from mpc_throttle.model.presets import preset

    if path:
        p = Path(path)
        if base is not None and not p.is_absolute():
            p = base / p
        return ThrottleParams.from_json(p)
    return preset(preset_name or "new")


def _abs(path: str | None) -> str | None:
    """A path given on the command line is relative to the working directory (loop.json's are
    relative to its own directory)."""
    return None if path is None else os.path.abspath(path)


def _cmd_run(a: argparse.Namespace) -> int:
    import dataclasses

    from .link import PiLink, open_pty_pair
    from .runtime import LoopConfig, LoopConfigError, build_loop

    cfg, base = LoopConfig(), None
    if a.config:
        cfg, base = LoopConfig.from_json(a.config), Path(a.config).resolve().parent
    cfg = cfg.replace(controller=a.controller, params=_abs(a.params), preset=a.preset, mode=a.mode, port=a.port,
                      baudrate=a.baudrate, rt_priority=a.rt_priority, cpu=a.cpu, lock_memory=a.lock_memory,
                      pwm=a.pwm, rate_sps=a.rate_sps, telemetry_every=a.telemetry_every, log=_abs(a.log),
                      health=_abs(a.health), calibration=_abs(a.calibration), estimator=a.estimator,
                      c_library=_abs(a.c_library), reference=a.reference, overrun_ms=a.overrun_ms,
                      link_timeout_ms=a.link_timeout_ms, return_check=a.return_check, runtime=a.runtime)
    if a.preset and not a.params:
        cfg = dataclasses.replace(cfg, params=None)  # --preset on the command line wins over loop.json's file
    if a.no_link or (a.sim and not a.port) or a.pty:
        cfg = dataclasses.replace(cfg, port=None)
    link = pty_host = None
    if a.pty:
        # The loop takes the master end; the host opens the slave by name (like a USB-UART).
        master, pty_host, name = open_pty_pair()
        print(f"deploy-pi: serving the simulated UART on {name}", flush=True)
        link = PiLink(master)
    from .runtime_c.launch import resolve_runtime, run_c_loop

    c_law = resolve_runtime(cfg)
    if c_law is not None and a.c_library:
        raise LoopConfigError(f"--c-library is the Python loop's generated OSQP library; the C runtime (--runtime "
                              f"{cfg.runtime} for {cfg.controller!r}) builds its own law: add --runtime python "
                              "to use the library, or drop --c-library")
    if c_law is not None:  # the C runtime under the Python supervisor
        try:
            return run_c_loop(cfg, base, c_law, sim=a.sim, seed=a.seed, duration_s=a.duration, link=link)
        finally:
            if pty_host is not None:
                pty_host.close()
    rt = build_loop(cfg, base_dir=base, sim=a.sim, seed=a.seed, link=link)
    loop, safety = rt.loop, rt.monitor
    signal.signal(signal.SIGTERM, lambda *_: loop.stop())
    try:
        stats = rt.run(a.duration)
    except KeyboardInterrupt:
        loop.stop()
        stats = loop.stats
    finally:
        if pty_host is not None:
            pty_host.close()
    s = stats.summary()
    print(f"deploy-pi run: {stats.cycles} cycles [{stats.realtime}], misses {stats.misses}, jitter median "
          f"{s['jitter_median_us']:.1f} µs p99 {s['jitter_p99_us']:.1f} µs max {s['jitter_max_us']:.1f} µs, "
          f"compute median {s['compute_median_us']:.1f} µs p99 {s['compute_p99_us']:.1f} µs")
    if loop.refused_references or loop.adc_retries:
        print(f"  references refused {loop.refused_references}, sensor reads retried {loop.adc_retries}")
    for r in safety.reports:
        print(f"  fault {r.fault.name} at cycle {r.cycle} ({r.time_s:.3f} s): {r.detail}")
    if math.isfinite(loop.theta):
        print(f"  final angle {loop.theta / _DEG:.2f}°")
    return 0 if safety.ok else 3


def _read_reference_csv(path: str) -> tuple[Any, Any]:
    """(t [s], α_ref [rad]) from a CSV ``time_s,alpha_ref_deg`` (``throttle-bench reference``)."""
    import csv

    import numpy as np

    from .host import HILError

    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise HILError(f"{path}: cannot read the reference CSV ({exc.strerror or exc})") from None
    try:
        lines = raw.decode("utf-8-sig").splitlines()
    except UnicodeDecodeError as exc:
        raise HILError(f"{path}: not UTF-8 text (byte 0x{raw[exc.start]:02X} at offset {exc.start}); "
                       "save the reference as a UTF-8 CSV time_s,alpha_ref_deg") from None
    rows = [r for r in csv.reader(lines) if r and not r[0].lstrip().startswith("#")]
    if not rows or [c.strip() for c in rows[0][:2]] != ["time_s", "alpha_ref_deg"]:
        raise HILError(f"{path}: the header must be time_s,alpha_ref_deg (throttle-bench reference writes it)")
    try:
        data = np.array([[float(r[0]), float(r[1])] for r in rows[1:]], dtype=float).reshape(-1, 2)
    except (ValueError, IndexError):
        raise HILError(f"{path}: every line after the header needs two numbers time_s,alpha_ref_deg") from None
    t = data[:, 0]
    if t.size < 2 or not np.all(np.isfinite(data)) or np.any(np.diff(t) <= 0):
        raise HILError(f"{path}: needs ≥ 2 rows of finite numbers with strictly increasing time_s")
    return t, np.radians(data[:, 1])


def _cmd_hil(a: argparse.Namespace) -> int:
    import numpy as np

    from mpc_throttle.model.files import atomic_output, check_output_paths
    from mpc_throttle.model.timing import CONTROL_PERIOD_S

    from .host import HILClient, HILError
    from .link import open_serial

    check_output_paths(out=a.out, plot=a.plot)  # before the session, not after it
    params = _params(a.params, a.preset)
    t, ref = _read_reference_csv(a.reference_csv)
    ref = np.interp(np.arange(0.0, t[-1], CONTROL_PERIOD_S), t, ref)
    ref = ref[int(round(a.start / CONTROL_PERIOD_S)):]
    if a.duration is not None:
        ref = ref[: int(a.duration / CONTROL_PERIOD_S)]
    if ref.size == 0:
        raise HILError("--start/--duration leave no reference samples")

    def progress(t: float, f: dict[str, float]) -> None:
        print(f"t {t:7.1f} s  ref {f['ref_deg']:6.2f}°  θ {f['theta_deg']:6.2f}°  u {f['u_pct']:7.2f} %  "
              f"RMS(1 s) {f['rms_error_deg']:.3f}°  frames {f['frames']}  crc errors {f['crc_errors']}  "
              f"status 0x{f['status']:04X}", flush=True)

    port = open_serial(a.port, a.baudrate)
    try:
        res = HILClient(port, params).run(ref, law=make_law(a.controller) if a.remote else None,
                                          progress=progress, realtime_priority=a.rt_priority)
    finally:
        port.close()
    fig = res.figures()
    print("deploy-pi hil: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in fig.items()))
    if a.out:
        with atomic_output(a.out) as tmp:
            cols = [res.t, np.degrees(res.alpha_ref), np.degrees(res.theta), res.u, res.status, 1e3 * res.late_s]
            np.savetxt(tmp, np.column_stack(cols), delimiter=",", comments="", fmt="%.6g",
                       header="time_s,alpha_ref_deg,theta_deg,u_pct,status,host_late_ms")
    if a.plot:
        import matplotlib.pyplot as plt

        fig_, ax = plt.subplots(2, 1, sharex=True, figsize=(10, 6))
        ax[0].plot(res.t, np.degrees(res.alpha_ref), label="α_ref")
        ax[0].plot(res.t, np.degrees(res.theta), label="θ (Pi)")
        ax[0].set_ylabel("angle [°]")
        ax[0].legend()
        ax[1].plot(res.t, res.u)
        ax[1].set_ylabel("u [%]")
        ax[1].set_xlabel("t [s]")
        with atomic_output(a.plot) as tmp:
            fig_.savefig(tmp, dpi=120)
    return 0


def _cmd_calibrate(a: argparse.Namespace) -> int:
    from mpc_throttle.model.presets import load_throttle

    from .calibrate import CalibrationError, CalibrationSettings, calibrate
    from .loop import LoopSettings

    prior = _params(a.params, a.preset)
    s = CalibrationSettings(sweep_period_s=a.sweep_period, sweep_periods=a.sweep_periods)
    if a.sim:
        import time

        from .rig import sim_rig
        from .sim import VirtualClock

        # a simulated calibration runs on virtual time (seconds, not the sweep's minute) unless --realtime
        clock: Any = time.perf_counter if a.realtime else VirtualClock()
        sleep = time.sleep if a.realtime else clock.sleep
        io = sim_rig(load_throttle(a.sim_preset), seed=a.seed, clock=clock).io
        settings = LoopSettings(realtime_priority=a.rt_priority) if a.realtime else LoopSettings(spin_s=0.0)
        run = lambda: calibrate(io, prior, a.out, s, settings, clock=clock, sleep=sleep)  # noqa: E731
    else:
        from .rig import pi_io

        io, _ = pi_io(pwm=a.pwm)
        run = lambda: calibrate(io, prior, a.out, s, LoopSettings(realtime_priority=a.rt_priority))  # noqa: E731
    try:
        rep = run()
    except CalibrationError as exc:
        print(f"deploy-pi calibrate: {exc}", file=sys.stderr)
        return 3
    print(json.dumps(rep, indent=1))
    print(f"deploy-pi calibrate: wrote {Path(a.out) / 'params.json'}")
    return 0


def _target(a: argparse.Namespace) -> Any:
    from .deploy import SSHTarget

    user, _, host = a.host.rpartition("@")
    return SSHTarget(host=host, user=user or None, port=a.ssh_port, identity=a.identity,
                     known_hosts=a.known_hosts, directory=a.dir, python=a.remote_python)


def _cmd_build(a: argparse.Namespace) -> int:
    from .deploy import build_bundle

    cfg = {"mode": a.mode}
    tar = build_bundle(a.out, _params(a.params, a.preset), a.controller, cfg)
    print(f"deploy-pi build: {tar}")
    return 0


def _cmd_push(a: argparse.Namespace) -> int:
    from .deploy import DeployError, check_bundle_tarball, push

    check_bundle_tarball(a.bundle)  # a bad --bundle or target is bad input (exit 2), before any ssh
    target = _target(a)
    try:
        rep = push(a.bundle, target, use_systemd=not a.no_systemd, start=a.start)
    except DeployError as exc:
        print(f"deploy-pi push: {exc}", file=sys.stderr)
        return 1
    if not rep.get("ok"):
        fix = f"; run on the Pi: {rep['fix']}" if rep.get("fix") else ""
        print(f"deploy-pi push: {rep.get('step', 'install')}: {rep.get('error', 'failed')}{fix}", file=sys.stderr)
        return 1
    print(json.dumps(rep, indent=1))
    return 0


def _cmd_status(a: argparse.Namespace) -> int:
    from .deploy import remote_status

    rep = remote_status(_target(a))
    print(json.dumps(rep, indent=1))
    return 0 if rep.get("ok") else 1


def _ssh_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("host", help="[user@]host of the Pi")
    p.add_argument("--ssh-port", type=int, default=22)
    p.add_argument("--identity", help="private key file (key authentication only)")
    p.add_argument("--known-hosts", help="known_hosts file holding the Pi's host key (default ~/.ssh/known_hosts)")
    p.add_argument("--dir", default="mpc-throttle", help="target directory (default ~/mpc-throttle)")
    p.add_argument("--remote-python", default="python3", help="the Pi's Python 3 (default python3)")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="deploy-pi", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("run", help="run the 500 Hz loop (on the Pi, or --sim)")
    r.add_argument("--sim", action="store_true", help="simulated hardware (plant + fake ADS1115/GPIO) in real time")
    r.add_argument("--config", help="loop.json from a bundle (its values are the defaults)")
    r.add_argument("--controller", choices=controller_names())
    r.add_argument("--params", help="params.json")
    r.add_argument("--preset", default=None, help="parameter preset when no --params (default new)")
    r.add_argument("--mode", choices=["onboard", "remote"])
    r.add_argument("--port", help="UART device (host link), e.g. /dev/serial0")
    r.add_argument("--baudrate", type=int)
    r.add_argument("--no-link", action="store_true", help="ignore the port in --config")
    r.add_argument("--pty", action="store_true", help="serve a pseudo-terminal as the UART (prints its name)")
    r.add_argument("--duration", type=float, default=None, help="seconds (default: until Ctrl-C / SIGTERM)")
    r.add_argument("--reference", default=None, help="without a link: steps (default), sine or hold:DEG")
    r.add_argument("--log", help="CSV log time_s,u_pct,theta_deg")
    r.add_argument("--health", help="health JSON written every second")
    r.add_argument("--rt-priority", dest="rt_priority", type=int, help="SCHED_FIFO priority (1…99)")
    r.add_argument("--cpu", type=int, help="pin the loop to this CPU")
    r.add_argument("--lock-memory", dest="lock_memory", action="store_true", default=None)
    r.add_argument("--pwm", choices=["hardware", "software"])
    r.add_argument("--rate-sps", dest="rate_sps", type=int, choices=[475, 860])
    r.add_argument("--telemetry-every", dest="telemetry_every", type=int)
    r.add_argument("--overrun-ms", type=float, default=None, help="overrun fault threshold [ms] (default 4)")
    r.add_argument("--link-timeout-ms", type=float, default=None,
                   help="host silence that latches a LINK fault while armed [ms] (default 100)")
    r.add_argument("--return-check", dest="return_check", action="store_true", default=None,
                   help="run the limp-home return check before arming (a failure latches RETURN)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--calibration", help="calibration.json (hardware)")
    r.add_argument("--estimator", action="store_true", default=None,
                   help="run the online estimator on the loop and feed the controller (PID)")
    r.add_argument("--c-library", dest="c_library", help="generated MPC library (lib/libthr_mpc.so of a bundle)")
    r.add_argument("--runtime", choices=["auto", "c", "c-daqp", "python"], default=None,
                   help="the C runtime (default for pid, mpc, empc on-board; c-daqp: the MPC on DAQP) or the "
                        "Python loop (reference and fallback)")
    r.set_defaults(fn=_cmd_run)

    h = sub.add_parser("hil", help="host side: stream a drive cycle's α_ref to the Pi, record the angle")
    h.add_argument("--port", required=True)
    h.add_argument("--baudrate", type=int, default=115200)
    h.add_argument("--reference-csv", required=True,
                   help="a CSV time_s,alpha_ref_deg (a drive cycle's: throttle-bench reference --cycle WLTC)")
    h.add_argument("--start", type=float, default=0.0, help="start this far into the reference [s]")
    h.add_argument("--duration", type=float, help="only this many seconds")
    h.add_argument("--params", help="params.json (its travel maps %% ↔ angle)")
    h.add_argument("--preset", default=None)
    h.add_argument("--remote", action="store_true", help="remote-I/O mode: the host runs --controller, sends PWM")
    h.add_argument("--controller", default="pid", choices=controller_names())
    h.add_argument("--out", help="CSV of the session")
    h.add_argument("--rt-priority", type=int, default=None, help="run the host loop SCHED_FIFO (Linux)")
    h.add_argument("--plot", help="PNG of reference, angle and u")
    h.set_defaults(fn=_cmd_hil)

    c = sub.add_parser("calibrate", help="sensor offsets/gains at the stops, identification sweep → params.json")
    c.add_argument("--sim", action="store_true")
    c.add_argument("--sim-preset", default="aged_350k",
                   help="the simulated throttle: a preset name or a params .json file (default aged_350k)")
    c.add_argument("--params", help="prior params.json")
    c.add_argument("--preset", default=None, help="prior preset (default new)")
    c.add_argument("--out", default=".", help="output directory")
    c.add_argument("--pwm", default="hardware", choices=["hardware", "software"])
    c.add_argument("--sweep-period", type=float, default=20.0)
    c.add_argument("--sweep-periods", type=float, default=2.0)
    c.add_argument("--rt-priority", type=int, default=None)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--realtime", action="store_true", help="with --sim: run in real time, not virtual time")
    c.set_defaults(fn=_cmd_calibrate)

    b = sub.add_parser("build", help="bundle loop, controller, its C code and parameters")
    b.add_argument("--controller", default="pid", choices=controller_names())
    b.add_argument("--params", help="params.json (default: --preset)")
    b.add_argument("--preset", default=None)
    b.add_argument("--mode", default="onboard", choices=["onboard", "remote"])
    b.add_argument("--out", default="build/deploy-pi", help="bundle directory (tarball beside it)")
    b.set_defaults(fn=_cmd_build)

    p = sub.add_parser("push", help="copy a bundle over ssh, install it, start the service")
    _ssh_args(p)
    p.add_argument("--bundle", default="build/deploy-pi.tar.gz")
    p.add_argument("--no-systemd", action="store_true", help="do not install the systemd unit")
    p.add_argument("--start", action="store_true", help="without systemd: start the loop detached")
    p.set_defaults(fn=_cmd_push)

    s = sub.add_parser("status", help="health of the loop on the Pi")
    _ssh_args(s)
    s.set_defaults(fn=_cmd_status)
    return ap


def _input_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean bad input (a file, an argument, the hardware not there): one line, exit 2."""
    from mpc_throttle.control.catalog import UnknownControllerError
    from mpc_throttle.model.params import ParameterError

    from .ads1115 import ADCConfigError, HardwareUnavailable
    from .compiled import GeneratedLibraryError
    from .deploy import DeployError
    from .hbridge import BridgeError
    from .host import HILError
    from .link import LinkError
    from .loop import LoopError
    from .runtime import LoopConfigError
    from .runtime_c import RuntimeError_ as CRuntimeError
    from .safety import SafetyError

    return (GeneratedLibraryError, ParameterError, LoopConfigError, LoopError, SafetyError, LinkError, DeployError,
            HILError, UnknownControllerError, ADCConfigError, HardwareUnavailable, BridgeError, OSError, CRuntimeError)


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    try:
        return int(a.fn(a) or 0)
    except _input_errors() as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        if len(text) > 400:
            text = text[:399] + "…"
        print(f"deploy-pi {a.cmd}: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
