"""Cross-build check of the C runtime for 64-bit Raspberry Pi OS, and a qemu smoke run.

    python -m deploy_pi.runtime_c.cross_check [--controllers pid,mpc,mpc-daqp,empc] [--seconds 1]

For every controller: generate its C, build the Pi program (``hal_linux.c``) and the simulated
one (``hal_sim.c``, static) with Debian's ``aarch64-linux-gnu-gcc -mcpu=cortex-a53`` and
``-Wall -Wextra -Werror`` — on our sources, and on the generated and vendored C too (less
``-Wunused-parameter`` there and four style warnings in OSQP's library; ``--own-only``: ours only),
then run the simulated program under
``qemu-aarch64`` for ``--seconds`` of virtual time holding 30°: it must end without a fault, on
the reference (±0.5°), with every cycle run.  Exit 0 when all pass, 1 when one fails, 2 when a
tool is missing (the message names the Debian package: gcc-aarch64-linux-gnu, qemu-user).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from mpc_throttle.model.timing import CONTROL_PERIOD_S

from . import (
    CONTROLLERS,
    RuntimeError_,
    SharedBlock,
    build,
    generate_sources,
    load_library,
    make_config,
    pack_params,
    reference_schedule,
)

CROSS = "aarch64-linux-gnu-gcc"
QEMU = "qemu-aarch64-static" if shutil.which("qemu-aarch64-static") and not shutil.which("qemu-aarch64") \
    else "qemu-aarch64"


def check(controller: str, work: Path, seconds: float, strict_all: bool) -> str:
    from deploy_pi.safety import SafetySettings
    from mpc_throttle.model.presets import preset
    from mpc_throttle.model.sensors import DEFAULT_SENSORS, Calibration

    p = preset("new")
    d = work / controller
    gen = generate_sources(controller, p, d / "gen")
    flags = ("-mcpu=cortex-a53",)
    build(gen, d / "pi", hal="linux", cc=CROSS, cflags=flags, strict_all=strict_all)
    prog = build(gen, d / "sim", hal="sim", cc=CROSS, cflags=flags, strict_all=strict_all, ldflags=("-static",))
    lib = load_library(build(gen, d / "host", hal="sim", shared=True))  # to write the block from here
    n = int(round(seconds / CONTROL_PERIOD_S))
    cfg = make_config(controller, p, Calibration.of(DEFAULT_SENSORS), SafetySettings(link_timeout_s=None),
                      reference=reference_schedule("hold:30"), n_cycles=n, sim_virtual=True, sim_seed=1)
    path = d / "block.rt"
    if path.exists():
        path.unlink()
    blk = SharedBlock(lib, path)
    blk.init(cfg, pack_params(controller, p))
    proc = subprocess.run([QEMU, str(prog), str(path)], capture_output=True, text=True, timeout=600, check=False)
    st = blk.status()
    blk.close()
    theta = math.degrees(st["theta"])
    ok = proc.returncode == 0 and st["fault"] == 0 and st["cycles_run"] == n and abs(theta - 30.0) <= 0.5
    verdict = "ok" if ok else "FAILED"
    return (f"{controller:9s} {verdict}: aarch64 build -Werror, qemu {st['cycles_run']:.0f}/{n} cycles, "
            f"θ {theta:.3f}° (reference 30°), faults {int(st['fault'])}, exit {proc.returncode}"
            + ("" if ok else f"\n{proc.stderr[-600:]}"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy_pi.runtime_c.cross_check", description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--own-only", action="store_true", help="-Werror on our sources only (not the generated C)")
    a = ap.parse_args(argv)
    for tool, pkg in ((CROSS, "gcc-aarch64-linux-gnu"), (QEMU, "qemu-user"), ("gcc", "gcc")):
        if shutil.which(tool) is None:
            print(f"cross_check: {tool} is not on PATH; apt-get install {pkg}", file=sys.stderr)
            return 2
    names = [c.strip() for c in a.controllers.split(",") if c.strip()]
    bad = [c for c in names if c not in CONTROLLERS]
    if bad or not (0 < a.seconds <= 60):
        print(f"cross_check: controllers must be among {sorted(CONTROLLERS)} and --seconds in (0, 60], got "
              f"{bad or a.seconds}", file=sys.stderr)
        return 2
    failed = 0
    with tempfile.TemporaryDirectory(prefix="thrrt-cross-") as tmp:
        for c in names:
            try:
                line = check(c, Path(tmp), a.seconds, not a.own_only)
            except (RuntimeError_, subprocess.SubprocessError, OSError) as exc:
                line = f"{c:9s} FAILED: {exc}"
            print(line, flush=True)
            failed += "FAILED" in line
    return 1 if failed else 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
