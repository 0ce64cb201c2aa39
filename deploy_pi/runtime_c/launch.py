"""``deploy-pi run --runtime c``: the loop configuration (loop.json) run by the C runtime under
the Python supervisor.

The program comes from the bundle (``lib/rt/``, compiled on the target by ``deploy-pi push``
from the C that ``deploy-pi build`` generated into ``csrc/rt/``), or — outside a bundle — is
generated and compiled once into the user's cache.  ``--sim`` uses the simulated back-end
(``throttle-rt-sim``), otherwise the Raspberry Pi one (``throttle-rt``).
"""

from __future__ import annotations

import math
import os
import signal
import tempfile
from pathlib import Path
from typing import Any

from . import CONTROLLERS, RuntimeError_, build, generate_sources, make_config, pack_params, reference_schedule

__all__ = ["resolve_runtime", "run_c_loop", "runtime_dir", "compile_bundle"]

#: The supervisor's heartbeat older than this latches SUPERVISOR in the loop (it coasts): well above
#: the supervisor's 4 ms period and a Python pause, and with the detection within 100 ms.
SUP_TIMEOUT_S = 0.08
#: With --sim (no motor; a shared development machine may not schedule a normal-priority Python
#: process for tens of ms): 0.5 s.  tests/test_pi_supervisor.py checks the 100 ms coast with 50 ms.
SUP_TIMEOUT_SIM_S = 0.5
#: The loop's heartbeat older than this: the supervisor kills it and coasts the bridge (10 periods;
#: with --sim 0.5 s, for the same reason as above).
LOOP_TIMEOUT_S, LOOP_TIMEOUT_SIM_S = 0.02, 0.5


def resolve_runtime(cfg: Any) -> str | None:
    """The C runtime's controller name for a LoopConfig (``mpc-daqp`` for ``runtime: c-daqp``), or
    None for the Python loop: ``auto`` is the C runtime for the laws it has, on-board."""
    want = getattr(cfg, "runtime", "auto")
    if want == "python":
        return None
    ok = cfg.controller in CONTROLLERS and cfg.mode == "onboard"
    if want in ("c", "c-daqp") and not ok:
        raise RuntimeError_(f"the C runtime runs {sorted(c for c in CONTROLLERS if c != 'mpc-daqp')} on-board; "
                            f"controller {cfg.controller!r} in mode {cfg.mode!r} runs in the Python loop "
                            "(--runtime python)")
    if want == "c-daqp":
        if cfg.controller != "mpc":
            raise RuntimeError_(f"--runtime c-daqp is the online MPC on DAQP; the controller is {cfg.controller!r}")
        return "mpc-daqp"
    return cfg.controller if ok else None


def runtime_dir(base: Path | None) -> Path | None:
    """The bundle's compiled runtime (lib/rt), when there is one."""
    if base is None:
        return None
    d = base / "lib" / "rt"
    return d if d.is_dir() else None


def compile_bundle(bundle: str | os.PathLike[str]) -> list[str]:
    """On the target: gcc the bundle's generated runtime (csrc/rt) into lib/rt — the Pi program and
    library, and the simulated ones (for ``run --sim`` there).  Returns what was built."""
    gen = Path(bundle) / "csrc" / "rt"
    out = Path(bundle) / "lib" / "rt"
    if not (gen / "controller.txt").is_file():
        return []
    built = []
    for hal in ("linux", "sim"):
        built.append(build(gen, out, hal=hal).name)
        built.append(build(gen, out, hal=hal, shared=True).name)
    return built


