"""What each MPC design choice is worth on the drive cycles: plain RMS, settled RMS, reversals of u.

Runs the benchmark's closed loop (exact plant, ADS1115 chain, 400 °/s setpoint limit, seeded
noise shared by every variant) for the PID, MRAC and MPC variants on selected cycles and both
throttles, controllers built for ``new`` (the default matrix without adaptation), and prints one
row per variant and throttle, averaged over the cycles:

    python -m benchmarks.bench_mpc_choices                      # all cycles, full length
    python -m benchmarks.bench_mpc_choices --seconds 300 --cycle wltc3b --cycle us06

Variants: ``pid`` without and with the preview (the feed-forward of the shaped reference's next
move), ``mrac``, and the MPC as it was before (no preview, q_ω = 0.5, σ_ω = 0.05 rad/s, σ_d =
0.05 %), with the preview only (the ramp ahead in the QP, :mod:`mpc_throttle.control.mpc.preview`),
with the observer and weight change only (σ_ω = 0.01 rad/s, σ_d = 0.2 %, q_ω = 0.3), and with
both (the default).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from benchmarks.loop.closed_loop import LoopInputs, LoopSettings, run_loops
from benchmarks.loop.metrics import tracking_metrics
from benchmarks.vehicle.reference import reference_trace
from mpc_throttle.control.mpc import ExplicitMPCJax, ExplicitSettings, MPCSettings
from mpc_throttle.control.mrac import MRAC
from mpc_throttle.control.pid import PID
from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S, shape_reference
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import preset
from mpc_throttle.model.timing import CONTROL_PERIOD_S, CONTROL_RATE_HZ

CYCLES = ("nedc", "wltc3b", "ftp75", "hwfet", "us06")
FIGURES = ("rms_deg", "rms_settled_deg", "reversals_per_s")


def _variants(calib: ThrottleParams, mpc_settings: dict[str, MPCSettings]):
    dt = CONTROL_PERIOD_S
    out = {"pid": (PID(dt=dt), False), "pid+preview": (PID(dt=dt), True), "mrac": (MRAC(dt=dt), False)}
    for name, s in mpc_settings.items():
        law = ExplicitMPCJax.from_params(calib, ExplicitSettings(mpc=s))
        out[name] = (law, s.preview)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycle", action="append", help=f"cycle (repeatable; default {', '.join(CYCLES)})")
    ap.add_argument("--seconds", type=float, default=None, help="cut every cycle to this many seconds")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default=None, help="comma-separated variants to run (default: all)")
    args = ap.parse_args(argv)
    cycles = tuple(args.cycle or CYCLES)
    calib = preset("new")
    throttles = {"new": preset("new"), "aged_350k": preset("aged_350k")}
    base = MPCSettings()
    # the settings before the preview and the observer/weight change (docs/mpc.md, "design choices")
    before = replace(base, preview=False, q_omega=0.5, sigma_omega=0.05, sigma_d=0.05)
    mpc_settings = {"mpc-before": before, "mpc+preview": replace(before, preview=True),
                    "mpc+observer": replace(base, preview=False), "mpc (default)": base}
    variants = _variants(calib, mpc_settings)
    if args.only:
        keep = [v.strip() for v in args.only.split(",")]
        variants = {k: v for k, v in variants.items() if k in keep}

    raw = {}
    for c in cycles:
        a = np.asarray(reference_trace(c, rate_hz=CONTROL_RATE_HZ).alpha_ref, dtype=float)
        raw[c] = a if args.seconds is None else a[: int(round(args.seconds * CONTROL_RATE_HZ))]
    lanes = [(c, th) for c in cycles for th in throttles]
    n = max(len(raw[c]) for c in cycles)
    A = np.stack([np.r_[raw[c], np.full(n - len(raw[c]), raw[c][-1])] for c, _ in lanes])
    R = shape_reference(A, DEFAULT_REF_RATE_DEG_S, CONTROL_PERIOD_S)
    rng = np.random.default_rng(args.seed)
    noise = {c: rng.standard_normal((n, 2)) for c in cycles}
    N = np.stack([noise[c] for c, _ in lanes])
    p_a = ThrottleParams.stack([throttles[th] for _, th in lanes])
    p_c = ThrottleParams.stack([calib] * len(lanes))
    print(f"cycles {', '.join(cycles)}{'' if args.seconds is None else f' (first {args.seconds:.0f} s)'}, "
          f"throttles new/aged_350k, controllers built for new, seed {args.seed}; means over the cycles")
    print(f"{'variant':<16}{'throttle':<11}" + "".join(f"{f:>18}" for f in FIGURES) + f"{'wall s':>9}")
    for name, (law, preview) in variants.items():
        t0 = time.perf_counter()
        res = run_loops(law, p_c, p_a, p_a, LoopInputs(R, np.zeros_like(R), N, A if preview else None),
                        LoopSettings(dt=CONTROL_PERIOD_S))
        wall = time.perf_counter() - t0
        for th in throttles:
            rows = []
            for i, (c, t_name) in enumerate(lanes):
                if t_name != th:
                    continue
                m = len(raw[c])
                rows.append(tracking_metrics(R[i, :m], res.theta[i, :m], res.u[i, :m], throttles[th],
                                             CONTROL_PERIOD_S))
            means = [np.mean([r[f] for r in rows]) for f in FIGURES]
            print(f"{name:<16}{th:<11}" + "".join(f"{v:>18.4f}" for v in means) + f"{wall:>9.0f}")


if __name__ == "__main__":
    main()
