"""Offline identification on logs a real rig writes: glitches, held readings, NaN gaps (issue 12).

* a +1e6° glitch on 10 samples leaves batch LS, the EKF and the UKF within 5 % of the clean-log
  result, and the result names the rejected samples;
* a 5 s dropout with the angle held moves the estimate < 5 %;
* NaN rows (the Pi's run.csv after an ADC fault) are gaps the estimators skip;
* the screen rejects nothing on clean logs of fleet throttles (no false alarms);
* a figure the log cannot determine is reported as not identifiable.
"""

import math

import numpy as np
import pytest

from identification.batch_ls import fit_batch_ls
from identification.cli import main
from identification.experiment import (
    random_steps_reference,
    simulate_closed_loop,
    simulate_open_loop,
    triangle_sweep,
    wltc_like_reference,
)
from identification.kalman import KalmanSettings, fit_ekf, fit_ukf
from identification.logs import Log
from identification.screen import screen_log
from mpc_throttle.model import preset
from mpc_throttle.model.fleet import sample_fleet

FLEET = sample_fleet(2, seed=21).members
DYN = ("J_K", "K_fv_K", "T_c_K")


def _spring_prior(truth):
    n = preset("new").normalised()
    return truth.replace(J=n.J_K * truth.K, K_fv=n.K_fv_K * truth.K, T_c=n.T_c_K * truth.K)


def _steps(truth, seconds, seed):
    return simulate_closed_loop(truth, random_steps_reference(seconds, seed=seed), prior=preset("new"), seed=seed)


def _with_theta(log, theta):
    return Log(log.time_s, log.u_pct, theta, {}, log.comments)


def _moved(res, ref):
    return {k: abs(res.figure(k) / ref.figure(k) - 1) for k in DYN}


@pytest.mark.parametrize("kind", ["steps", "wltc", "sweep"])
@pytest.mark.parametrize("member", [0, 1])
def test_the_screen_rejects_nothing_on_clean_logs(kind, member):
    truth = FLEET[member]
    for noise in (None, 0.05):
        if kind == "sweep":
            log = simulate_open_loop(truth, triangle_sweep(40.0, 20.0, 0.5), seed=5 + member, angle_noise_deg=noise)
        else:
            ref = (random_steps_reference if kind == "steps" else wltc_like_reference)(10.0, seed=member)
            log = simulate_closed_loop(truth, ref, prior=preset("new"), seed=5 + member, angle_noise_deg=noise)
        sc = screen_log(log, preset("new"))
        assert sc.rejected.size == 0, sc.describe()


def test_glitch_held_and_nan_are_rejected_by_rule():
    log = _steps(FLEET[0], 10.0, 3)
    th = log.theta_rad.copy()
    th[1000:1010] += math.radians(1e6)
    th[[2000, 4000]] += math.radians(8.0)  # single in-travel spikes
    th[3000:3500] = th[3000]  # 1 s frozen reading
    th[4500:4520] = np.nan
    sc = screen_log(_with_theta(log, th), preset("new"))
    np.testing.assert_array_equal(sc.outside, np.arange(1000, 1010))
    np.testing.assert_array_equal(sc.spikes, [2000, 4000])
    np.testing.assert_array_equal(sc.held, np.arange(3000, 3500))
    assert int(sc.log.gaps.sum()) == 10 + 2 + 500 + 20
    assert "1000–1009" in sc.describe() and "3000–3499" in sc.describe()


@pytest.mark.parametrize("member", [0, 1])
def test_a_1e6_degree_glitch_on_10_samples(member):
    truth = FLEET[member]
    log = _steps(truth, 6.0, 10 + member)
    th = log.theta_rad.copy()
    th[1500:1510] += math.radians(1e6)
    bad = _with_theta(log, th)
    prior = _spring_prior(truth)
    for fit, kw in ((fit_batch_ls, {}), (fit_ekf, {"prior": prior}), (fit_ukf, {"prior": prior})):
        clean, dirty = fit(log, **kw), fit(bad, **kw)
        moved = _moved(dirty, clean)
        assert max(moved.values()) < 0.05, (fit.__name__, moved)
        assert "rejected as outside the travel: 10 sample(s): 1500–1509" in dirty.describe()
        assert dirty.diagnostics["rejected_outside"] == 10