def _program(controller: str, params: Any, base: Path | None, sim: bool) -> tuple[Path, Path]:
    hal = "sim" if sim else "linux"
    d = runtime_dir(base)
    names = (("throttle-rt-sim" if sim else "throttle-rt"), f"libthrrt-{hal}.so")
    if d is not None and (d / names[0]).exists() and (d / names[1]).exists():
        gen = base / "csrc" / "rt"
        made_for = (gen / "controller.txt").read_text(encoding="utf-8").strip() if gen.is_dir() else controller
        if made_for != controller:
            raise RuntimeError_(f"the bundle's C runtime was built for {made_for!r}, loop.json asks for "
                                f"{controller!r}: rebuild the bundle (deploy-pi build) or use --runtime python")
        return d / names[0], d / names[1]
    return _cached_build(controller, params, hal)


def _cached_build(controller: str, params: Any, hal: str) -> tuple[Path, Path]:
    """Outside a bundle: the runtime generated and built once per (controller, parameters, runtime
    sources) in the user's cache (``$XDG_CACHE_HOME/mpc-throttle/rt``), made in a temporary folder
    beside it and renamed into place."""
    import hashlib
    import shutil

    from . import SOURCE_DIR

    h = hashlib.sha256(controller.encode() + b"\0" + params.to_json().encode())
    for f in sorted(SOURCE_DIR.rglob("*")):
        if f.suffix in (".c", ".h", ".py") and f.is_file():
            h.update(f.name.encode() + f.read_bytes())
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mpc-throttle" / "rt"
    entry = root / f"{controller}-{h.hexdigest()[:16]}"
    names = ("throttle-rt-sim" if hal == "sim" else "throttle-rt", f"libthrrt-{hal}.so")
    if not (entry / names[0]).exists() or not (entry / names[1]).exists():
        root.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(dir=root, prefix=f".{entry.name}-"))
        try:
            if (entry / "gen" / "controller.txt").exists():
                gen = entry / "gen"
                dest = entry
            else:
                gen = generate_sources(controller, params, work / "gen")
                dest = work
            build(gen, dest, hal=hal)
            build(gen, dest, hal=hal, shared=True)
            if dest is work:
                try:
                    work.rename(entry)
                except OSError:  # another run made it meanwhile: use that one
                    pass
        finally:
            if work.exists():
                shutil.rmtree(work, ignore_errors=True)  # our own temporary folder only
    return entry / names[0], entry / names[1]


def _calibration(cfg: Any, base: Path | None, sim: bool) -> Any:
    from mpc_throttle.model.jsonfile import read_json_object
    from mpc_throttle.model.sensors import DEFAULT_SENSORS, Calibration

    if sim:
        return Calibration.of(DEFAULT_SENSORS)  # the simulated rig's (deploy_pi.rig.sim_rig)
    path = cfg.calibration if base is None or os.path.isabs(cfg.calibration) else str(base / cfg.calibration)
    data = read_json_object(path, RuntimeError_, "calibration.json (from deploy-pi calibrate)")
    try:
        return Calibration(**data["calibration"])
    except (KeyError, TypeError, ValueError) as exc:
        raise RuntimeError_(f"{path}: not a calibration.json from deploy-pi calibrate ({type(exc).__name__})") from None


