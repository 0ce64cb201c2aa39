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

    if name == "mpc" and c_library:
        from .compiled import GeneratedMPC

        return GeneratedMPC(c_library)
    try:
        return pi_law(name)
    except UnknownControllerError as exc:
        raise SystemExit(f"deploy-pi: {exc}") from None
    except ImportError as exc:
        raise SystemExit(f"deploy-pi: controller {name!r} is not available in this install ({exc})") from exc


def reference_profile(spec: str) -> Any:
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
            raise SystemExit(f"deploy-pi: --reference hold:DEG needs a number, got {spec!r}") from None
        return lambda t: v
    raise SystemExit(f"deploy-pi: --reference must be steps, sine or hold:DEG, got {spec!r}")


def _params(path: str | None, preset_name: str | None, base: Path | None = None) -> Any:
    from mpc_throttle.model.params import ThrottleParams
    from mpc_throttle.model.presets import preset

    if path:
        p = Path(path)
        if base is not None and not p.is_absolute():
            p = base / p
        return ThrottleParams.from_json(p)
    return preset(preset_name or "new")


def _cmd_run(a: argparse.Namespace) -> int:
    from .link import PiLink, open_pty_pair, open_serial
    from .loop import ControlLoop, LoopSettings
    from .ring import LogDrain, LogRing
    from .safety import SafetyMonitor, SafetySettings

    cfg: dict[str, Any] = {}
    base = None
    if a.config:
        base = Path(a.config).resolve().parent
        cfg = json.loads(Path(a.config).read_text(encoding="utf-8"))

    def opt(name: str, default: Any) -> Any:
        v = getattr(a, name)
        return v if v is not None else cfg.get(name, default)

    params = _params(opt("params", None), a.preset, base)
    controller = opt("controller", "pid")
    mode = opt("mode", "onboard")
    link = None
    pty_host = None
    if a.pty:
        # The loop takes the master end; the host opens the slave by name (like a USB-UART).
        master, pty_host, name = open_pty_pair()
        print(f"deploy-pi: serving the simulated UART on {name}", flush=True)
        link = PiLink(master)
    elif (a.port or (cfg.get("port") and not a.sim)) and not a.no_link:
        link = PiLink(open_serial(opt("port", "/dev/serial0"), int(opt("baudrate", 115200))))
    if a.sim:
        from .rig import sim_rig

        rig = sim_rig(params, seed=a.seed)
        io, cal = rig.io, rig.calibration
    else:
        from mpc_throttle.model.sensors import Calibration

        from .rig import pi_io

        io, _ = pi_io(pwm=opt("pwm", "hardware"), rate_sps=int(opt("rate_sps", 860)))
        cal_path = Path(opt("calibration", "calibration.json"))
        if base is not None and not cal_path.is_absolute():
            cal_path = base / cal_path
        if not cal_path.exists():
            raise SystemExit(f"deploy-pi: no sensor calibration at {cal_path}; run deploy-pi calibrate first")
        cal = Calibration(**json.loads(cal_path.read_text(encoding="utf-8"))["calibration"])
    settings = LoopSettings(realtime_priority=opt("rt_priority", None), cpu=opt("cpu", None),
                            lock_memory=bool(opt("lock_memory", False)), mode=mode,
                            telemetry_every=int(opt("telemetry_every", 1)), armed=link is None)
    safety = SafetyMonitor(SafetySettings(link_timeout_s=a.link_timeout_ms * 1e-3 if link is not None else None,
                                          overrun_s=a.overrun_ms * 1e-3), params.theta_min, params.theta_max)
    ring = LogRing(1 << 15)
    c_lib = opt("c_library", None)
    if c_lib and base is not None and not os.path.isabs(c_lib):
        c_lib = str(base / c_lib)
    if c_lib and not os.path.exists(c_lib):
        c_lib = None  # not compiled (no gcc on the target): the Python OSQP
    estimator = None
    if opt("estimator", False):
        from identification.online import OnlineEstimator

        estimator = OnlineEstimator(params)
    loop = ControlLoop(io, cal, params, safety, settings,
                       law=make_law(controller, c_lib) if mode == "onboard" else None,
                       reference=None if link is not None else reference_profile(a.reference),
                       link=link, log=ring, estimator=estimator)

    def health() -> dict[str, Any]:
        t = loop.timing
        return {"cycles": t.count, "misses": t.misses, "max_jitter_us": round(t.max_jitter * 1e6, 1),
                "faults": int(safety.latched), "fault_reports": [r.detail for r in safety.reports],
                "armed": loop.armed, "mode": loop.mode, "theta_deg": round(loop.theta / _DEG, 3)
                if math.isfinite(loop.theta) else None, "u_pct": round(loop.u, 3), "controller": controller,
                "law": getattr(loop.law, "name", None),
                "realtime": loop.stats.realtime}

    log_path = opt("log", None)
    health_path = opt("health", None)
    if base is not None:
        log_path = str(base / log_path) if log_path and not os.path.isabs(log_path) else log_path
        health_path = str(base / health_path) if health_path and not os.path.isabs(health_path) else health_path
    drain = LogDrain(ring, log_path, comments=(f"controller {controller}", f"mode {mode}"), health=health,
                     health_path=health_path)
    drain.start()
    signal.signal(signal.SIGTERM, lambda *_: loop.stop())
    try:
        stats = loop.run(a.duration)
    except KeyboardInterrupt:
        loop.stop()
        stats = loop.stats
    finally:
        drain.close()
        if pty_host is not None:
            pty_host.close()
    s = stats.summary()
    print(f"deploy-pi run: {stats.cycles} cycles [{stats.realtime}], misses {stats.misses}, jitter median "
          f"{s['jitter_median_us']:.1f} µs p99 {s['jitter_p99_us']:.1f} µs max {s['jitter_max_us']:.1f} µs, "
          f"compute median {s['compute_median_us']:.1f} µs p99 {s['compute_p99_us']:.1f} µs")
    if safety.reports:
        for r in safety.reports:
            print(f"  fault {r.fault.name} at cycle {r.cycle} ({r.time_s:.3f} s): {r.detail}")
    if math.isfinite(loop.theta):
        print(f"  final angle {loop.theta / _DEG:.2f}°")
    return 0 if safety.ok else 3


