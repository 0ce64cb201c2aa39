"""Online MPC (mpc_throttle.control.mpc.online): the QP against cvxpy, matrix updates, fallback, steps."""

import math

import numpy as np
import pytest
from mpc_reference import cvxpy_condensed, seeded_points

from mpc_throttle.control.mpc import (
    MPC,
    P_C,
    MPCError,
    MPCSettings,
    OSQPSolver,
    build_qp,
    compensated_model,
)
from mpc_throttle.model.presets import preset

TIGHT = MPCSettings(eps_abs=1e-9, eps_rel=1e-9)


def random_parameters(params, n, seed, settings=TIGHT):
    """Random QP parameters over the range a running loop produces (preview forces included)."""
    return seeded_points(params, settings, build_qp(params, settings), n, seed)[0]


def test_compensated_model_is_the_zoh_of_the_spring_free_linearisation():
    from mpc_throttle.model.smooth import linearise

    p = preset("aged_350k")
    free = p.replace(m_lh_minus=0.0, m_lh_plus=0.0, k_minus=0.0, k_plus=0.0)
    _, _, Phi, Gamma = linearise(free, math.radians(40.0), dt=0.002)
    phi, gamma = compensated_model(p, 0.002)
    np.testing.assert_allclose(phi, np.asarray(Phi), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(gamma, np.asarray(Gamma).ravel(), rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("name", ["new", "aged_350k"])
def test_osqp_gives_the_same_u_as_cvxpy_on_200_random_states(name):
    p = preset(name)
    form = build_qp(p, TIGHT)
    solver = OSQPSolver(form, TIGHT)
    ref = cvxpy_condensed(form)
    errs = []
    for pv in random_parameters(p, 200, seed=5):
        z, ok = solver.solve(pv)
        assert ok
        errs.append(abs((z[0] + pv[P_C]) - (ref(pv)[0] + pv[P_C])))
    assert max(errs) < 1e-4  # Clarabel (interior point) ends ≈ 1e-5 % inside an active bound


def test_input_and_soft_angle_limits_hold_at_the_solution():
    p = preset("new")
    form = build_qp(p, TIGHT)
    solver = OSQPSolver(form, TIGHT)
    for pv in random_parameters(p, 50, seed=2):
        z, _ = solver.solve(pv)
        u = z[:-1] + pv[P_C]
        assert np.all(np.abs(u) <= 100.0 + 1e-6)
        assert z[-1] >= -1e-8
        assert np.all(form.G @ z <= form.b(pv) + 1e-6)


def test_matrix_update_after_a_parameter_change_equals_a_fresh_setup():
    new, aged = preset("new"), preset("aged_350k")
    solver = OSQPSolver(build_qp(new, TIGHT), TIGHT)
    P = random_parameters(new, 30, seed=3)
    for pv in P[:10]:
        solver.solve(pv)  # warm history on the old matrices
    form = build_qp(aged, TIGHT)
    solver.update_form(form)
    fresh = OSQPSolver(form, TIGHT)
    for pv in P:
        np.testing.assert_allclose(solver.solve(pv)[0][0], fresh.solve(pv)[0][0], atol=1e-7)
    # and it is a different QP than before the update (the test would catch a no-op update)
    old = OSQPSolver(build_qp(new, TIGHT), TIGHT)
    assert max(abs(old.solve(pv)[0][0] - fresh.solve(pv)[0][0]) for pv in P) > 1e-3


def test_law_set_params_updates_in_place_without_a_new_setup():
    law = MPC(TIGHT)
    st = law.init(preset("new"), math.radians(30.0), math.radians(30.0))
    handle = st.solver.solver
    st = law.set_params(st, preset("aged_350k"))
    assert st.solver.solver is handle
    np.testing.assert_allclose(st.form.H, build_qp(preset("aged_350k"), TIGHT).H)


def test_iteration_cap_is_answered_by_the_active_set_method_and_counted():
    p = preset("new")
    capped, tight = MPC(MPCSettings(max_iter=1, polish=False)), MPC(TIGHT)
    st = capped.init(p, math.radians(20.0), math.radians(20.0))
    st_t = tight.init(p, math.radians(20.0), math.radians(20.0))
    for _ in range(2):
        st, u = capped.step(st, math.radians(60.0), math.radians(20.0))
        st_t, u_t = tight.step(st_t, math.radians(60.0), math.radians(20.0))
        assert u == pytest.approx(u_t, abs=1e-5)  # DAQP on the same QP: the exact answer
    assert st.n_fallback == 0 and st.solver.n_rescued == 2 and st.n_steps == 2


def test_a_solve_no_method_finishes_falls_back_to_the_lqr_tail_law(monkeypatch):
    from mpc_throttle.control.mpc.online import OSQPSolver as Solver

    law = MPC(MPCSettings(max_iter=1, polish=False))
    p = preset("new")
    st = law.init(p, math.radians(20.0), math.radians(20.0))
    monkeypatch.setattr(Solver, "_active_set", lambda self, pv: (np.full(self.form.nz, np.nan), False))
    st, u = law.step(st, math.radians(60.0), math.radians(20.0))
    assert st.n_fallback == 1 and st.n_steps == 1 and st.plan is None
    assert 0.0 < u <= 100.0  # the saturated LQR tail law pushes towards the target
    st, _ = law.step(st, math.radians(60.0), math.radians(20.0))
    assert st.n_fallback == 2


def test_without_a_target_the_law_is_the_qp_of_its_settings_and_with_one_the_target_qp():
    """A loop that passes no target gets the law it always had (step for step the law built
    without the target QP); given the target, the law solves the QP of settings.with_target()."""
    from mpc_throttle.model.plant_py import step_py

    p = preset("new")
    both, plain = MPC(), MPC(with_target=False)
    st_b, st_p = (law.init(p, math.radians(15.0), math.radians(15.0)) for law in (both, plain))
    y, om = math.radians(15.0), 0.0
    for k in range(150):
        r = math.radians(15.0 if k < 10 else 40.0)
        st_b, u_b = both.step(st_b, r, y)
        st_p, u_p = plain.step(st_p, r, y)
        assert u_b == u_p
        y, om = step_py(p, y, om, u_b)
    assert st_p.t_settings is None
    ts = MPCSettings().with_target()
    assert st_b.t_settings == ts and ts.no_overshoot and ts.kink_offsets
    np.testing.assert_allclose(st_b.t_form.H, build_qp(p, ts).H)
    # with the target: its own QP, and set_params moves both QPs to the new parameters
    st_b2, u_t = both.step(st_b, math.radians(40.0), y, target=math.radians(40.0))
    assert st_b2.plan is not None and len(st_b2.plan) == len(ts.blocks)
    st_b3 = both.set_params(st_b2, preset("aged_350k"))
    np.testing.assert_allclose(st_b3.t_form.H, build_qp(preset("aged_350k"), ts).H)
    np.testing.assert_allclose(st_b3.form.H, build_qp(preset("aged_350k"), MPCSettings()).H)


@pytest.mark.parametrize("name", ["new", "cold"])
def test_kink_offsets_are_the_spring_change_along_the_shifted_previous_plan(name):
    """κ_j = the mean over block j of T_s(θ_k)/K − T_s(θ̂)/K, θ_k simulated here period by period
    with the previous plan's inputs shifted by one (its last block held)."""
    from mpc_throttle.control.compensation import feedforward
    from mpc_throttle.control.mpc import kink_offsets

    p = preset(name)
    s = MPCSettings().with_target()
    form = build_qp(p, s)
    rng = np.random.default_rng(7)
    for _ in range(20):
        r = rng.uniform(math.radians(5.0), math.radians(60.0))
        th, om = r + rng.uniform(-0.3, 0.3), rng.uniform(-20.0, 20.0)
        plan = rng.uniform(-120.0, 120.0, len(s.blocks))
        w_full = np.repeat(plan, s.blocks)
        w_shift = np.concatenate([w_full[1:], w_full[-1:]])
        x, angles = np.array([th, om]), []
        for k in range(s.horizon):
            angles.append(x[0])
            x = form.phi @ x + form.gamma * w_shift[k]
        u_s = [feedforward(p, float(np.clip(a, p.theta_min, p.theta_max))) for a in angles]
        starts = np.cumsum((0,) + s.blocks)
        want = [np.mean(u_s[starts[j]:starts[j + 1]]) - feedforward(p, th) for j in range(1, len(s.blocks))]
        got = kink_offsets(p, s, form, (th, om, 0.0), r, plan)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    assert kink_offsets(p, s, form, (0.3, 0.0, 0.0), 0.3, None) == (0.0,) * (len(s.blocks) - 1)


@pytest.mark.parametrize("name,moves", [("hot", ("80→10", "9→11")), ("fleet", ("20→21", "5→15"))])
def test_with_the_target_the_steps_meet_issue_16(name, moves):
    """Built from the throttle's own parameters and given the target: the move within 1.3× of
    the time-optimal bound (large ones 1.12×), no overshoot past the ±0.1° band, sse ≤ 0.02°
    (hot: the weak braking that overshot 0.64° before the hull; a seeded fleet throttle)."""
    from benchmarks.loop.steps import STEP_SUITE, run_step_suite
    from mpc_throttle.model.fleet import sample_fleet

    p = preset(name) if name != "fleet" else sample_fleet(3, seed=5).members[2]
    law = MPC()
    res = run_step_suite(law, p, backend="python", cases=tuple(c for c in STEP_SUITE if c.name in moves),
                         step_fn=lambda st, r, y: law.step(st, r, y, target=r))
    for m in res.metrics:
        assert m.ratio <= (1.12 if m.case.large else 1.3), (m.case.name, m.ratio)
        assert m.overshoot_deg <= 0.1 and m.sse_deg <= 0.02, (m.case.name, m.overshoot_deg, m.sse_deg)


def test_infeasible_hard_angle_limits_fall_back_and_are_counted():
    p = preset("new")
    law = MPC(MPCSettings(hard_angle_limits=True))
    st = law.init(p, math.radians(80.0), math.radians(84.0))
    # the observer believes the plate flies into the open stop at 60 rad/s: it cannot stop in time
    st = st._replace(xhat=(math.radians(84.0), 60.0, 0.0))
    st, u = law.step(st, math.radians(84.0), math.radians(84.2))
    assert st.n_fallback == 1
    assert u == pytest.approx(-100.0)  # the fallback brakes as hard as it can
    soft = MPC(MPCSettings())
    s2 = soft.init(p, math.radians(80.0), math.radians(84.0))._replace(xhat=(math.radians(84.0), 60.0, 0.0))
    s2, _ = soft.step(s2, math.radians(84.0), math.radians(84.2))
    assert s2.n_fallback == 0  # soft limits keep the same situation solvable


def test_set_params_is_bumpless():
    law = MPC()
    new, aged = preset("new"), preset("aged_350k")
    from mpc_throttle.model.plant_py import step_py

    y, om = math.radians(30.0), 0.0
    st = law.init(new, y, y)
    us = []
    for k in range(300):
        if k == 150:
            st = law.set_params(st, aged)
        st, u = law.step(st, math.radians(30.0), y)
        us.append(u)
        y, om = step_py(aged, y, om, u)
    jump = abs(us[150] - us[149])
    assert jump < 1.0  # % duty


@pytest.mark.parametrize("kw,match", [
    (dict(blocks=()), "blocks"),
    (dict(blocks=(1, 0)), "blocks"),
    (dict(q_theta=-1.0), "q_theta"),
    (dict(dt=2.0), "dt is in seconds"),
    (dict(angle_steps=(99,)), "angle_steps"),
    (dict(max_iter=0), "max_iter"),
])
def test_bad_settings_say_what_to_fix(kw, match):
    with pytest.raises(MPCError, match=match):
        MPCSettings(**kw)


@pytest.mark.parametrize("name", ["new", "aged_350k"])
def test_step_suite_meets_the_issue_targets(name):
    from benchmarks.loop.steps import run_step_suite

    res = run_step_suite(MPC(), preset(name), backend="python", plant_name=name)
    for m in res.metrics:
        if m.case.large:
            assert m.ratio <= 1.3, (m.case.name, m.ratio)
        assert m.overshoot_deg <= 0.2, (m.case.name, m.overshoot_deg)
        assert m.sse_deg <= 0.05, (m.case.name, m.sse_deg)
        assert m.stable


def test_non_finite_measurement_is_refused_with_a_clear_error():
    law = MPC()
    st = law.init(preset("new"), 0.3, 0.3)
    with pytest.raises(MPCError, match="finite"):
        law.step(st, 0.3, float("nan"))


def test_runs_behind_the_controller_runner():
    from mpc_throttle.control.base import ControllerLaw, ControllerRunner
    from mpc_throttle.model.plant_py import PlantPy

    p = preset("new")
    law = MPC()
    assert isinstance(law, ControllerLaw)
    plant = PlantPy(p, theta0=math.radians(10.0))
    runner = ControllerRunner(law, p, plant.theta)
    for _ in range(150):
        u = runner.update(math.radians(45.0), plant.theta)
        plant.advance(0.002, u)
    assert abs(math.degrees(plant.theta) - 45.0) < 0.1
    runner.set_params(preset("aged_350k"))
    assert runner.state.params == preset("aged_350k")


def test_setup_happens_once_and_steps_are_warm_started(monkeypatch):
    import osqp

    calls = {"setup": 0, "update": []}
    real_setup, real_update = osqp.OSQP.setup, osqp.OSQP.update

    def setup(self, *a, **kw):
        calls["setup"] += 1
        return real_setup(self, *a, **kw)

    def update(self, **kw):
        calls["update"].append(tuple(sorted(kw)))
        return real_update(self, **kw)

    monkeypatch.setattr(osqp.OSQP, "setup", setup)
    monkeypatch.setattr(osqp.OSQP, "update", update)
    law = MPC()
    p = preset("new")
    st = law.init(p, 0.3, 0.3)
    iters = []
    for k in range(40):
        st, _ = law.step(st, 0.6, 0.3 + 0.005 * k)
        iters.append(st.solver.solver.solve(raise_error=False).info.iter)  # re-solve from the warm start
    st = law.set_params(st, preset("aged_350k"))
    st, _ = law.step(st, 0.6, 0.5)
    assert calls["setup"] == 2  # once for each QP (without and with the target), never again
    assert ("Ax", "Px") in calls["update"]  # the parameter change, in place
    assert all(u in (("q", "u"), ("Ax", "Px")) for u in calls["update"])
    assert max(iters) <= 50  # solving again from the previous solution converges at once


@pytest.mark.parametrize("name", ["new", "aged_350k"])
def test_holds_the_target_through_the_ads1115_chain(name):
    """Quantised, noisy measurements (two potentiometers, ADS1115): no limit cycle, no offset."""
    from mpc_throttle.model.plant_py import step_py
    from mpc_throttle.model.sensors import measure_angle

    p = preset(name)
    law = MPC()
    rng = np.random.default_rng(7)
    y = math.radians(10.0)
    om = 0.0
    st = law.init(p, y, y)
    ys = []
    for k in range(500):
        r = math.radians(10.0 if k < 25 else 47.3)
        meas = float(measure_angle(y, rng.standard_normal(2)))
        st, u = law.step(st, r, meas)
        y, om = step_py(p, y, om, u)
        ys.append(math.degrees(y))
    tail = np.array(ys[-150:])
    assert abs(np.mean(tail) - 47.3) < 0.05  # steady-state error
    assert 0.5 * (tail.max() - tail.min()) < 0.05  # no hunting on quantised, noisy feedback
    assert max(ys) - 47.3 < 0.2  # overshoot
    assert st.n_fallback == 0
