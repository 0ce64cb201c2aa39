"""The step suite: the time-optimal bound against closed forms and the plant, the metrics on known
traces, and every controller on every move of the suite on the new and the aged throttle."""

import math

import numpy as np
import pytest

from benchmarks.loop.steps import STEP_SUITE, StepCase, StepSuiteError, _metrics, run_step_suite, time_optimal_move
from mpc_throttle import MRAC, PID, STR
from mpc_throttle.model.plant_py import substep_py
from mpc_throttle.model.presets import preset

NEW = preset("new")
AGED = preset("aged_350k")
DEG = math.pi / 180


def _bare(T_c=0.0):
    """Spring-free throttle (k± = m± = 0) with negligible damping: J θ'' = K u − T_c sgn ω."""
    return NEW.replace(K_fv=1e-12, T_c=T_c, m_lh_minus=0.0, m_lh_plus=0.0, k_minus=0.0, k_plus=0.0)


@pytest.mark.parametrize("T_c", [0.0, 0.5])
def test_bang_bang_time_matches_the_closed_form(T_c):
    p = _bare(T_c)
    d = 30 * DEG
    a1 = (100 * p.K - T_c) / p.J  # accelerating: friction against
    a2 = (100 * p.K + T_c) / p.J  # braking: friction helps
    t1 = math.sqrt(2 * d * a2 / (a1 * (a1 + a2)))
    t2 = math.sqrt(2 * d * a1 / (a2 * (a1 + a2)))
    b = time_optimal_move(p, 20 * DEG, 50 * DEG)
    assert b.t_switch == pytest.approx(t1, rel=1e-5)
    assert b.t_total == pytest.approx(t1 + t2, rel=1e-5)
    down = time_optimal_move(p, 50 * DEG, 20 * DEG)
    assert down.t_total == pytest.approx(t1 + t2, rel=1e-5)


@pytest.mark.parametrize("case", [c for c in STEP_SUITE if not c.is_ramp], ids=lambda c: c.name)
def test_bang_bang_input_moves_the_exact_plant_onto_the_target(case):
    """Cross-check with the plant's own integrator: apply ±100 % with the computed switch."""
    b = time_optimal_move(AGED, case.start_deg * DEG, case.end_deg * DEG)
    d = 1.0 if case.end_deg > case.start_deg else -1.0
    h = 1e-6
    th, om, t = case.start_deg * DEG, 0.0, 0.0
    while t < b.t_total - 0.5 * h:
        th, om = substep_py(AGED, th, om, 100.0 * d if t < b.t_switch else -100.0 * d, h)
        t += h
    assert abs(th - case.end_deg * DEG) < 0.01 * DEG
    assert abs(om) < 0.01 * b.peak_speed
    assert 0.0 < b.t_switch < b.t_total


def test_bound_rejects_degrees():
    with pytest.raises(StepSuiteError, match="radians"):
        time_optimal_move(NEW, 10.0, 80.0)


def test_metrics_of_a_known_trace():
    case = StepCase("t", 10.0, 20.0, duration_s=1.0)
    t = np.arange(-50, 500) * 0.002
    # first order: 20 − 10·e^(−t/τ): within 0.1° after τ·ln(100); no overshoot
    tau = 0.02
    y_deg = np.where(t < 0, 10.0, 20.0 - 10.0 * np.exp(-np.maximum(t, 0) / tau))
    y_deg[t == t[-100]] = 20.2  # one late excursion of 0.2° above the target
    u = np.where(t < 0, 0.0, 50.0)
    m = _metrics(case, t, np.where(t < 0, 10.0, 20.0) * DEG, y_deg * DEG, u, 0.05)
    assert m.overshoot_deg == pytest.approx(0.2, abs=1e-9)
    assert m.settle_s == pytest.approx(t[-99], abs=1e-12)
    assert m.ratio == pytest.approx(t[-99] / 0.05)
    y_deg[t == t[-100]] = 20.0
    m = _metrics(case, t, np.where(t < 0, 10.0, 20.0) * DEG, y_deg * DEG, u, 0.05)
    first_in = t[np.nonzero((t >= 0) & (np.abs(y_deg - 20) <= 0.1))[0][0]]
    assert m.settle_s == pytest.approx(first_in, abs=1e-12)
    assert abs(m.settle_s - tau * math.log(100)) < 0.002
    assert m.overshoot_deg == 0.0 and m.reversals == 0 and m.stable


