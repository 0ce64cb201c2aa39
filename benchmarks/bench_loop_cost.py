"""Instructions per cycle of the Pi loop (Python and C runtimes), and the Pi 3 B+ budget from them.

Used by ``python -m benchmarks.bench_loop``.  Counts are deterministic (valgrind's callgrind), so
they compare well on a noisy shared machine; times are not.

* **C loop** — the runtime's program on its simulated back-end in virtual time runs
  :data:`N_CYCLES` cycles of the 20/45/75/30/10.5° steps (:data:`COUNT_STEPS`: a level every
  0.4 s, so that the count covers all five moves and their holds) under ``valgrind --tool=callgrind``,
  collecting inside ``rt_cycle`` (sensors → safety → commands → parameter swap → controller →
  output checks) and ``rt_log`` only, with one dump per cycle: the per-cycle distribution (median,
  p99, max).  The simulated plant and the simulated HAL are not counted (not on a Pi); the Linux
  HAL's work is system calls, counted as time below.
* **Python loop** — deploy_pi's ControlLoop (built by ``deploy_pi.runtime.build_loop``) on a replay
  of the same kind of sensor sequence, virtual time, under callgrind with instrumentation started
  at the first cycle and a dump at every cycle (its ``on_cycle`` hook, through a two-function C
  helper issuing callgrind's client requests); the cost of the hook itself is measured back to back
  and subtracted.  The replay I/O replaces smbus2/RPi.GPIO, so the figure *excludes* the Python
  drivers (which favours the Python loop).
* **x86-64 → AArch64**: the same C program cross-built for AArch64 and counted under qemu-user
  (``-d in_asm,exec,nochain``: instructions per translated block × executions), against callgrind's
  total of the x86-64 build on the same run: the ISA ratio of this code.
* **Pi 3 B+ time** = AArch64 instructions / (IPC × f) with f = 1.4 GHz and IPC = :data:`A53_IPC`
  (the in-order dual-issue Cortex-A53 on dependent double-precision code: ARM quotes ≈ 2.3 DMIPS/MHz
  for integer code, and published measurements put floating-point-heavy kernels at 0.5–0.8
  instructions per clock; 0.6 is taken), plus the I/O that does not scale with the CPU:
  :data:`I2C_US` for one I2C_RDWR of both conversion registers (2 × (address + 2 bytes + ACKs)
  ≈ 2 × 30 bit times at 400 kHz = 150 µs, plus ≈ 40 µs of i2c-dev/driver overhead per transfer
  on a Pi, as docs/pi.md's earlier budget) and :data:`PWM_WRITE_US` for the sysfs duty write.
  For CPython the same ratio and IPC are assumed (the interpreter's AArch64 build is not counted
  here).
"""

from __future__ import annotations

import glob
import math
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

N_CYCLES = 1000  # 2 s: the five moves of COUNT_STEPS and their holds
#: (times [s], levels [°], repeat period [s]) of the counted reference: the loop's 20/45/75/30/10.5°
#: steps at 0.4 s intervals (the 2 s of the CLI's ``steps`` would leave the first move only)
COUNT_STEPS = ((0.0, 0.4, 0.8, 1.2, 1.6), (20.0, 45.0, 75.0, 30.0, 10.5), 2.0)
PI_CLOCK_HZ = 1.4e9
A53_IPC = 0.6
I2C_US = 230.0
PWM_WRITE_US = 15.0
PERIOD_US = 2000.0
C_CONTROLLERS = ("pid", "mpc", "mpc-daqp", "empc")
PY_CONTROLLERS = ("pid", "mpc", "mpc-c", "empc")

_CG_HELPER = r"""
#include <valgrind/callgrind.h>
void cg_start(void) { CALLGRIND_START_INSTRUMENTATION; CALLGRIND_ZERO_STATS; }
void cg_dump(void) { CALLGRIND_DUMP_STATS; }
"""


class CostError(RuntimeError):
    """A tool the instruction count needs is missing (the message says which to install)."""


def _need(tool: str, package: str) -> str:
    path = shutil.which(tool)
    if path is None:
        raise CostError(f"{tool} is not on PATH: apt-get install {package}")
    return path


