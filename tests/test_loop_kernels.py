"""benchmarks.cache.use_loop_kernels: a closed-loop scan compiles into one CPU kernel, same numbers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from benchmarks.cache import LOOP_KERNEL_BYTES, loop_kernel_flags

ROOT = Path(__file__).resolve().parents[1]

# a fresh process (XLA reads its flags when JAX's CPU backend starts): the PID closed loop of the
# kernel on seeded random references (ten lanes of one chunk: above XLA's default threshold); prints
# whether the scan became one kernel (XLA marks the hoisted loop ``xla_cpu_small_call``) and the
# traces
_PROBE = """
import json, sys
import numpy as np
from benchmarks.cache import use_loop_kernels
if sys.argv[1] == "on":
    use_loop_kernels()
from benchmarks.loop.closed_loop import LoopInputs, run_loops
from benchmarks.loop import kernel
from mpc_throttle.control.catalog import jax_law
from mpc_throttle.model.presets import load_throttle
p = load_throttle("new")
seen = {}
run = kernel.run_chunked
def spy(*a, **k):
    k["compiled"] = seen
    return run(*a, **k)
import benchmarks.loop.closed_loop as cl
cl.run_chunked = spy
thetas = []
for seed in (3, 11):
    rng = np.random.default_rng(seed)
    lanes, n = 10, 2000
    r = np.clip(np.cumsum(rng.normal(0.0, 0.01, (lanes, n)), axis=1) + 0.4, 0.05, 1.4)
    inputs = LoopInputs(r, np.zeros((lanes, n)), rng.standard_normal((lanes, n, 2)))
    thetas.append(run_loops(jax_law("pid", p), p, p, p, inputs).theta.tolist())
print(json.dumps({"one_kernel": "xla_cpu_small_call" in seen["exe"].as_text(), "theta": thetas}))
"""


def _probe(mode: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], env=env, capture_output=True,
                         text=True, check=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_flags_are_added_once_and_the_users_backend_options_stand():
    option = f"xla_cpu_small_while_loop_byte_threshold={LOOP_KERNEL_BYTES}"
    assert loop_kernel_flags("") == f"--xla_backend_extra_options={option}"
    two = loop_kernel_flags("--xla_dump_to=/tmp/d")
    assert two.startswith("--xla_dump_to=/tmp/d --xla_backend_extra_options=")
    assert loop_kernel_flags(two) == two
    mine = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0"
    assert loop_kernel_flags(mine) == mine


def test_the_closed_loop_becomes_one_kernel_with_the_same_trace():
    on, off = _probe("on"), _probe("off")
    assert on["one_kernel"] and not off["one_kernel"]
    # the same closed loops (two seeds): the PID loop has no transcendental function whose rounding
    # could differ between the two code paths, so equal far below a sensor LSB (5e-5 rad)
    a, b = np.asarray(on["theta"]), np.asarray(off["theta"])
    assert a.shape == (2, 10, 2000) and np.max(np.abs(a - b)) < 1e-9