def _cmd_hil(a: argparse.Namespace) -> int:
    import numpy as np

    from mpc_throttle.model.timing import CONTROL_PERIOD_S

    from .host import HILClient
    from .link import open_serial

    params = _params(a.params, a.preset)
    data = np.loadtxt(a.reference_csv, delimiter=",", skiprows=1, ndmin=2)
    if data.shape[1] < 2:
        raise SystemExit(f"deploy-pi hil: {a.reference_csv} needs columns time_s,alpha_ref_deg")
    t, ref = data[:, 0], np.radians(data[:, 1])
    ref = np.interp(np.arange(0.0, t[-1], CONTROL_PERIOD_S), t, ref)
    ref = ref[int(round(a.start / CONTROL_PERIOD_S)):]
    if a.duration is not None:
        ref = ref[: int(a.duration / CONTROL_PERIOD_S)]
    if ref.size == 0:
        raise SystemExit("deploy-pi hil: --start/--duration leave no reference samples")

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
        np.savetxt(a.out, np.column_stack([res.t, np.degrees(res.alpha_ref), np.degrees(res.theta), res.u, res.status]),
                   delimiter=",", header="time_s,alpha_ref_deg,theta_deg,u_pct,status", comments="", fmt="%.6g")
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
        fig_.savefig(a.plot, dpi=120)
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
    from .deploy import DeployError, push

    try:
        rep = push(a.bundle, _target(a), use_systemd=not a.no_systemd, start=a.start)
    except DeployError as exc:
        print(f"deploy-pi push: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(rep, indent=1))
    return 0 if rep.get("ok") else 1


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
    r.add_argument("--reference", default="steps", help="without a link: steps, sine or hold:DEG")
    r.add_argument("--log", help="CSV log time_s,u_pct,theta_deg")
    r.add_argument("--health", help="health JSON written every second")
    r.add_argument("--rt-priority", dest="rt_priority", type=int, help="SCHED_FIFO priority (1…99)")
    r.add_argument("--cpu", type=int, help="pin the loop to this CPU")
    r.add_argument("--lock-memory", dest="lock_memory", action="store_true", default=None)
    r.add_argument("--pwm", choices=["hardware", "software"])
    r.add_argument("--rate-sps", dest="rate_sps", type=int, choices=[475, 860])
    r.add_argument("--telemetry-every", dest="telemetry_every", type=int)
    r.add_argument("--overrun-ms", type=float, default=4.0, help="overrun fault threshold [ms]")
    r.add_argument("--link-timeout-ms", type=float, default=100.0,
                   help="host silence that latches a LINK fault while armed [ms]")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--calibration", help="calibration.json (hardware)")
    r.add_argument("--estimator", action="store_true", default=None,
                   help="run the online estimator on the loop and feed the controller (PID)")
    r.add_argument("--c-library", dest="c_library", help="generated MPC library (lib/libthr_mpc.so of a bundle)")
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


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    return int(a.fn(a) or 0)


if __name__ == "__main__":
    sys.exit(main())