def _dump_totals(pattern: str) -> list[int]:
    """Instruction totals of callgrind's per-cycle dumps (files ``<out>.<n>``), in dump order."""
    files = [f for f in glob.glob(pattern) if re.search(r"\.\d+$", f)]
    files.sort(key=lambda f: int(f.rsplit(".", 1)[1]))
    out = []
    for f in files:
        with open(f, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.startswith("totals:") or line.startswith("summary:"):
                    out.append(int(line.split()[1]))
                    break
    return out


def _stats(a: list[int] | np.ndarray) -> dict[str, float]:
    a = np.asarray(a, dtype=float)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "n": int(a.size)}


def _count_schedule() -> tuple[list[float], list[float], float]:
    """COUNT_STEPS as the C runtime's reference schedule (rad)."""
    ts, levels, per = COUNT_STEPS
    return list(ts), [math.radians(v) for v in levels], per


def _c_block_file(lib: Any, controller: str, path: str, n_cycles: int, seed: int = 0) -> None:
    from deploy_pi import runtime_c as R
    from deploy_pi.safety import SafetySettings
    from mpc_throttle.model.presets import preset
    from mpc_throttle.model.sensors import DEFAULT_SENSORS, Calibration

    p = preset("new")
    cfg = R.make_config(controller, p, Calibration.of(DEFAULT_SENSORS), SafetySettings(link_timeout_s=None),
                        reference=_count_schedule(), n_cycles=n_cycles, sim_virtual=True, sim_seed=seed)
    blk = R.SharedBlock(lib, path)
    blk.init(cfg, R.pack_params(controller, p))
    blk.close()


def c_cycle_counts(controller: str, work: Path, n_cycles: int = N_CYCLES) -> dict[str, Any]:
    """Per-cycle instruction counts of the C loop (x86-64, callgrind)."""
    from deploy_pi import runtime_c as R
    from deploy_pi.supervisor import prepare_runtime

    valgrind = _need("valgrind", "valgrind")
    d = work / f"c-{controller}"
    prog, lib_path = prepare_runtime(controller, _params(), d)
    lib = R.load_library(lib_path)
    shm = str(d / "block.rt")
    if os.path.exists(shm):
        os.unlink(shm)
    _c_block_file(lib, controller, shm, n_cycles)
    out = str(d / "cg.out")
    for f in glob.glob(out + "*"):
        os.unlink(f)
    cmd = [valgrind, "--tool=callgrind", f"--callgrind-out-file={out}", "--collect-atstart=no",
           "--toggle-collect=rt_cycle", "--toggle-collect=rt_log", "--dump-after=rt_log", "--dump-instr=no",
           str(prog), shm]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise CostError(f"callgrind of the C loop failed: {proc.stderr[-800:]}")
    counts = [c for c in _dump_totals(out + ".*")][:n_cycles]
    return {"controller": controller, **_stats(counts), "program": str(prog), "gen": str(d / "gen")}


def isa_ratio(work: Path, controller: str = "pid", n_cycles: int = 300) -> dict[str, float]:
    """AArch64 / x86-64 instruction ratio of the C runtime on the same run (static builds)."""
    from deploy_pi import runtime_c as R

    valgrind = _need("valgrind", "valgrind")
    qemu = _need("qemu-aarch64", "qemu-user")
    cross = _need("aarch64-linux-gnu-gcc", "gcc-aarch64-linux-gnu")
    d = work / "isa"
    gen = R.generate_sources(controller, _params(), d / "gen")
    x86 = R.build(gen, d / "x86", hal="sim", ldflags=("-static",))
    a64 = R.build(gen, d / "a64", hal="sim", cc=cross, cflags=("-mcpu=cortex-a53",), ldflags=("-static",))
    lib = R.load_library(R.build(gen, d / "x86", hal="sim", shared=True))
    shm = str(d / "block.rt")
    counts = {}
    for name, prog in (("x86", x86), ("a64", a64)):
        if os.path.exists(shm):
            os.unlink(shm)
        _c_block_file(lib, controller, shm, n_cycles)
        if name == "x86":
            out = str(d / "cg.total")
            subprocess.run([valgrind, "--tool=callgrind", f"--callgrind-out-file={out}", str(prog), shm],
                           capture_output=True, check=True)
            counts[name] = _dump_totals(out + ".*") or [_total_of(out)]
            counts[name] = counts[name][0]
        else:
            counts[name] = _qemu_count(qemu, str(prog), shm, d)
    return {"x86": counts["x86"], "a64": counts["a64"], "ratio": counts["a64"] / counts["x86"]}


