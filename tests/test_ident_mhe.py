"""MHE on closed-loop steps from the ``new`` prior, on throttles unlike it (issue 12).

* On a throttle with a shifted, narrower limp-home band and asymmetric springs, the MHE is within
  5 % on every figure it reports, and says plainly which figures the log cannot determine.
* Its std means something: over seeded noise realisations the truth lies within ±2σ in ≥ 90 % of
  the cases (10 here, so one may fall out; 20 in ``python -m benchmarks.bench_ident --sections mhe``).
"""

import math

import numpy as np
import pytest

from identification.experiment import random_steps_reference, shifted_limp_home, simulate_closed_loop
from identification.logs import Log
from identification.mhe import MHESettings, fit_mhe
from mpc_throttle.model import preset
from mpc_throttle.model.fleet import sample_fleet

NEW = preset("new")
#: the issue's throttle: band ≈ 1° lower and narrower, asymmetric springs, J and K_fv +15 %,
#: T_c/K +25 %, K −8 %
SHIFTED = shifted_limp_home(NEW)
FAST = MHESettings(stride_s=0.25)


def reference_value(res, truth, name):
    """What the result's figure means: with the prior's edges kept (not identifiable), m_lh±/K is
    the spring line outside the band evaluated at those edges."""
    t = truth.normalised()
    if name == "m_lh_plus_K" and "theta_lh_plus" not in res.identified:
        return t.m_lh_plus_K + t.k_plus_K * (float(res.params.theta_lh_plus) - float(truth.theta_lh_plus))
    if name == "m_lh_minus_K" and "theta_lh_minus" not in res.identified:
        return t.m_lh_minus_K + t.k_minus_K * (float(truth.theta_lh_minus) - float(res.params.theta_lh_minus))
    return float(getattr(t, name))


@pytest.mark.parametrize("truth", [SHIFTED, sample_fleet(1, seed=33).members[0]], ids=["shifted", "fleet"])
def test_within_5_percent_or_says_what_it_cannot_identify(truth):
    log = simulate_closed_loop(truth, random_steps_reference(8.0, seed=3), prior=NEW, seed=5)
    res = fit_mhe(log, NEW, settings=FAST)
    for k in ("J_K", "K_fv_K", "T_c_K"):
        assert k in res.identified
    for k in res.identified:
        if k.startswith("theta"):
            assert abs(math.degrees(res.figure(k) - reference_value(res, truth, k))) < 0.3
        else:
            assert res.figure(k) == pytest.approx(reference_value(res, truth, k), rel=0.05), k
    # the steps never slide below limp-home long enough, nor through the band: said plainly
    assert {"k_minus_K", "theta_lh_minus", "theta_lh_plus"} <= set(res.not_identifiable)
    text = res.describe()
    assert "NOT IDENTIFIABLE" in text and "limp-home edges are not identifiable from this log" in text


def test_without_the_spring_from_the_log_the_prior_spring_biases_the_dynamics():
    """Why the spring comes from the log: the ``new`` spring on this throttle moves K_fv/K by > 3 %."""
    log = simulate_closed_loop(SHIFTED, random_steps_reference(8.0, seed=3), prior=NEW, seed=5)
    res = fit_mhe(log, NEW, settings=MHESettings(stride_s=0.25, spring_from_log=False, bias_check=False))
    errs = [abs(res.figure(k) / reference_value(res, SHIFTED, k) - 1) for k in ("J_K", "K_fv_K", "T_c_K")]
    assert max(errs) > 0.03


@pytest.mark.parametrize("truth", [SHIFTED, sample_fleet(1, seed=35).members[0]], ids=["shifted", "fleet"])
def test_std_covers_the_truth_over_noise_realisations(truth):
    r = random_steps_reference(5.0, seed=7)
    hits, total = {}, 0
    for seed in range(10):
        log = simulate_closed_loop(truth, r, prior=NEW, seed=1000 + seed)
        res = fit_mhe(log, NEW, settings=FAST)
        total += 1
        for k in res.identified:
            ok = abs(res.figure(k) - reference_value(res, truth, k)) <= 2.0 * res.std[k]
            hits[k] = hits.get(k, 0) + int(ok)
    assert set(hits) >= {"J_K", "K_fv_K", "T_c_K"}
    for k, h in hits.items():
        assert h >= 9, (k, h, total)


def test_gaps_split_the_windows():
    log = simulate_closed_loop(SHIFTED, random_steps_reference(6.0, seed=2), prior=NEW, seed=9)
    th = log.theta_rad.copy()
    th[1400:1420] = np.nan
    res = fit_mhe(Log(log.time_s, log.u_pct, th), NEW, settings=MHESettings(stride_s=0.25, bias_check=False))
    assert res.diagnostics["segments"] == 2
    # windows fit inside each piece: (1400 − 500)//125 + 1 + (1580 − 500)//125 + 1
    assert res.diagnostics["windows"] == (1400 - 500) // 125 + 1 + (1580 - 500) // 125 + 1
    assert res.figure("T_c_K") == pytest.approx(SHIFTED.normalised().T_c_K, rel=0.05)
