"""Identification accuracy per method and parameter, and what each costs.

    python -m benchmarks.bench_ident                 # every section (≈ 10 min on this machine, loaded)
    python -m benchmarks.bench_ident --sections noise robust mhe-coverage   # issue 12's figures
    python -m benchmarks.bench_ident --sections accuracy cost --methods mhe --cases new

Data (as in the tests, issue 6): the exact plant with ADS1115/potentiometer noise;
*sweep* = open-loop ±40 % triangle, 20 s period, 2 periods, 500 Hz (hysteresis method);
*steps* = 20 s of closed-loop random steps under the experiment controller (batch LS, EKF, UKF,
MHE).  The filters and the MHE take the spring from the hysteresis result on the sweep of the
same throttle (the recommended workflow) and start the dynamic figures from the ``new`` preset.

Sections: ``noise`` (the hysteresis method at angle noise σ = 0.01°, 0.02°, 0.05° before the
ADS1115 quantisation, on 8 throttles, against issue 12's targets), ``robust`` (a +1e6° glitch on
10 samples, a 5 s dropout with the angle held and NaN rows: how far batch LS, EKF and UKF move from
their clean-log result), ``mhe-coverage`` (the MHE from the ``new`` prior on throttles unlike it:
worst error, reported std, and how often the truth is within ±2σ over ``--realisations`` noise
seeds), ``accuracy`` and ``cost`` (below).

Printed (accuracy, cost): the relative error of each identified figure (angles: error in degrees) against the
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


SECTIONS = ("noise", "robust", "mhe-coverage", "accuracy", "cost")
#: issue 12: angle noise σ [°] → (θ_lh± tolerance [°], torque-figure tolerance [-])
NOISE_TOL = {0.01: (0.1, 0.02), 0.02: (0.15, 0.03), 0.05: (0.3, 0.05)}
_TORQUES = ("T_c_K", "m_lh_minus_K", "m_lh_plus_K", "k_minus_K", "k_plus_K")


def _noise_section() -> bool:
    """The hysteresis method on a ±40 %/20 s sweep through ADS1115 quantisation with angle noise σ.

    10 noise seeds × 3 throttles (``new``, ``aged_350k`` and a fleet member drawn per seed); a figure
    passes when it is identified and within issue 12's target on ≥ 90 % of the 30 fits.
    """
    from identification.regressors import RegressionError
    from mpc_throttle.model.fleet import sample_fleet

    fleet = sample_fleet(10, seed=5).members
    u = triangle_sweep(40.0, 20.0, 2.0)
    print("\nHysteresis method, ±40 %/20 s sweep, angle noise σ before the ADS1115 quantisation: 10 seeds × "
          "(new, aged_350k, a fleet member per seed); worst / p90 error and share within issue 12's target "
          "('!' = share < 90 %)")
    ok_all = True
    for sigma, (tol_deg, tol) in NOISE_TOL.items():
        errs: dict[str, list[float]] = {k: [] for k in ("theta_lh_minus", "theta_lh_plus") + _TORQUES}
        t0 = time.perf_counter()
        n = 0
        for seed in range(10):
            for j, truth in enumerate((preset("new"), preset("aged_350k"), fleet[seed])):
                n += 1
                try:
                    res = fit_hysteresis(simulate_open_loop(truth, u, seed=100 * seed + j, angle_noise_deg=sigma))
                except RegressionError:
                    continue
                e = relative_errors(res, truth)
                for k in errs:
                    if k in res.identified:
                        errs[k].append(abs(math.degrees(e[k])) if k.startswith("theta") else abs(e[k]))
        cells = []
        for k, v in errs.items():
            lim = tol_deg if k.startswith("theta") else tol
            share = sum(x <= lim for x in v) / n
            bad = share < 0.9
            ok_all &= not bad
            worst, p90 = (max(v), float(np.percentile(v, 90))) if v else (math.nan, math.nan)
            unit = (lambda x: f"{x:.3f}°") if k.startswith("theta") else (lambda x: f"{100 * x:.2f}%")
            cells.append(f"{k}={unit(worst)}/{unit(p90)}/{100 * share:.0f}%" + ("!" if bad else ""))
        per = (time.perf_counter() - t0) / n
        print(f"  σ = {sigma:.2f}°  (targets {tol_deg}°, {100 * tol:.0f} %; {per:.2f} s/fit)  " + "  ".join(cells))
    return ok_all


def _robust_section() -> bool:
    """Outliers, dropouts and NaN rows: how far each method moves from its clean-log result."""
    from identification.logs import Log

    truth = preset("aged_350k")
    n0 = preset("new").normalised()
    prior = truth.replace(J=n0.J_K * truth.K, K_fv=n0.K_fv_K * truth.K, T_c=n0.T_c_K * truth.K)
    log = simulate_closed_loop(truth, random_steps_reference(12.0, seed=2), prior=preset("new"), seed=8)
    th = log.theta_rad
    cases = {"+1e6° glitch, 10 samples": np.where((np.arange(len(log)) >= 3000) & (np.arange(len(log)) < 3010),
                                                   th + math.radians(1e6), th),
             "5 s dropout, angle held": np.where((np.arange(len(log)) >= 1500) & (np.arange(len(log)) < 4000),
                                                  th[1500], th),
             "NaN rows (ADC fault), 0.2 s": np.where((np.arange(len(log)) >= 2000) & (np.arange(len(log)) < 2100),
                                                      np.nan, th)}
    print("\nOutliers and dropouts (aged_350k, 12 s of closed-loop steps): largest change of J/K, K_fv/K, T_c/K "
          "against the clean-log result (target < 5 %)")
    ok_all = True
    fits = {"batch-ls": lambda lg: fit_batch_ls(lg), "ekf": lambda lg: fit_ekf(lg, prior),
            "ukf": lambda lg: fit_ukf(lg, prior)}
    for name, fit in fits.items():
        clean = fit(log)
        cells = []
        for case, theta in cases.items():
            res = fit(Log(log.time_s, log.u_pct, theta))
            moved = max(abs(res.figure(k) / clean.figure(k) - 1) for k in ("J_K", "K_fv_K", "T_c_K"))
            rejected = res.diagnostics.get("rejected_outside", 0) + res.diagnostics.get("rejected_held", 0)
            ok_all &= moved < 0.05
            cells.append(f"{case}: {100 * moved:.3f} %{'' if moved < 0.05 else '!'} ({rejected} rejected)")
        print(f"  {name:<9} " + "   ".join(cells))
    return ok_all


def _mhe_coverage_section(n: int) -> bool:
    """MHE from the ``new`` prior on throttles unlike it: errors, and how often the truth is within ±2σ."""
    from identification.experiment import shifted_limp_home
    from mpc_throttle.model.fleet import sample_fleet

    new = preset("new")
    throttles = {"shifted": shifted_limp_home(new), "fleet33": sample_fleet(1, seed=33).members[0]}
    r = random_steps_reference(6.0, seed=7)
    print(f"\nMHE from the new prior, 6 s of closed-loop steps, stride 0.25 s, {n} noise realisations: "
          "worst error, median reported std, truth within ±2σ (target ≥ 90 %, and within 5 % or not identifiable)")
    ok_all = True
    for name, truth in throttles.items():
        t = truth.normalised()
        hits: dict[str, int] = {}
        worst: dict[str, float] = {}
        stds: dict[str, list[float]] = {}
        t0 = time.perf_counter()
        for seed in range(n):
            res = fit_mhe(simulate_closed_loop(truth, r, prior=new, seed=1000 + seed), new,
                          settings=MHESettings(stride_s=0.25))
            for k in res.identified:
                if k.startswith("theta"):
                    continue
                ref = float(getattr(t, k))
                if k == "m_lh_plus_K" and "theta_lh_plus" not in res.identified:  # the line at the edge used
                    ref = t.m_lh_plus_K + t.k_plus_K * (float(res.params.theta_lh_plus) - float(truth.theta_lh_plus))
                if k == "m_lh_minus_K" and "theta_lh_minus" not in res.identified:
                    d = float(truth.theta_lh_minus) - float(res.params.theta_lh_minus)
                    ref = t.m_lh_minus_K + t.k_minus_K * d
                hits[k] = hits.get(k, 0) + int(abs(res.figure(k) - ref) <= 2 * res.std[k])
                worst[k] = max(worst.get(k, 0.0), abs(res.figure(k) / ref - 1))
                stds.setdefault(k, []).append(res.std[k] / abs(ref))
        cells = []
        for k in hits:
            good = hits[k] >= 0.9 * n and worst[k] < 0.05
            ok_all &= good
            cells.append(f"{k}: {100 * worst[k]:.2f} %, σ {100 * float(np.median(stds[k])):.2f} %, "
                         f"{hits[k]}/{n}{'' if good else '!'}")
        print(f"  {name:<8} ({(time.perf_counter() - t0) / n:.1f} s/fit)  " + "   ".join(cells))
        print(f"           not identifiable from these logs: {', '.join(res.not_identifiable) or 'none'}")
    return ok_all


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="+", default=["new", "aged_350k", "random"])
    ap.add_argument("--methods", nargs="+", default=["hysteresis", "batch-ls", "ekf", "ukf", "mhe"])
    ap.add_argument("--mhe-stride", type=float, default=0.05, help="MHE window shift [s] (0.05 = 20 Hz)")
    ap.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=list(SECTIONS),
                    help="accuracy (issue 6 table), noise (hysteresis at σ = 0.01/0.02/0.05°), robust (glitch, "
                         "dropout, NaN rows), mhe-coverage (±2σ over 20 noise realisations), cost")
    ap.add_argument("--realisations", type=int, default=20, help="noise realisations of mhe-coverage")
    args = ap.parse_args(argv)
    all_ok = True
    if "noise" in args.sections:
        all_ok &= _noise_section()
    if "robust" in args.sections:
        all_ok &= _robust_section()
    if "mhe-coverage" in args.sections:
        all_ok &= _mhe_coverage_section(args.realisations)
    if "accuracy" not in args.sections and "cost" not in args.sections:
        print("\nall within tolerance" if all_ok else "\nsome figures are OUTSIDE the tolerance (marked '!')")
        return 0
    cases = _cases(args.cases) if "accuracy" in args.sections else {}
    if cases:
        print("\nIdentification accuracy (relative error, angles in degrees; '!' = outside the issue-6 tolerance)")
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

    if "cost" in args.sections and "mhe" in args.methods:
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

    if "cost" not in args.sections:
        print("\nall within tolerance" if all_ok else "\nsome figures are OUTSIDE the tolerance (marked '!')")
        return 0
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
