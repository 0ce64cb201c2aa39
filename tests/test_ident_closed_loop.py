"""Batch LS, EKF, UKF and MHE on 20 s of closed-loop random steps (issue 6 tolerances).

Exact plant with sensor noise under the experiment controller (whose feed-forward uses the ``new``
preset whatever the plant), for ``new``, ``aged_350k`` and a random parameter draw.  J/K and K_fv/K
must be within 10 %, T_c/K within 5 %.  The filters and the MHE take the spring figures from their
prior — in practice the hysteresis method's result; here the true spring stands in for it — and
start the dynamic figures from the ``new`` preset.
"""

import numpy as np
import pytest

from identification.batch_ls import BatchSettings, fit_batch_ls
from identification.experiment import random_params, random_steps_reference, simulate_closed_loop
from identification.kalman import KalmanSettings, fit_ekf, fit_ukf
from identification.mhe import MHESettings, fit_mhe
from identification.regressors import RegressionError
from identification.result import relative_errors
from mpc_throttle.model import preset

CASES = {"new": preset("new"), "aged_350k": preset("aged_350k"), "random": random_params(7)}
TOL = {"J_K": 0.10, "K_fv_K": 0.10, "T_c_K": 0.05}


@pytest.fixture(scope="module")
def logs():
    r = random_steps_reference(20.0, 0.002, seed=1)
    return {name: simulate_closed_loop(p, r, prior=preset("new"), seed=21 + i)
            for i, (name, p) in enumerate(CASES.items())}


def _spring_prior(truth):
    """The truth's spring and edges with the ``new`` preset's dynamic figures (K-normalised)."""
    n = preset("new").normalised()
    return truth.replace(J=n.J_K * truth.K, K_fv=n.K_fv_K * truth.K, T_c=n.T_c_K * truth.K)


def _check(res, truth, names=("J_K", "K_fv_K", "T_c_K")):
    err = relative_errors(res, truth)
    for k in names:
        assert abs(err[k]) < TOL[k], (res.method, k, err[k])
    return err


@pytest.mark.parametrize("name", list(CASES))
def test_batch_ls(logs, name):
    truth = CASES[name]
    res = fit_batch_ls(logs[name])  # prior: the new preset
    err = _check(res, truth)
    # the spring above limp-home is also identified from these data
    assert abs(err["m_lh_plus_K"]) < 0.05 and abs(err["k_plus_K"]) < 0.1
    assert res.diagnostics["rows"] > 300


def test_batch_ls_fits_the_limp_home_edges_from_a_sweep():
    from identification.experiment import simulate_open_loop, triangle_sweep

    truth = CASES["random"]
    log = simulate_open_loop(truth, triangle_sweep(40.0, 20.0, 1.0), seed=3)
    res = fit_batch_ls(log, settings=BatchSettings(fit_limp_home=True))
    err = relative_errors(res, truth)
    assert abs(np.degrees(err["theta_lh_minus"])) < 0.3 and abs(np.degrees(err["theta_lh_plus"])) < 0.3
    for k in ("T_c_K", "m_lh_plus_K", "m_lh_minus_K", "K_fv_K"):
        assert abs(err[k]) < 0.05, (k, err[k])


def test_batch_ls_needs_motion():
    from identification.logs import Log

    t = np.arange(2000) * 0.002
    log = Log(t, np.full(t.size, 5.0), np.full(t.size, 0.17))
    with pytest.raises(RegressionError, match="random steps or a sweep"):
        fit_batch_ls(log)


@pytest.mark.parametrize("name", list(CASES))
def test_ekf(logs, name):
    truth = CASES[name]
    res = fit_ekf(logs[name], _spring_prior(truth))
    _check(res, truth)
    assert res.diagnostics["trace"].shape[1] == 3


@pytest.mark.parametrize("name", list(CASES))
def test_ukf(logs, name):
    truth = CASES[name]
    _check(fit_ukf(logs[name], _spring_prior(truth)), truth)


def test_ekf_with_tanh_friction_is_biased_by_stuck_phases(logs):
    """Why the filters default to the stick-capable friction (kalman.py docstring)."""
    truth = CASES["new"]
    res = fit_ekf(logs["new"].slice(0.0, 4.0), _spring_prior(truth),
                  settings=KalmanSettings(friction="tanh", substeps=8))
    assert relative_errors(res, truth)["T_c_K"] > 0.2


@pytest.mark.parametrize("name", list(CASES))
def test_mhe(logs, name):
    truth = CASES[name]
    res = fit_mhe(logs[name], _spring_prior(truth), settings=MHESettings(stride_s=0.2))
    _check(res, truth)
    assert res.diagnostics["windows"] == (10000 - 500) // 100 + 1


def test_recommended_workflow_hysteresis_then_mhe(logs):
    """The spring from the hysteresis method on a sweep, then MHE on closed-loop steps (random draw)."""
    from identification.experiment import simulate_open_loop, triangle_sweep
    from identification.hysteresis import fit_hysteresis

    truth = CASES["random"]
    spring = fit_hysteresis(simulate_open_loop(truth, triangle_sweep(40.0, 20.0, 2.0), seed=31))
    n = preset("new").normalised()
    prior = spring.params.replace(J=n.J_K * spring.K, K_fv=n.K_fv_K * spring.K, T_c=n.T_c_K * spring.K)
    _check(fit_mhe(logs["random"], prior, settings=MHESettings(stride_s=0.2)), truth)
