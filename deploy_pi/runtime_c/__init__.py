"""The C runtime of the 500 Hz loop: sources, code generation, gcc build, the shared block.

The loop's C (this folder, shipped as package data) is one small program, ``throttle-rt``:

* ``rt.h`` — the shared block between the loop and its Python supervisor (configuration,
  heartbeats, status, log and command rings, the double-buffered parameter block);
* ``hal.h`` — the hardware seam, with ``hal_sim.c`` (the exact plant, ADS1115 codes, bridge pins)
  and ``hal_linux.c`` (i2c-dev ``I2C_RDWR``, sysfs PWM on GPIO18, GPIO17/27 by the uAPI v2);
* ``hal_options.c`` — the options both back-ends start from (the Pi wiring);
* ``safety.c`` — deploy_pi/safety.py's monitor; ``rt_core.c`` — one cycle of deploy_pi/loop.py;
  ``loop.c`` — absolute deadlines; ``main.c`` — the program, signals, SCHED_FIFO, mlockall;
* ``ctrl_pid.c`` / ``ctrl_mpc.c`` — the law around its generated C; ``daqp/`` — DAQP 0.11.0's C
  (MIT licence, ``daqp/LICENSE``), the second online QP back-end.

:mod:`.generate` writes the controller's generated C for one parameter set
(:func:`generate_sources`) and the parameter set the C law reads (:func:`pack_params`);
:func:`build` runs gcc (or a cross gcc)
into the program and, for the supervisor and the tests, a shared library of the same sources.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import math
import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S
from mpc_throttle.model.params import FIELD_UNITS, ThrottleParams
from mpc_throttle.model.timing import CONTROL_PERIOD_S

from .generate import generate_sources, pack_params

__all__ = ["SOURCE_DIR", "CONTROLLERS", "RuntimeError_", "RtConfig", "RtSample", "RtInject", "generate_sources",
           "build", "pack_params", "make_config", "load_library", "controller_of", "supports", "INJECT",
           "CMD", "FAULT_SUPERVISOR", "reference_schedule", "SharedBlock", "STATUS_FIELDS", "STATE"]

SOURCE_DIR = Path(__file__).resolve().parent

#: Controller names of the C runtime → the RT_CTRL_* codes of rt.h.
CONTROLLERS = {"pid": 1, "mpc": 2, "mpc-daqp": 3, "empc": 4}
#: RT_INJ_* of rt.h (fault injection on the simulated back-end).
INJECT = {"sensor_volts": 1, "sensor_offset": 2, "stuck": 3, "i2c_fail": 4, "clock_jump": 5, "nan_output": 6,
          "ctrl_error": 7, "reference": 8, "link_silent": 9, "clear": 10, "link_resume": 11,
          "sensor_restore": 12, "sensor_drift": 13, "param_publish": 14}
#: RT_CMD_* of rt.h.
CMD = {"ref": 1, "clear": 2, "stop": 3, "quit": 4, "ref_schedule": 5}
FAULT_SUPERVISOR = 1 << 15

#: ADMM tolerance of the runtime's embedded OSQP.  ADMM only has to find the active set: the
#: wrapper's polish (the KKT system on the active set, kept only when primal and dual feasible;
#: mpc_throttle.codegen.osqp_c) certifies and returns the exact QP solution, and most periods do
#: not run ADMM at all (the last period's active set, polished); the tolerance only matters where
#: no polish certifies (tests/test_pi_runtime_c.py: within 1e-4 % of the Python law's OSQP at
#: 1e-7; tests/test_codegen.py: a closed loop through steps exact to 1e-8).
OSQP_EPS = 1e-5
RT_REF_N = 64
RT_NINJECT = 16
RT_PARAM_N = 1024

_CORE = ("rt_core.c", "safety.c", "loop.c", "hal_options.c")
_CFLAGS = ("-O2", "-std=c11", "-Wall", "-Wextra", "-Werror")


class RuntimeError_(RuntimeError):
    """Generating or building the C runtime failed (the message has the compiler output)."""


def supports(controller: str) -> bool:
    """True when the C runtime has this controller (STR and MRAC run in the Python loop)."""
    return controller in CONTROLLERS


def controller_of(controller: str) -> int:
    if controller not in CONTROLLERS:
        raise RuntimeError_(f"the C runtime runs {sorted(CONTROLLERS)}, not {controller!r}; "
                            "use the Python loop (--runtime python) for it")
    return CONTROLLERS[controller]


# --------------------------------------------------------------------------- the shared block (ctypes)
class RtInject(ctypes.Structure):
    _fields_ = [("cycle", ctypes.c_int64), ("kind", ctypes.c_int32), ("arg", ctypes.c_int32),
                ("value", ctypes.c_double)]


class RtConfig(ctypes.Structure):
    """rt_config of rt.h (checked against the C's sizeof by :func:`load_library`)."""

    _fields_ = [(n, ctypes.c_double) for n in (
        "period_s", "v_min_V", "v_max_V", "disagree_rad", "drift_rad", "drift_time_s", "track_error_rad",
        "track_time_s", "stuck_u_pct",
        "stuck_error_rad", "stuck_move_rad", "stuck_time_s", "stop_margin_rad", "overrun_s", "link_timeout_s",
        "sup_timeout_s")] + [
        ("cal", ctypes.c_double * 4), ("theta_min", ctypes.c_double), ("theta_max", ctypes.c_double),
        ("theta_lh", ctypes.c_double), ("ref_period_s", ctypes.c_double), ("ref_step_rad", ctypes.c_double),
        ("ref_t", ctypes.c_double * RT_REF_N), ("ref_r", ctypes.c_double * RT_REF_N),
        ("sim_params", ctypes.c_double * 12), ("sim_pot", ctypes.c_double * 4), ("sim_theta0", ctypes.c_double),
        ("sim_substep", ctypes.c_double)] + [(n, ctypes.c_int32) for n in (
            "debounce", "n_ref", "controller", "armed", "realtime_priority", "cpu", "lock_memory", "sim_seed",
            "sim_virtual", "n_inject", "latched0", "pad0")] + [
        ("n_cycles", ctypes.c_int64), ("inject", RtInject * RT_NINJECT)]


class RtSample(ctypes.Structure):
    _fields_ = [(n, ctypes.c_double) for n in ("t", "u", "theta", "r", "late_s", "compute_s")] + [
        ("fault", ctypes.c_uint32), ("flags", ctypes.c_uint32)]


def reference_schedule(spec: str | None) -> tuple[list[float], list[float], float]:
    """(times [s], references [rad], repeat period [s]) of deploy_pi.cli's reference profiles:
    ``steps`` exactly, ``hold:DEG`` exactly, ``sine`` as 64 steps per period (the supervisor can
    stream any other reference with REF commands)."""
    deg = math.pi / 180.0
    if spec is None:
        return [], [], 0.0
    if spec == "steps":
        return [0.0, 2.0, 4.0, 6.0, 8.0], [v * deg for v in (20.0, 45.0, 75.0, 30.0, 10.5)], 10.0
    if spec == "sine":
        ts = [2.0 * i / RT_REF_N for i in range(RT_REF_N)]
        return ts, [(40.0 + 25.0 * math.sin(2 * math.pi * 0.5 * t)) * deg for t in ts], 2.0
    if spec.startswith("hold:"):
        try:
            return [0.0], [float(spec[5:]) * deg], 0.0
        except ValueError:
            raise RuntimeError_(f"--reference hold:DEG needs a number, got {spec!r}") from None
    raise RuntimeError_(f"the reference must be steps, sine or hold:DEG, got {spec!r}")


def make_config(controller: str, params: ThrottleParams, calibration: Any, safety: Any = None, *,
                period_s: float = CONTROL_PERIOD_S,
                reference: tuple[Sequence[float], Sequence[float], float] | None = None,
                armed: bool = True, n_cycles: int = 0, sup_timeout_s: float = 0.0,
                realtime_priority: int | None = None, cpu: int | None = None, lock_memory: bool = False,
                sim_params: ThrottleParams | None = None, sensors: Any = None, sim_seed: int = 0,
                sim_virtual: bool = False, sim_theta0: float | None = None,
                inject: Sequence[tuple[int, str, int, float]] = (), latched: int = 0,
                setpoint_limit: bool = True) -> RtConfig:
    """The configuration block: controller, safety thresholds (a deploy_pi.safety.SafetySettings),
    calibration (mpc_throttle.model.sensors.Calibration), reference schedule, real-time settings,
    the simulated rig (parameters, potentiometers, noise seed, virtual time) and injections
    ``(after cycle, kind, arg, value)`` with kind one of :data:`INJECT`; ``latched``: fault bits
    latched from the start (RETURN when the supervisor's limp-home return check failed);
    ``setpoint_limit``: the reference is the target α_ref, shaped at 400 °/s and passed to the law
    as its target, as the Python loop does (deploy_pi/reference.py); False: as it comes."""
    from deploy_pi.safety import SafetySettings
    from mpc_throttle.model.sensors import DEFAULT_SENSORS

    s = SafetySettings() if safety is None else safety
    c = RtConfig()
    c.period_s = period_s
    for name in ("v_min_V", "v_max_V", "disagree_rad", "drift_rad", "drift_time_s", "track_error_rad",
                 "track_time_s", "stuck_u_pct", "stuck_error_rad", "stuck_move_rad", "stuck_time_s",
                 "stop_margin_rad", "overrun_s"):
        setattr(c, name, float(getattr(s, name)))
    c.debounce = int(s.debounce)
    c.link_timeout_s = -1.0 if s.link_timeout_s is None else float(s.link_timeout_s)
    c.sup_timeout_s = float(sup_timeout_s)
    c.cal[:] = [calibration.offset1_V, calibration.gain1_V_per_rad, calibration.offset2_V,
                calibration.gain2_V_per_rad]
    c.theta_min, c.theta_max, c.theta_lh = float(params.theta_min), float(params.theta_max), float(params.theta_lh)
    ts, rs, per = reference if reference is not None else ([], [], 0.0)
    if len(ts) != len(rs) or len(ts) > RT_REF_N:
        raise RuntimeError_(f"the reference schedule needs equal lengths ≤ {RT_REF_N}, got {len(ts)} and {len(rs)}")
    c.n_ref = len(ts)
    for i, (t, r) in enumerate(zip(ts, rs)):
        c.ref_t[i], c.ref_r[i] = float(t), float(r)
    c.ref_period_s = float(per)
    c.ref_step_rad = math.radians(DEFAULT_REF_RATE_DEG_S) * period_s if setpoint_limit else 0.0
    c.controller = controller_of(controller)
    c.armed = int(bool(armed))
    c.realtime_priority = int(realtime_priority or 0)
    c.cpu = -1 if cpu is None else int(cpu)
    c.lock_memory = int(bool(lock_memory))
    sp = params if sim_params is None else sim_params
    c.sim_params[:] = [float(getattr(sp, n)) for n in FIELD_UNITS]
    pots = DEFAULT_SENSORS if sensors is None else sensors
    c.sim_pot[:] = [pots.first.offset_V, pots.first.gain_V_per_rad, pots.second.offset_V,
                    pots.second.gain_V_per_rad]
    c.sim_theta0 = float(sp.theta_lh if sim_theta0 is None else sim_theta0)
    c.sim_substep = 2e-4
    c.sim_seed = int(sim_seed)
    c.sim_virtual = int(bool(sim_virtual))
    if len(inject) > RT_NINJECT:
        raise RuntimeError_(f"at most {RT_NINJECT} injections, got {len(inject)}")
    c.n_inject = len(inject)
    for i, (k, kind, arg, value) in enumerate(inject):
        if kind not in INJECT:
            raise RuntimeError_(f"injection kind must be one of {sorted(INJECT)}, got {kind!r}")
        c.inject[i] = RtInject(int(k), INJECT[kind], int(arg), float(value))
    c.n_cycles = int(n_cycles)
    c.latched0 = int(latched)
    return c


def _controller_sources(gen: Path, controller: str) -> tuple[list[Path], list[Path]]:
    """(sources, include dirs) of the controller part."""
    if controller == "pid":
        return [SOURCE_DIR / "ctrl_pid.c", gen / "thr_pid.c"], []
    srcs = [SOURCE_DIR / "ctrl_mpc.c", gen / "thr_prep.c"]
    incs: list[Path] = []
    if controller == "mpc":
        o = gen / "osqp"
        srcs += sorted((o / "src").glob("*.c")) + [o / "thr_workspace.c", o / "thr_mpc.c"]
        incs += [o / "inc" / "public", o / "inc" / "private", o]
    elif controller == "empc":
        srcs.append(gen / "thr_empc.c")
    else:
        d = SOURCE_DIR / "daqp"
        srcs += sorted((d / "src").glob("*.c"))
        incs.append(d / "include")
    return srcs, incs


def _strict(src: Path) -> bool:
    """Our own sources get -Werror; generated and vendored C is compiled with warnings off."""
    return src.parent == SOURCE_DIR


def build(gen: str | os.PathLike[str], out_dir: str | os.PathLike[str], *, hal: str = "sim",
          shared: bool = False, cc: str = "gcc", cflags: Sequence[str] = (), strict_all: bool = False,
          ldflags: Sequence[str] = ()) -> Path:
    """gcc the runtime for the controller generated in ``gen``: the program ``throttle-rt``
    (``hal="linux"``) or ``throttle-rt-sim`` (``hal="sim"``), or with ``shared`` the library
    ``libthrrt-<hal>.so`` (supervisor helpers, the core, and ``rt_run`` for in-process runs).

    Our sources build with ``-Wall -Wextra -Werror``; with ``strict_all`` (the cross-build check)
    the generated and vendored C does too, except ``-Wunused-parameter`` (CasADi's and OSQP's
    fixed function signatures) and, in OSQP's own library sources, four style warnings
    (``parentheses``, ``empty-body``, ``missing-field-initializers``, ``unused-function``).
    Objects go to a temporary folder; the output is renamed into place.  Returns the output path."""
    if hal not in ("sim", "linux"):
        raise RuntimeError_(f"hal must be 'sim' or 'linux', got {hal!r}")
    if shutil.which(cc) is None:
        raise RuntimeError_(f"the C compiler {cc!r} is not on PATH; install it (apt-get install gcc, or "
                            "gcc-aarch64-linux-gnu for the cross build)")
    gen = Path(gen)
    controller = (gen / "controller.txt").read_text(encoding="utf-8").strip()
    csrcs, cincs = _controller_sources(gen, controller)
    srcs = [SOURCE_DIR / n for n in _CORE] + [SOURCE_DIR / f"hal_{hal}.c"] + csrcs
    if not shared:
        srcs.append(SOURCE_DIR / "main.c")
    incs = [SOURCE_DIR, gen] + cincs
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = (f"libthrrt-{hal}.so" if shared else ("throttle-rt" if hal == "linux" else "throttle-rt-sim"))
    target = out / name
    pic = ["-fPIC"] if shared else []
    base = ["-O2", "-std=c11", *pic, *cflags, *[f"-I{d}" for d in incs]]
    with tempfile.TemporaryDirectory(prefix="thrrt-build-") as tmp:
        jobs = []
        for i, s in enumerate(srcs):
            o = Path(tmp) / f"{i:03d}_{s.stem}.o"
            if _strict(s):
                warn = ["-Wall", "-Wextra", "-Werror"]
            elif strict_all:  # generated/vendored: their fixed call signatures leave parameters unused
                warn = ["-Wall", "-Wextra", "-Werror", "-Wno-unused-parameter"]
                if "osqp" in s.parts:  # OSQP's own library code (its style, not bugs)
                    warn += ["-Wno-parentheses", "-Wno-empty-body", "-Wno-missing-field-initializers",
                             "-Wno-unused-function"]
            else:
                warn = ["-w"]
            jobs.append([cc, *base, *warn, "-c", str(s), "-o", str(o)])
        with concurrent.futures.ThreadPoolExecutor(max_workers=max(os.cpu_count() or 1, 1)) as pool:
            list(pool.map(_run, jobs))
        objs = [j[-1] for j in jobs]
        tmp_out = Path(tmp) / name
        _run([cc, *pic, *(["-shared"] if shared else []), *objs, "-o", str(tmp_out), *ldflags, "-lm"])
        os.replace(tmp_out, target) if _same_fs(tmp_out, target) else shutil.move(str(tmp_out), str(target))
    return target


def _same_fs(a: Path, b: Path) -> bool:
    try:
        return os.stat(a.parent).st_dev == os.stat(b.parent).st_dev
    except OSError:
        return False


def _run(cmd: list[str]) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError_(f"{cmd[0]} failed ({proc.returncode}):\n{' '.join(cmd)}\n{proc.stderr[-4000:]}")


def load_library(path: str | os.PathLike[str]) -> ctypes.CDLL:
    """Load ``libthrrt-*.so`` and check that this module's mirror of the shared block matches it."""
    lib = ctypes.CDLL(os.path.abspath(os.fspath(path)))
    lib.rt_sizeof.restype = ctypes.c_int64
    lib.rt_sizeof.argtypes = [ctypes.c_int]
    for what, py in ((1, ctypes.sizeof(RtConfig)), (2, ctypes.sizeof(RtSample)), (3, ctypes.sizeof(RtInject))):
        if lib.rt_sizeof(what) != py:
            raise RuntimeError_(f"the C runtime's structure {what} has {lib.rt_sizeof(what)} bytes, the Python "
                                f"mirror {py}: rebuild the runtime from this package's sources")
    vp, dp = ctypes.c_void_p, ctypes.POINTER(ctypes.c_double)
    sigs = {"rt_shm_init": (ctypes.c_int, [vp, ctypes.POINTER(RtConfig), dp, ctypes.c_int]),
            "rt_push_cmd": (ctypes.c_int, [vp, ctypes.c_uint32, ctypes.c_uint32, ctypes.c_double]),
            "rt_pop_log": (ctypes.c_int, [vp, ctypes.POINTER(RtSample), ctypes.c_int]),
            "rt_offer_params": (ctypes.c_int, [vp, dp, ctypes.c_int]),
            "rt_sup_beat": (None, [vp]), "rt_sim_coast_pins": (None, [vp]),
            "rt_now_ns": (ctypes.c_uint64, []),
            "rt_run": (ctypes.c_int, [vp, vp, ctypes.POINTER(ctypes.c_int)]),
            "hal_default_options": (None, [vp])}
    for name, (res, args) in sigs.items():
        f = getattr(lib, name)
        f.restype, f.argtypes = res, args
    return lib


STATUS_FIELDS = ("state", "fault", "cycle", "misses", "skipped", "u", "theta", "r", "first_coast_cycle",
                 "param_swaps", "param_swap_cycle", "pin_in1", "pin_in2", "duty", "loop_beat_ns", "exit_code",
                 "param_seq", "param_applied", "refused", "adc_retries", "cycles_run")
#: RT_ST_* of rt.h.
STATE = {"running": 1, "armed": 2, "coasting": 4, "exited": 8, "sup_lost": 16}


class SharedBlock:
    """The shared block (rt_shm) in a file mapping (a real loop) or in process memory (tests).

    Args:
        lib: the runtime library (:func:`load_library`).
        path: a file to create and map (e.g. under /dev/shm), or None for process memory.
    """

    def __init__(self, lib: ctypes.CDLL, path: str | os.PathLike[str] | None = None):
        import mmap

        self.lib = lib
        self.size = int(lib.rt_sizeof(0))
        self.path = None if path is None else os.fspath(path)
        self._mm: Any = None
        if self.path is None:
            self._buf: Any = (ctypes.c_char * self.size)()
            self.ptr = ctypes.cast(self._buf, ctypes.c_void_p)
        else:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
            try:
                os.ftruncate(fd, self.size)
                self._mm = mmap.mmap(fd, self.size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
            finally:
                os.close(fd)
            self._buf = ctypes.c_char.from_buffer(self._mm)
            self.ptr = ctypes.cast(ctypes.addressof(self._buf), ctypes.c_void_p)
        self._samples = (RtSample * 1024)()
        self._status = (ctypes.c_double * len(STATUS_FIELDS))()

    def init(self, cfg: RtConfig, params: np.ndarray) -> None:
        p = np.ascontiguousarray(params, dtype=float)
        if p.size > RT_PARAM_N:
            raise RuntimeError_(f"a parameter set has at most {RT_PARAM_N} numbers, got {p.size}")
        arr = (ctypes.c_double * max(p.size, 1))(*p)
        if self.lib.rt_shm_init(self.ptr, ctypes.byref(cfg), arr, int(p.size)) != 0:
            raise RuntimeError_("rt_shm_init refused the block")

    def status(self) -> dict[str, float]:
        self.lib.rt_status.restype = ctypes.c_int
        self.lib.rt_status(self.ptr, self._status, len(STATUS_FIELDS))
        return dict(zip(STATUS_FIELDS, list(self._status)))

    def report(self, bit: int) -> tuple[int, float, float] | None:
        """(cycle, time [s], value) of the first report of fault bit ``bit``, or None."""
        t, v = ctypes.c_double(), ctypes.c_double()
        self.lib.rt_fault_report.restype = ctypes.c_int64
        k = self.lib.rt_fault_report(self.ptr, int(bit), ctypes.byref(t), ctypes.byref(v))
        return None if k < 0 else (int(k), t.value, v.value)

    def pop_log(self) -> list[RtSample]:
        out: list[RtSample] = []
        while True:
            n = self.lib.rt_pop_log(self.ptr, self._samples, len(self._samples))
            out.extend(RtSample.from_buffer_copy(self._samples[i]) for i in range(n))
            if n < len(self._samples):
                return out

    def push_cmd(self, name: str, value: float = 0.0, arg: int = 0) -> bool:
        return self.lib.rt_push_cmd(self.ptr, CMD[name], arg, float(value)) == 0

    def offer_params(self, params: np.ndarray) -> bool:
        """Publish a new parameter set (False: the previous one has not been swapped in yet)."""
        p = np.ascontiguousarray(params, dtype=float)
        r = self.lib.rt_offer_params(self.ptr, p.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), int(p.size))
        if r < 0:
            raise RuntimeError_(f"a parameter set has at most {RT_PARAM_N} numbers, got {p.size}")
        return r == 0

    def stage_params(self, params: np.ndarray) -> None:
        """Tests: write the inactive parameter set without publishing it (``param_publish`` does)."""
        p = np.ascontiguousarray(params, dtype=float)
        if self.lib.rt_stage_params(self.ptr, p.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), int(p.size)):
            raise RuntimeError_(f"a parameter set has at most {RT_PARAM_N} numbers, got {p.size}")

    def emergency_coast(self, options: Any = None) -> int:
        """Coast the bridge from this process (the loop has died): the HAL's hal_emergency_coast."""
        opts = options
        if opts is None:
            opts = (ctypes.c_char * 256)()
            self.lib.hal_default_options(opts)
        return int(self.lib.hal_emergency_coast(self.ptr, opts))

    def link_frame(self, now_ns: int) -> None:
        """A good frame from the host arrived at ``now_ns`` (CLOCK_MONOTONIC): the LINK check's origin."""
        self.lib.rt_link_frame.argtypes = [ctypes.c_void_p, ctypes.c_uint64]
        self.lib.rt_link_frame(self.ptr, int(now_ns))

    def loop_beat_ns(self) -> int:
        self.lib.rt_loop_beat.restype = ctypes.c_uint64
        return int(self.lib.rt_loop_beat(self.ptr))

    def beat(self) -> None:
        self.lib.rt_sup_beat(self.ptr)

    def coast_sim_pins(self) -> None:
        self.lib.rt_sim_coast_pins(self.ptr)

    def run(self, stop: ctypes.c_int | None = None) -> int:
        """Run the loop in this process (the library's HAL; tests and benchmarks)."""
        opts = (ctypes.c_char * 256)()
        self.lib.hal_default_options(opts)
        return int(self.lib.rt_run(self.ptr, opts, ctypes.byref(stop if stop is not None else ctypes.c_int(0))))

    def replay(self, v1: np.ndarray, v2: np.ndarray, adc_ok: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The core on a recorded sensor sequence: (u [%] per cycle, drive flag per cycle)."""
        n = len(v1)
        a1, a2 = np.ascontiguousarray(v1, dtype=float), np.ascontiguousarray(v2, dtype=float)
        ok = None if adc_ok is None else np.ascontiguousarray(adc_ok, dtype=np.intc)
        u, d = np.zeros(max(n, 1)), np.zeros(max(n, 1), dtype=np.intc)
        dp, ip = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
        self.lib.rt_replay.restype = ctypes.c_int
        self.lib.rt_replay(self.ptr, a1.ctypes.data_as(dp), a2.ctypes.data_as(dp),
                           None if ok is None else ok.ctypes.data_as(ip), n, u.ctypes.data_as(dp),
                           d.ctypes.data_as(ip))
        return u[: max(n - 1, 0)], d[: max(n - 1, 0)].astype(bool)

    def close(self) -> None:
        if self._mm is not None:
            del self._buf
            self._mm.close()
            self._mm = None
