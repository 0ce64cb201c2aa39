"""Identification accuracy per method and parameter, and what each costs.

    python -m benchmarks.bench_ident                 # all methods, new / aged_350k / random draw
    python -m benchmarks.bench_ident --methods mhe --cases new

Data (as in the tests, issue 6): the exact plant with ADS1115/potentiometer noise;
*sweep* = open-loop ±40 % triangle, 20 s period, 2 periods, 500 Hz (hysteresis method);
*steps* = 20 s of closed-loop random steps under the experiment controller (batch LS, EKF, UKF,
MHE).  The filters and the MHE take the spring from the hysteresis result on the sweep of the
same throttle (the recommended workflow) and start the dynamic figures from the ``new`` preset.

Printed: the relative error of each identified figure (angles: error in degrees) against the
issue's tolerance, the wall time per fit, the MHE cost per 1 s window (and so the rate it can run
at), the online estimator's cost per sample and its tracking of an aging step, and the tanh-friction
EKF that motivates the stick-capable filter model.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from identification.batch_ls import fit_batch_ls
from identification.experiment import (
    random_params,
    random_steps_reference,
    simulate_closed_loop,
    simulate_open_loop,
    triangle_sweep,
    wltc_like_reference,
)
from identification.hysteresis import fit_hysteresis
from identification.kalman import KalmanSettings, fit_ekf, fit_ukf
from identification.mhe import MHESettings, MovingHorizonEstimator, fit_mhe
from identification.online import OnlineEstimator, prior_vector
from identification.regressors import NAMES, noise_sigma
from identification.result import relative_errors
from mpc_throttle.model.presets import preset

__all__ = ["main"]

TOL = {"theta_lh_minus": 0.3, "theta_lh_plus": 0.3, "T_c_K": 0.05, "m_lh_minus_K": 0.05, "m_lh_plus_K": 0.05,
       "k_minus_K": 0.05, "k_plus_K": 0.05, "J_K": 0.10, "K_fv_K": 0.10}


def _cases(names):
    all_cases = {"new": preset("new"), "aged_350k": preset("aged_350k"), "random": random_params(7)}
    return {n: all_cases[n] for n in names}


def _row(case, method, res, truth, seconds):
    err = relative_errors(res, truth)
    cells = []
    worst_ok = True
    for k in TOL:
        if k not in err:
            continue
        e = err[k]
        if k.startswith("theta"):
            v = math.degrees(e)
            ok = abs(v) <= TOL[k]
            cells.append(f"{k}={v:+.3f}°{'' if ok else '!'}")
        else:
            ok = abs(e) <= TOL[k]
            cells.append(f"{k}={100 * e:+.2f}%{'' if ok else '!'}")
        worst_ok &= ok
    print(f"  {case:<10} {method:<11} {seconds * 1e3:8.0f} ms  {'ok  ' if worst_ok else 'MISS'}  " + "  ".join(cells))
    return worst_ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="+", default=["new", "aged_350k", "random"])
    ap.add_argument("--methods", nargs="+", default=["hysteresis", "batch-ls", "ekf", "ukf", "mhe"])
    ap.add_argument("--mhe-stride", type=float, default=0.05, help="MHE window shift [s] (0.05 = 20 Hz)")
    args = ap.parse_args(argv)
    cases = _cases(args.cases)
    print("Identification accuracy (relative error, angles in degrees; '!' = outside the issue-6 tolerance)")
    all_ok = True
    n0 = preset("new").normalised()
    r_steps = random_steps_reference(20.0, seed=1)
    for name, truth in cases.items():
        sweep = simulate_open_loop(truth, triangle_sweep(40.0, 20.0, 2.0), seed=11)
        steps = simulate_closed_loop(truth, r_steps, prior=preset("new"), seed=21)
        t0 = time.perf_counter()
        hyst = fit_hysteresis(sweep)
        t_h = time.perf_counter() - t0
        # the recommended workflow: spring from the hysteresis method, dynamics from the new preset
        spring = hyst.params.replace(J=n0.J_K * hyst.K, K_fv=n0.K_fv_K * hyst.K, T_c=n0.T_c_K * hyst.K)
        if "hysteresis" in args.methods:
            all_ok &= _row(name, "hysteresis", hyst, truth, t_h)
        for method in args.methods:
            if method == "hysteresis":
                continue
            t0 = time.perf_counter()
            if method == "batch-ls":
                res = fit_batch_ls(steps)
            elif method == "ekf":
                res = fit_ekf(steps, spring)
            elif method == "ukf":
                res = fit_ukf(steps, spring)
            elif method == "mhe":
                res = fit_mhe(steps, spring, settings=MHESettings(stride_s=args.mhe_stride))
            else:
                raise SystemExit(f"unknown method {method!r}")
            all_ok &= _row(name, method, res, truth, time.perf_counter() - t0)

    if "mhe" in args.methods:
        truth = preset("new")
        log = simulate_closed_loop(truth, r_steps, seed=21)
        est = MovingHorizonEstimator(truth, log.dt, MHESettings(), noise_sigma(log.theta_rad))
        N = est.N
        est.solve_window(log.u_pct[:N], log.theta_rad[:N])  # compile
        times = []
        for start in range(est.stride, 4000, est.stride):
            t0 = time.perf_counter()
            est.solve_window(log.u_pct[start:start + N], log.theta_rad[start:start + N])
            times.append(time.perf_counter() - t0)
        ms = 1e3 * np.median(times)
        print(f"\nMHE: {N}-sample (1 s) window, {MHESettings().iterations} LM iterations per window: "
              f"median {ms:.1f} ms, p90 {1e3 * np.percentile(times, 90):.1f} ms per window "
              f"→ up to {1e3 / ms:.0f} Hz (target ≥ 20 Hz: {'met' if ms <= 50 else 'NOT met'})")

    # online: cost per sample and tracking of the aging step
    r = wltc_like_reference(55.0, seed=2)
    log = simulate_closed_loop(preset("new"), r, seed=4, switch=(20.0, preset("aged_350k")))
    est = OnlineEstimator(preset("new"))
    aged_tc = prior_vector(preset("aged_350k"))[NAMES.index("T_c_K")]
    t_within = None
    t0 = time.perf_counter()
    for k in range(len(log)):
        est.update(float(log.u_pct[k]), float(log.theta_rad[k]))
        if k % 250 == 0 and k * log.dt > 20.0:
            ok = abs(est.estimate["T_c_K"] / aged_tc - 1) < 0.05
            t_within = (t_within or k * log.dt) if ok else None
    per = (time.perf_counter() - t0) / len(log)
    print(f"\nOnline RLS: {per * 1e6:.1f} µs per sample (plain NumPy), {est.rows} accepted rows of {len(log)}; "
          f"T_c/K within 5 % of aged_350k from {('%.1f s' % (t_within - 20.0)) if t_within else 'never'} "
          "after the step (target ≤ 30 s)")

    # why the filters use stick-capable friction
    truth = preset("new")
    log = simulate_closed_loop(truth, r_steps[:4000], seed=21)
    tanh = fit_ekf(log, truth, settings=KalmanSettings(friction="tanh", substeps=8))
    stick = fit_ekf(log, truth)
    e_tanh = 100 * relative_errors(tanh, truth)["T_c_K"]
    e_stick = 100 * relative_errors(stick, truth)["T_c_K"]
    print(f"EKF on 8 s of closed-loop steps, T_c/K error: tanh friction {e_tanh:+.1f} %, "
          f"stick friction {e_stick:+.1f} %")
    print("\nall within tolerance" if all_ok else "\nsome figures are OUTSIDE the tolerance (marked '!')")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