def test_a_5_s_dropout_with_the_angle_held():
    truth = FLEET[1]
    log = _steps(truth, 12.0, 4)
    th = log.theta_rad.copy()
    th[2000:4500] = th[2000]  # 5 s at 500 Hz
    bad = _with_theta(log, th)
    prior = _spring_prior(truth)
    for fit, kw in ((fit_batch_ls, {}), (fit_ekf, {"prior": prior})):
        clean, dirty = fit(log, **kw), fit(bad, **kw)
        moved = _moved(dirty, clean)
        assert max(moved.values()) < 0.05, (fit.__name__, moved)
        assert dirty.diagnostics["rejected_held"] >= 2500
        assert "held (frozen) reading" in dirty.describe()


def test_nan_rows_are_skipped_by_every_estimator(tmp_path):
    truth = FLEET[0]
    log = _steps(truth, 8.0, 6)
    th = log.theta_rad.copy()
    th[1200:1260] = np.nan  # the ADC fault rows of a run.csv
    p = tmp_path / "run.csv"
    _with_theta(log, th).write(p)
    code = main(["fit", str(p), "--method", "batch-ls"])
    assert code == 0
    bad = _with_theta(log, th)
    assert fit_batch_ls(bad).diagnostics["segments"] == 2
    ref, got = fit_ekf(log, _spring_prior(truth)), fit_ekf(bad, _spring_prior(truth))
    assert got.diagnostics["segments"] == 2
    assert max(_moved(got, ref).values()) < 0.05
    sweep = simulate_open_loop(truth, triangle_sweep(40.0, 20.0, 1.0), seed=2)
    th = sweep.theta_rad.copy()
    th[2500:2600] = np.nan
    from identification.hysteresis import fit_hysteresis

    a, b = fit_hysteresis(sweep), fit_hysteresis(_with_theta(sweep, th))
    for k in ("T_c_K", "m_lh_plus_K", "k_plus_K"):
        assert b.figure(k) == pytest.approx(a.figure(k), rel=0.02)


def test_cli_names_the_rejected_samples(tmp_path, capsys):
    log = _steps(FLEET[0], 6.0, 8)
    th = log.theta_rad.copy()
    th[700:710] += math.radians(1e6)
    p = tmp_path / "glitch.csv"
    _with_theta(log, th).write(p)
    assert main(["fit", str(p), "--method", "batch-ls"]) == 0
    out = capsys.readouterr().out
    assert "rejected as outside the travel: 10 sample(s): 700–709 (t = 1.400–1.418 s)" in out


def test_a_figure_the_log_cannot_determine_is_reported_as_such():
    """Steps above limp-home only: k-/K cannot be told; batch LS and the EKF say so plainly."""
    truth = FLEET[0]
    r = random_steps_reference(6.0, seed=2, lo_deg=20.0, hi_deg=70.0)
    log = simulate_closed_loop(truth, r, prior=preset("new"), seed=2)
    res = fit_batch_ls(log)
    assert "k_minus_K" in res.not_identifiable
    assert "not identifiable from this log" in res.diagnostics["not_identified"]
    assert "NOT IDENTIFIABLE" in res.describe()
    prior = _spring_prior(truth)
    ekf = fit_ekf(log.slice(0.0, 3.0), prior, settings=KalmanSettings(estimate=("J_K", "K_fv_K", "T_c_K", "k_minus_K")))
    assert "k_minus_K" in ekf.not_identifiable and "k_minus_K" not in ekf.std
    assert ekf.figure("k_minus_K") == pytest.approx(prior.normalised().k_minus_K)
    assert "T_c_K" in ekf.identified
