"""Online RLS with forgetting and excitation gate: aging, long constant references, agreement with batch."""

import math
import subprocess
import sys

import numpy as np
import pytest

from identification.batch_ls import solve_regression
from identification.experiment import simulate_closed_loop, wltc_like_reference
from identification.online import OnlineError, OnlineEstimator, OnlineSettings, prior_vector, rls_init, rls_update
from identification.regressors import NAMES, build_regression
from mpc_throttle.model import ThrottleParams, preset

T_SWITCH = 20.0


@pytest.fixture(scope="module")
def aging_log():
    """WLTC-like reference; the plant changes from ``new`` to ``aged_350k`` at 20 s."""
    r = wltc_like_reference(T_SWITCH + 35.0, 0.002, seed=2)
    return simulate_closed_loop(preset("new"), r, seed=4, switch=(T_SWITCH, preset("aged_350k")))


def _run(est, log, every=250):
    times, ests, pubs = [], [], []
    for k in range(len(log)):
        out = est.update(float(log.u_pct[k]), float(log.theta_rad[k]))
        if out is not None:
            assert isinstance(out, ThrottleParams)
            pubs.append((k * log.dt, out))
        if k % every == 0:
            times.append(k * log.dt)
            ests.append(np.array([est.estimate[n] for n in NAMES]))
    return np.array(times), np.array(ests), pubs


def test_tracks_aging_within_30_s(aging_log):
    est = OnlineEstimator(preset("new"))
    t, e, pubs = _run(est, aging_log)
    new, aged = prior_vector(preset("new")), prior_vector(preset("aged_350k"))
    i_tc = NAMES.index("T_c_K")
    before = (t > 10.0) & (t < T_SWITCH)
    assert np.all(np.abs(e[before, i_tc] / new[i_tc] - 1) < 0.05)
    after = t >= T_SWITCH + 30.0
    assert after.any()
    assert np.all(np.abs(e[after, i_tc] / aged[i_tc] - 1) < 0.05)
    # the excitation monitor: WLTC-like driving informs the dynamic and upper-spring figures,
    # never the lower spring (the plate stays above limp-home)
    ex = est.excitation
    assert min(ex[n] for n in ("J_K", "K_fv_K", "T_c_K", "m_lh_plus_K", "k_plus_K")) > 20
    assert ex["k_minus_K"] == pytest.approx(1.0) and ex["m_lh_minus_K"] == pytest.approx(1.0)
    # the other dynamic figures follow too
    for name in ("J_K", "K_fv_K"):
        i = NAMES.index(name)
        assert abs(e[-1, i] / aged[i] - 1) < 0.10, name
    # the offers move gradually (≤ max_step per offer) and end near the aged throttle
    tc = [p.T_c / p.K for _, p in pubs]
    steps = np.abs(np.diff(tc)) / np.array(tc[:-1])
    assert steps.max() <= est.settings.max_step + 1e-9
    assert abs(tc[-1] / aged[i_tc] - 1) < 0.05
    # the offers keep the prior's K, limp-home edges and stops (only the fitted figures change)
    last = pubs[-1][1]
    assert last.K == preset("new").K and last.theta_lh_plus == preset("new").theta_lh_plus


def test_constant_reference_for_ten_minutes_neither_drifts_nor_winds_up():
    r = np.full(300_000, math.radians(30.0))
    log = simulate_closed_loop(preset("new"), r, seed=8)
    est = OnlineEstimator(preset("new"))
    P0 = np.diag(np.linalg.inv(est.state.R0))
    _, e, pubs = _run(est, log, every=5000)
    truth = prior_vector(preset("new"))
    assert np.all(np.isfinite(e))
    assert np.max(np.abs(e / truth - 1)) < 0.03  # no drift from noise or stick-slip hunting
    P = np.diag(np.linalg.inv(est.state.R))
    assert np.all(P <= P0 * (1 + 1e-9))  # covariance bounded by the prior's (no wind-up)
    assert est.rejected > 0.99 * len(log)  # the gate kept nearly everything out
    # the excitation monitor: at most the brief start-up transient informed anything
    assert min(est.excitation.values()) >= 1.0 - 1e-9
    for _, p in pubs:
        assert abs(p.T_c / preset("new").T_c - 1) < 0.03


def test_online_rows_equal_batch_rows_and_rls_equals_least_squares(aging_log):
    """Cross-implementation: the per-sample rows are the batch rows; with λ = 1 and a vanishing
    prior the recursive estimate is the least-squares solution of those rows."""
    log = aging_log.slice(0.0, T_SWITCH)
    s = OnlineSettings(forgetting=1.0, prior_rel_std=1e4, M=6)
    prior = preset("new")
    est = OnlineEstimator(prior, s)
    rows = []
    orig = est._row

    def spy():
        phi, y = orig()
        if phi is not None:
            rows.append((phi.copy(), y))
        return phi, y

    est._row = spy
    for k in range(len(log)):
        est.update(float(log.u_pct[k]), float(log.theta_rad[k]))
    band = (prior.theta_lh_minus - s.band_margin, prior.theta_lh_plus + s.band_margin)
    reg = build_regression(log.theta_rad, log.u_pct, log.dt, prior.theta_lh_minus, prior.theta_lh_plus, M=6,
                           omega_min=s.omega_min, theta_limits=(prior.theta_min, prior.theta_max),
                           exclude_band=band)
    Phi = np.array([r[0] for r in rows])
    y = np.array([r[1] for r in rows])
    assert Phi.shape == reg.Phi.shape
    np.testing.assert_allclose(Phi, reg.Phi, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(y, reg.y, rtol=1e-9, atol=1e-9)
    ls = np.linalg.lstsq(reg.Phi, reg.y, rcond=None)[0]
    identified = [i for i, n in enumerate(NAMES) if n not in ("m_lh_minus_K", "k_minus_K")]
    np.testing.assert_allclose(est.state.p[identified], ls[identified], rtol=1e-5)
    # and the batch solver with a negligible prior agrees as well
    p_b, *_ = solve_regression(reg, prior_vector(prior), np.full(7, 1e6), None, 1)
    np.testing.assert_allclose(p_b[identified], ls[identified], rtol=1e-6)


def test_rls_update_is_pure():
    s = rls_init(np.ones(7), 0.5)
    phi = np.arange(7.0)
    a = rls_update(s, phi, 3.0, 0.99, 0.1)
    b = rls_update(s, phi, 3.0, 0.99, 0.1)
    np.testing.assert_array_equal(a.p, b.p)
    np.testing.assert_array_equal(s.p, np.ones(7))  # input untouched
    assert a.rows == 1


def test_bad_settings_and_inputs():
    with pytest.raises(OnlineError, match="forgetting"):
        OnlineSettings(forgetting=1.5)
    est = OnlineEstimator(preset("new"))
    with pytest.raises(OnlineError, match="finite"):
        est.update(float("nan"), 0.2)


def test_online_path_does_not_load_the_jax_model():
    code = ("import sys, identification.online, identification.logs; "
            "bad = [m for m in ('mpc_throttle._jax', 'mpc_throttle.model.plant', 'mpc_throttle.model.smooth') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
