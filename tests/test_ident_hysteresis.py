"""The spec's hysteresis method (ch. 4, Figure 11, eq. 8–10) on simulated sweeps.

Exact plant with sensor noise (ADS1115 quantisation and noise), ±40 % / 20 s / 2 periods at 500 Hz,
for the ``new`` and ``aged_350k`` presets and a random parameter draw.  Tolerances of issue 6:
θ_lh± within 0.3°, T_c/K, m_lh±/K and k±/K within 5 %.
"""

import math

import numpy as np
import pytest

from identification.experiment import random_params, simulate_open_loop, triangle_sweep
from identification.hysteresis import HysteresisFit, HysteresisSettings, fit_hysteresis, plot_hysteresis
from identification.logs import Log
from identification.regressors import RegressionError
from identification.result import relative_errors
from mpc_throttle.model import preset
from mpc_throttle.model.fleet import sample_fleet

CASES = {"new": preset("new"), "aged_350k": preset("aged_350k"), "random": random_params(7)}
RELATIVE = ("T_c_K", "m_lh_minus_K", "m_lh_plus_K", "k_minus_K", "k_plus_K")


@pytest.fixture(scope="module")
def sweeps():
    u = triangle_sweep(40.0, 20.0, 2.0, 0.002)
    return {name: simulate_open_loop(p, u, seed=11 + i) for i, (name, p) in enumerate(CASES.items())}


def _check(res, truth):
    err = relative_errors(res, truth)
    for name in RELATIVE:
        assert abs(err[name]) < 0.05, (name, err[name])
    for name in ("theta_lh_minus", "theta_lh_plus"):
        assert abs(math.degrees(err[name])) < 0.3, (name, math.degrees(err[name]))
    return err


@pytest.mark.parametrize("name", list(CASES))
def test_hysteresis_recovers_the_static_figures(sweeps, name):
    truth = CASES[name]
    res = fit_hysteresis(sweeps[name])  # prior: the new preset, whatever the truth
    err = _check(res, truth)
    # eq. 10: the limp-home angle is the middle of the region
    assert res.diagnostics["theta_lh_deg"] == pytest.approx(math.degrees(truth.theta_lh), abs=0.3)
    # the uncertainty is honest: each error within 5 standard deviations (or tiny)
    for k, e in err.items():
        scale = 1.0 if k.startswith("theta") else abs(float(getattr(truth.normalised(), k)))
        assert abs(e) * scale <= 5 * res.std[k] + 0.003 * scale, k
    fit = res.diagnostics["fit"]
    assert isinstance(fit, HysteresisFit)
    # spec eq. 8 and 9 from the extrapolated points (the six lines, which start the joint fit)
    six = res.diagnostics["six_line"]
    assert six["m_lh_plus_K"] == pytest.approx(0.5 * (fit.A3 + fit.B3))
    assert six["m_lh_minus_K"] == pytest.approx(-0.5 * (fit.A2 + fit.B2))
    # and the joint fit reports the same preloads
    for k in ("m_lh_plus_K", "m_lh_minus_K"):
        assert res.figure(k) == pytest.approx(six[k], rel=0.01)


def test_velocity_terms_matter_for_this_sweep(sweeps):
    """Without the dynamic terms the fast upper region biases k+/K well beyond 5 % (DESIGN note)."""
    truth = CASES["new"]
    res = fit_hysteresis(sweeps["new"], settings=HysteresisSettings(dynamic=False, omega_static=1e9))
    err = relative_errors(res, truth)
    assert abs(err["k_plus_K"]) > 0.05 or abs(err["m_lh_plus_K"]) > 0.05


def test_robust_to_outliers_and_a_plate_that_does_not_move():
    truth = CASES["aged_350k"]
    u = triangle_sweep(40.0, 20.0, 2.0, 0.002)
    # a 2 s hold in the middle of a ramp: the plate settles and sticks (samples without information)
    u = np.concatenate([u[:3000], np.full(1000, u[3000]), u[3000:]])
    log = simulate_open_loop(truth, u, seed=4)
    rng = np.random.default_rng(2)
    th = log.theta_rad.copy()
    bad = rng.choice(len(th), size=60, replace=False)
    th[bad] += np.radians(rng.choice([-3.0, 3.0], size=60))  # spikes (a loose connector)
    _check(fit_hysteresis(Log(log.time_s, log.u_pct, th)), truth)


def test_a_sweep_that_never_leaves_limp_home_fails_clearly():
    u = triangle_sweep(8.0, 20.0, 1.0, 0.002)
    log = simulate_open_loop(preset("new"), u, seed=1)
    with pytest.raises(RegressionError, match="sweep"):
        fit_hysteresis(log)


def test_a_weak_motor_that_the_sweep_cannot_drive_through_the_band_is_told_so():
    """K at 55 % of ``new``: ±40 % duty no longer beats the preload plus friction above limp-home
    ((m_lh+ + T_c)/K ≈ 40.4 %), so the plate never leaves the band upwards; the error names the sweep
    amplitude, not the (ADC-level) noise."""
    new = preset("new")
    log = simulate_open_loop(new.replace(K=0.55 * new.K), triangle_sweep(40.0, 20.0, 2.0, 0.002), seed=9)
    with pytest.raises(RegressionError, match="never slid above") as exc:
        fit_hysteresis(log)
    assert "larger amplitude" in str(exc.value) and "angle noise measured" not in str(exc.value)