def run_c_loop(cfg: Any, base: Path | None, controller: str, *, sim: bool, seed: int, duration_s: float | None,
               link: Any = None, params: Any = None) -> int:
    """Run ``cfg`` on the C runtime; prints the summary like the Python loop; exit code 0 / 3 (fault)."""
    from deploy_pi.safety import Fault, SafetySettings
    from deploy_pi.supervisor import Supervisor, SupervisorError
    from mpc_throttle.model.params import ThrottleParams
    from mpc_throttle.model.presets import preset

    from . import FAULT_SUPERVISOR

    if params is None:
        if cfg.params is not None:
            p = cfg.params if base is None or os.path.isabs(cfg.params) else str(base / cfg.params)
            params = ThrottleParams.from_json(p)
        else:
            params = preset(cfg.preset or "new")
    if link is None and cfg.port is not None and not sim:
        from deploy_pi.link import PiLink, open_serial

        link = PiLink(open_serial(cfg.port, cfg.baudrate))
    latched = 0
    if cfg.return_check:  # the limp-home return check runs in Python before the C loop opens the hardware
        from deploy_pi.runtime import build_loop

        rt = build_loop(cfg.replace(controller="pid"), base_dir=base, sim=sim, seed=seed, params=params)
        if not rt.check_return():
            latched = int(Fault.RETURN)
    prog, lib = _program(controller, params, base, sim)
    safety = SafetySettings(link_timeout_s=cfg.link_timeout_ms * 1e-3 if link is not None else None,
                            overrun_s=cfg.overrun_ms * 1e-3)
    reference = None if link is not None else reference_schedule(cfg.reference)
    config = make_config(controller, params, _calibration(cfg, base, sim), safety, reference=reference,
                         armed=link is None, sup_timeout_s=SUP_TIMEOUT_SIM_S if sim else SUP_TIMEOUT_S,
                         realtime_priority=cfg.rt_priority,
                         cpu=cfg.cpu, lock_memory=cfg.lock_memory, sim_seed=seed, latched=latched,
                         setpoint_limit=cfg.setpoint_limit)
    estimator = None
    if cfg.estimator:
        from identification.online import OnlineEstimator

        estimator = OnlineEstimator(params)
    resolve = (lambda p: None if p is None or base is None or os.path.isabs(p) else str(base / p))
    log_path = resolve(cfg.log) or cfg.log
    health_path = resolve(cfg.health) or cfg.health
    sup = Supervisor(prog, lib, config, pack_params(controller, params), log_path=log_path,
                     health_path=health_path, link=link, estimator=estimator,
                     repack=lambda p: pack_params(controller, p), law_name=_law_name(controller),
                     comments=(f"controller {cfg.controller}", f"mode {cfg.mode}"),
                     loop_timeout_s=LOOP_TIMEOUT_SIM_S if sim else LOOP_TIMEOUT_S)
    stopping = {"now": False}
    old = signal.signal(signal.SIGTERM, lambda *_: stopping.__setitem__("now", True))
    try:
        sup.start()
        st = sup.run(duration_s, stop=lambda: stopping["now"])
    except SupervisorError as exc:
        raise RuntimeError_(str(exc)) from None
    except KeyboardInterrupt:
        sup.stop()
        st = sup.stats
    finally:
        signal.signal(signal.SIGTERM, old)
    import numpy as np

    j = np.asarray(st.jitter_s) * 1e6
    c = np.asarray(st.compute_s) * 1e6
    q = (lambda a, p: float(np.percentile(a, p)) if a.size else math.nan)
    print(f"deploy-pi run: {st.cycles} cycles [C runtime, {'simulated' if sim else 'Raspberry Pi'} back-end], "
          f"misses {st.misses}, jitter median {q(j, 50):.1f} µs p99 {q(j, 99):.1f} µs max "
          f"{(float(j.max()) if j.size else math.nan):.1f} µs, cycle median {q(c, 50):.1f} µs p99 {q(c, 99):.1f} µs")
    final = getattr(sup, "status_at_stop", {})
    names = [f.name for f in Fault if f and st.faults & f] + (["SUPERVISOR"] if st.faults & FAULT_SUPERVISOR else [])
    for n in names:
        print(f"  fault {n}")
    if st.watchdog_coasts:
        print("  the loop stopped beating or died without coasting: the supervisor coasted the bridge")
    if final and math.isfinite(final.get("theta", math.nan)):
        print(f"  final angle {math.degrees(final['theta']):.2f}°")
    return 0 if st.faults == 0 and st.loop_exit == 0 else 3


def _law_name(controller: str) -> str:
    return {"pid": "PID (C runtime)", "mpc": "MPC (generated OSQP C, C runtime)",
            "mpc-daqp": "MPC (DAQP C, C runtime)", "empc": "eMPC (explicit law C, C runtime)"}[controller]