def _total_of(path: str) -> int:
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.startswith("totals:") or line.startswith("summary:"):
                return int(line.split()[1])
    raise CostError(f"no totals in {path}")


def _qemu_count(qemu: str, prog: str, shm: str, d: Path) -> int:
    """Guest instructions executed: per translated block (in_asm) × its executions (exec)."""
    fifo = str(d / "qemu.log")
    if os.path.exists(fifo):
        os.unlink(fifo)
    os.mkfifo(fifo)
    proc = subprocess.Popen([qemu, "-d", "in_asm,exec,nochain", "-D", fifo, prog, shm],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sizes: dict[int, int] = {}
    total = 0
    cur: int | None = None
    trace = re.compile(r"^Trace \d+: 0x[0-9a-f]+ \[[0-9a-f]+/([0-9a-f]+)/")
    insn = re.compile(r"^0x([0-9a-f]+):\s")
    with open(fifo, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.startswith("Trace"):
                m = trace.match(line)
                if m:
                    total += sizes.get(int(m.group(1), 16), 0)
                cur = None
            elif line.startswith("IN:"):
                cur = -1
            elif cur is not None:
                m = insn.match(line)
                if m:
                    a = int(m.group(1), 16)
                    if cur == -1:
                        cur = a
                        sizes[cur] = 0
                    sizes[cur] += 1
                elif not line.strip():
                    cur = None
    proc.wait()
    os.unlink(fifo)
    if total == 0:
        raise CostError("qemu-aarch64 logged no executed blocks (its -d exec,in_asm output changed?)")
    return total


def _params() -> Any:
    from mpc_throttle.model.presets import preset

    return preset("new")


_PY_SCRIPT = r"""
import ctypes, math, sys
import numpy as np
from deploy_pi.runtime import LoopConfig, build_loop
from deploy_pi.sim import VirtualClock
from mpc_throttle.model.presets import preset
controller, helper, n, lib = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
ts, levels = (tuple(float(v) for v in a.split(",")) for a in sys.argv[5:7])
per = float(sys.argv[7])
def ref(t):  # COUNT_STEPS, as the C's schedule
    t = math.fmod(t, per)
    return math.radians([lv for t0, lv in zip(ts, levels) if t >= t0][-1])
cg = ctypes.CDLL(helper)
p = preset("new")
law = None
if controller == "mpc-c":
    from deploy_pi.compiled import GeneratedMPC
    law = GeneratedMPC(lib)
# record a sensor sequence on the simulated rig (not counted), then replay it
clock = VirtualClock()
rec = build_loop(LoopConfig(controller="mpc" if controller == "mpc-c" else controller, reference="none"),
                 sim=True, seed=0, params=p, law=law, reference=ref, spin_s=0.0, freeze_gc=False,
                 clock=clock, sleep=clock.sleep)
reads = []
orig = rec.io.read
def read():
    v = orig(); reads.append(v); return v
rec.io.read = read
rec.loop.run((n + 60) * 0.002)

class Replay:
    def __init__(self, v): self.v, self.i = v, 0
    def start(self): pass
    def read(self):
        v = self.v[min(self.i, len(self.v) - 1)]; self.i += 1; return v
    def apply(self, u): pass
    def coast(self): pass
    def close(self): pass

clock = VirtualClock()
k_seen = [0]
def on_cycle(loop, k):
    if k_seen[0] == 0:
        cg.cg_start()
    else:
        cg.cg_dump()
    k_seen[0] += 1
rt = build_loop(LoopConfig(controller="mpc" if controller == "mpc-c" else controller, reference="none"),
                sim=True, seed=0, params=p, law=law, reference=ref, spin_s=0.0, freeze_gc=False,
                clock=clock, sleep=clock.sleep, on_cycle=on_cycle)
rt.loop.io = Replay(reads)
rt.loop.run((n + 1) * 0.002)
for _ in range(60):  # the hook's own cost, back to back
    on_cycle(None, 1)
"""


def py_cycle_counts(controller: str, work: Path, n_cycles: int = 400) -> dict[str, Any]:
    """Per-cycle instruction counts of the Python loop (x86-64, callgrind; the hook subtracted)."""
    import sys

    valgrind = _need("valgrind", "valgrind")
    d = work / f"py-{controller}"
    d.mkdir(parents=True, exist_ok=True)
    helper = d / "cgmark.so"
    (d / "cgmark.c").write_text(_CG_HELPER, encoding="utf-8")
    subprocess.run(["gcc", "-O2", "-shared", "-fPIC", str(d / "cgmark.c"), "-o", str(helper)], check=True)
    lib = ""
    if controller == "mpc-c":
        from deploy_pi.compiled import build_generated_mpc

        lib = build_generated_mpc(_params(), d / "osqp")
    out = str(d / "cg.out")
    for f in glob.glob(out + "*"):
        os.unlink(f)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    cmd = [valgrind, "--tool=callgrind", f"--callgrind-out-file={out}", "--instr-atstart=no", "--dump-instr=no",
           sys.executable, "-c", _PY_SCRIPT, controller, str(helper), str(n_cycles), str(lib),
           *(",".join(str(v) for v in a) for a in COUNT_STEPS[:2]), str(COUNT_STEPS[2])]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    if proc.returncode != 0:
        raise CostError(f"callgrind of the Python loop failed: {proc.stderr[-1200:]}")
    counts = _dump_totals(out + ".*")
    hook = np.median(counts[-59:]) if len(counts) > 60 else 0.0
    cycles = np.asarray(counts[: -60][:n_cycles], dtype=float) - hook
    return {"controller": controller, **_stats(cycles), "hook": float(hook)}


def pi_us(instructions_x86: float, ratio: float, io_us: float) -> float:
    """Estimated Pi 3 B+ time [µs] of one cycle."""
    return instructions_x86 * ratio / (A53_IPC * PI_CLOCK_HZ) * 1e6 + io_us


def budget_table(work: str | os.PathLike[str] | None = None, c_controllers=C_CONTROLLERS,
                 py_controllers=PY_CONTROLLERS, n_cycles: int = N_CYCLES, py_cycles: int = 300) -> dict[str, Any]:
    """Count everything; returns the rows of the budget table and the ratio."""
    tmp = Path(work) if work is not None else Path(tempfile.mkdtemp(prefix="bench_loop_cost_"))
    tmp.mkdir(parents=True, exist_ok=True)
    ratio = isa_ratio(tmp)
    rows = []
    io = I2C_US + PWM_WRITE_US
    for c in c_controllers:
        r = c_cycle_counts(c, tmp, n_cycles)
        r.update(runtime="C", pi_p99_us=pi_us(r["p99"], ratio["ratio"], io), pi_median_us=pi_us(r["median"],
                                                                                                ratio["ratio"], io))
        rows.append(r)
    for c in py_controllers:
        r = py_cycle_counts(c, tmp, py_cycles)
        r.update(runtime="Python", pi_p99_us=pi_us(r["p99"], ratio["ratio"], io),
                 pi_median_us=pi_us(r["median"], ratio["ratio"], io))
        rows.append(r)
    return {"ratio": ratio, "rows": rows, "io_us": io}


def format_table(t: dict[str, Any]) -> str:
    r = t["ratio"]
    lines = [f"x86-64 → AArch64 instructions (the C runtime, same run): {r['x86']:.0f} → {r['a64']:.0f}, "
             f"ratio {r['ratio']:.3f};  Pi 3 B+: {PI_CLOCK_HZ / 1e9:.1f} GHz × IPC {A53_IPC}, "
             f"+ {t['io_us']:.0f} µs I/O (I2C {I2C_US:.0f}, PWM write {PWM_WRITE_US:.0f})",
             "",
             f"{'runtime':8s} {'controller':10s} {'instr/cycle median':>19s} {'p99':>9s} {'max':>9s}"
             f" {'Pi p99 [µs]':>12s} {'of 2 ms':>8s} {'target':>7s}"]
    for row in t["rows"]:
        target = {"mpc": 40.0}.get(row["controller"], 25.0) if row["runtime"] == "C" else math.nan
        pct = 100 * row["pi_p99_us"] / PERIOD_US
        mark = "" if math.isnan(target) else (f"≤{target:.0f} % " + ("ok" if pct <= target else "MISSED"))
        lines.append(f"{row['runtime']:8s} {row['controller']:10s} {row['median']:19.0f} {row['p99']:9.0f} "
                     f"{row['max']:9.0f} {row['pi_p99_us']:12.0f} {pct:7.1f}% {mark}")
    return "\n".join(lines)