def test_plot_is_written(sweeps, tmp_path):
    res = fit_hysteresis(sweeps["new"])
    out = tmp_path / "fit.png"
    plot_hysteresis(sweeps["new"], res, str(out))
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_slow_sweep_works_too():
    """60 s period: the plate crosses limp-home at ≈ 7 mrad/s, which the motion detector must see."""
    truth = CASES["aged_350k"]
    log = simulate_open_loop(truth, triangle_sweep(40.0, 60.0, 1.0, 0.002), seed=13)
    _check(fit_hysteresis(log, prior=preset("cold")), truth)


# Issue 12: a ±40 %/20 s sweep through the ADS1115 quantisation with angle noise σ before it.
# Targets: θ_lh± within 0.1°, 0.15°, 0.3° and torque figures within 2 %, 3 %, 5 % at σ = 0.01°,
# 0.02°, 0.05°.  Rule: on 10 seeded fleet throttles (a fleet seed per σ, a noise seed per throttle),
# every figure is identified and within its target on ≥ 9 of them (90 %).
NOISY = {0.01: (0.1, 0.02, 31), 0.02: (0.15, 0.03, 32), 0.05: (0.3, 0.05, 33)}
NOISY_FIGURES = ("theta_lh_minus", "theta_lh_plus", "T_c_K", "m_lh_minus_K", "m_lh_plus_K", "k_minus_K", "k_plus_K")


@pytest.mark.parametrize("sigma_deg", list(NOISY))
def test_noisy_sensor_on_ten_fleet_throttles(sigma_deg):
    tol_deg, tol, fleet_seed = NOISY[sigma_deg]
    u = triangle_sweep(40.0, 20.0, 2.0, 0.002)
    inside = dict.fromkeys(NOISY_FIGURES, 0)
    members = sample_fleet(10, seed=fleet_seed).members
    for i, truth in enumerate(members):
        log = simulate_open_loop(truth, u, seed=500 + 10 * fleet_seed + i, angle_noise_deg=sigma_deg)
        try:
            res = fit_hysteresis(log)
        except RegressionError:
            # a weak-motor unit that ±40 % does not drive through its band: a miss for every figure
            continue
        # the noise the method used is the one in the log
        assert res.diagnostics["angle_noise_deg"] == pytest.approx(sigma_deg, rel=0.1)
        err = relative_errors(res, truth)
        for k in NOISY_FIGURES:
            if k not in res.identified:
                continue
            e = abs(math.degrees(err[k])) if k.startswith("theta") else abs(err[k])
            inside[k] += int(e <= (tol_deg if k.startswith("theta") else tol))
    assert min(inside.values()) >= 9, inside


def test_the_joint_fit_beats_the_six_lines_on_k_minus():
    """Why the figures come from the joint fit: the six lines' k-/K is biased (J/K leaks into the
    short transients below limp-home); the joint fit with the edges as parameters is not."""
    truth = preset("aged_350k")
    log = simulate_open_loop(truth, triangle_sweep(40.0, 20.0, 2.0, 0.002), seed=9, angle_noise_deg=None)
    res = fit_hysteresis(log)
    six = fit_hysteresis(log, settings=HysteresisSettings(joint=False))
    t = truth.normalised().k_minus_K
    assert abs(res.figure("k_minus_K") / t - 1) < 0.005
    assert abs(six.figure("k_minus_K") / t - 1) > 2 * abs(res.figure("k_minus_K") / t - 1)
    assert res.diagnostics["six_line"]["k_minus_K"] == pytest.approx(six.figure("k_minus_K"))


def test_noise_too_high_for_the_sweep_names_the_noise_not_the_sweep():
    """σ = 0.3° on a throttle with a 2° band: the error gives the measured noise and the band speed."""
    truth = preset("new").replace(theta_lh_minus=math.radians(9.0), theta_lh_plus=math.radians(10.5))
    log = simulate_open_loop(truth, triangle_sweep(40.0, 20.0, 1.0, 0.002), seed=5, angle_noise_deg=0.3)
    with pytest.raises(RegressionError) as exc:
        fit_hysteresis(log)
    msg = str(exc.value)
    assert "angle noise measured from the log is 0.3" in msg and "°/s" in msg
    assert "triangular sweep" not in msg


def test_degrades_gracefully_the_std_grows_with_the_noise():
    truth = preset("new")
    u = triangle_sweep(40.0, 20.0, 2.0, 0.002)
    stds = []
    for sigma in (0.02, 0.1):
        res = fit_hysteresis(simulate_open_loop(truth, u, seed=8, angle_noise_deg=sigma))
        err = relative_errors(res, truth)
        n = truth.normalised()
        for k in ("T_c_K", "m_lh_plus_K", "k_plus_K", "theta_lh_plus"):
            scale = 1.0 if k.startswith("theta") else abs(float(getattr(n, k)))
            assert abs(err[k]) * scale <= 3 * res.std[k] + 1e-3 * scale, k
        stds.append(res.std["m_lh_plus_K"])
    assert stds[1] > 2 * stds[0]