@pytest.fixture(scope="module")
def suites():
    out = {}
    for law in (PID(), STR(), MRAC()):
        for plant in ("new", "aged_350k"):
            out[law.name, plant] = run_step_suite(law, NEW, plant_params=preset(plant), plant_name=plant)
    return out


@pytest.mark.parametrize("name", ["PID", "STR", "MRAC"])
@pytest.mark.parametrize("plant", ["new", "aged_350k"])
def test_every_controller_reaches_every_move(suites, name, plant):
    res = suites[name, plant]
    for m in res.metrics:
        assert m.stable, (name, plant, m)
        assert m.sse_deg <= 0.1 and m.cycle_deg <= 0.05, (name, plant, m)
        assert m.overshoot_deg <= 0.5, (name, plant, m)
        assert m.settle_s < 0.5, (name, plant, m)


@pytest.mark.parametrize("plant", ["new", "aged_350k"])
def test_pid_meets_the_large_step_targets(suites, plant):
    for m in suites["PID", plant].metrics:
        if m.case.large:
            assert m.ratio <= 2.0 and m.overshoot_deg <= 0.5 and m.sse_deg <= 0.1, m


@pytest.mark.parametrize("seed", [0, 1])
def test_pid_meets_the_targets_through_the_real_sensors(seed):
    """The angle read through both potentiometers and the ADS1115 (quantisation + noise)."""
    res = run_step_suite(PID(), NEW, plant_params=AGED, sensors=True, noise_seed=seed)
    for m in res.metrics:
        assert m.stable and m.sse_deg <= 0.1 and m.overshoot_deg <= 0.5, m
        if m.case.large:
            assert m.ratio <= 2.0, m


def test_python_backend_agrees_with_jax():
    cases = (STEP_SUITE[2],)
    law = PID()
    a = run_step_suite(law, NEW, plant_params=AGED, cases=cases)
    b = run_step_suite(law, NEW, plant_params=AGED, cases=cases, backend="python",
                       step_fn=law.step_py, init_fn=law.init_py)
    assert np.max(np.abs(a.traces[0]["y"] - b.traces[0]["y"])) < 1e-9
    assert a.metrics[0].settle_s == b.metrics[0].settle_s
    a = run_step_suite(law, NEW, cases=cases, sensors=True, noise_seed=3)
    b = run_step_suite(law, NEW, cases=cases, backend="python", step_fn=law.step_py, init_fn=law.init_py,
                       sensors=True, noise_seed=3)
    assert np.max(np.abs(a.traces[0]["u"] - b.traces[0]["u"])) < 1e-6


@pytest.mark.parametrize("seed", [2, 9])
def test_suites_of_a_fleet_in_one_run_are_each_members_own_suite(seed):
    """run_step_suites with per-plant parameters and noise seeds (the fleet's one vmapped run)
    gives each plant the suite run_step_suite gives it alone: the law built from that plant's
    parameters, its own noise."""
    from benchmarks.loop.steps import run_step_suites
    from mpc_throttle.control.catalog import jax_law
    from mpc_throttle.model.fleet import sample_fleet

    members = sample_fleet(2, seed).members
    law = jax_law("pid", preset("new"), 0.002)
    cases = tuple(c for c in STEP_SUITE if c.name in ("10→80", "9→11"))
    plants = {"a": members[0], "b": members[1]}
    seeds = {"a": seed, "b": seed + 100}
    both = run_step_suites(law, dict(plants), plants, cases=cases, sensors=True, noise_seed=seeds)
    for k, p in plants.items():
        alone = run_step_suite(law, p, plant_params=p, cases=cases, sensors=True, noise_seed=seeds[k])
        for a, b in zip(alone.metrics, both[k].metrics):
            assert a.case.name == b.case.name
            np.testing.assert_allclose([b.settle_s, b.overshoot_deg, b.sse_deg],
                                       [a.settle_s, a.overshoot_deg, a.sse_deg], rtol=0, atol=1e-9)
    assert both["a"].metrics[1].settle_s != both["b"].metrics[1].settle_s
