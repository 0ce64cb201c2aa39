"""Benchmark of the exact plant: closed-loop speed in JAX (single and vmapped) and in plain Python.

    python -m benchmarks.bench_plant [--seconds 1800] [--batch 64] [--substeps 10]

Prints, for an 1800 s drive-cycle-length closed loop (PD law with static compensation, 500 Hz
control, 5 kHz exact plant): wall time after compile and real-time factor of one scenario, the
aggregate real-time factor of a vmapped batch (split over the host's CPU cores as XLA devices),
and the cost of one control period of the plain-Python plant (the Pi's simulated hardware).
"""

from __future__ import annotations

import argparse
import os
import time

# Expose every core to XLA as a device so the batch can be split across them (must precede JAX).
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import numpy as np  # noqa: E402

from mpc_throttle._jax import jax, jnp  # noqa: E402
from mpc_throttle.demo import pd_closed_loop, pd_gains  # noqa: E402
from mpc_throttle.model import ThrottleParams, preset  # noqa: E402
from mpc_throttle.model.plant_py import step_py  # noqa: E402
from mpc_throttle.model.timing import CONTROL_PERIOD_S


def _reference(seconds: float, dt: float, seed: int) -> np.ndarray:
    """A drive-cycle-like reference: random held steps and ramps between 5° and 80°."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds / dt))
    knots_t = np.cumsum(rng.uniform(0.2, 3.0, size=int(seconds) + 2))
    knots_v = rng.uniform(np.radians(5.0), np.radians(80.0), size=knots_t.size)
    t = np.arange(n) * dt
    return np.interp(t, knots_t, knots_v)


def _timed(fn, *args, repeat: int = 3) -> float:
    jax.block_until_ready(fn(*args))  # compile
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=1800.0)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--substeps", type=int, default=10)
    args = ap.parse_args()
    dt = CONTROL_PERIOD_S
    p = preset("new")
    gains = pd_gains(p)
    r = jnp.asarray(_reference(args.seconds, dt, seed=1))
    plant_hz = args.substeps / dt

    single = jax.jit(lambda pp, rr: pd_closed_loop(pp, rr, gains, substeps=args.substeps)[0])
    t1 = _timed(single, p, r)
    print(f"closed loop {args.seconds:.0f} s, 500 Hz control, {plant_hz / 1e3:.0f} kHz exact plant (JAX, 1 scenario):")
    print(f"  parameters as jit arguments: wall {t1:.3f} s after compile -> {args.seconds / t1:,.0f}x real time")
    fixed = jax.jit(lambda rr: pd_closed_loop(p, rr, gains, substeps=args.substeps)[0])
    t2 = _timed(fixed, r)
    print(f"  parameters closed over (XLA folds them): wall {t2:.3f} s -> {args.seconds / t2:,.0f}x real time")

    rng = np.random.default_rng(2)
    scales = rng.uniform(0.8, 1.6, size=(args.batch, 2))
    batch = ThrottleParams.stack([p.replace(T_c=p.T_c * a, K_fv=p.K_fv * b) for a, b in scales])
    devices = jax.devices()
    n_dev = len(devices) if args.batch % len(devices) == 0 else 1
    mesh = jax.sharding.Mesh(np.array(devices[:n_dev]), ("s",))
    shard = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("s"))
    batch = jax.device_put(batch, shard)
    many = jax.jit(jax.vmap(lambda pp: pd_closed_loop(pp, r, gains, substeps=args.substeps)[0]))
    tb = _timed(many, batch, repeat=2)
    print(f"vmap over {args.batch} scenarios, split over {n_dev} CPU device(s):")
    print(f"  wall {tb:.3f} s -> {args.batch * args.seconds / tb:,.0f}x real time aggregate")

    # Plain-Python plant: one 2 ms control period (10 substeps of RK4 with stick/stop logic).
    th, om = p.theta_lh, 0.0
    u_seq = (30.0 * np.sin(np.linspace(0, 50, 5000))).tolist()
    t0 = time.perf_counter()
    for u in u_seq:
        th, om = step_py(p, th, om, u, dt, args.substeps)
    per = (time.perf_counter() - t0) / len(u_seq)
    print(f"plain-Python plant: {per * 1e6:.1f} µs per 2 ms control period ({args.substeps} substeps), "
          f"{dt / per:,.0f}x real time")


if __name__ == "__main__":
    main()
