"""Generated C (mpc_throttle.codegen), compiled with gcc here, against the Python solutions."""

import math

import numpy as np
import pytest
from mpc_reference import seeded_points

from mpc_throttle.codegen.build import CodegenError, gcc_available
from mpc_throttle.codegen.casadi_c import CasadiPrep, build_prep
from mpc_throttle.codegen.explicit_c import ExplicitC, build_explicit_c
from mpc_throttle.codegen.loop import explicit_c_step, full_c_step, with_generated_osqp
from mpc_throttle.codegen.osqp_c import OSQPC, build_osqp, generate_osqp
from mpc_throttle.control.compensation import PY
from mpc_throttle.control.mpc import (
    MPC,
    ExplicitMPC,
    MPCSettings,
    OSQPSolver,
    build_observer,
    build_qp,
    cached_explicit,
    evaluate,
    observe,
    preview_map,
    step_parameter,
)
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset

pytestmark = pytest.mark.skipif(not gcc_available(), reason="gcc is needed to build generated C")

TIGHT = MPCSettings(eps_abs=1e-9, eps_rel=1e-9)


def random_parameters(params, n, seed):
    return seeded_points(params, TIGHT, build_qp(params, TIGHT), n, seed)[0]


@pytest.fixture(scope="module")
def osqp_lib(tmp_path_factory):
    folder = tmp_path_factory.mktemp("osqp_c")
    generate_osqp(build_qp(preset("new"), TIGHT), folder, settings=TIGHT)
    return build_osqp(folder)


def test_generated_osqp_agrees_with_python_osqp(osqp_lib):
    p = preset("new")
    c = OSQPC(osqp_lib)
    py = OSQPSolver(build_qp(p, TIGHT), TIGHT)
    worst = 0.0
    for pv in random_parameters(p, 200, seed=21):
        z, status = c.solve(pv)
        zp, ok = py.solve(pv)
        assert status == 1 and ok
        worst = max(worst, abs(z[0] - zp[0]))
    assert worst < 1e-6


@pytest.fixture(scope="module")
def loose_osqp_lib(tmp_path_factory):
    """The OSQP C at the C runtime's ADMM tolerance (deploy_pi.runtime_c.OSQP_EPS)."""
    from deploy_pi.runtime_c import OSQP_EPS

    loose = MPCSettings(eps_abs=OSQP_EPS, eps_rel=OSQP_EPS)
    folder = tmp_path_factory.mktemp("osqp_loose")
    return build_osqp(generate_osqp(build_qp(preset("new"), loose), folder, settings=loose))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_generated_osqp_at_the_runtimes_tolerance_solves_a_closed_loop_exactly(loose_osqp_lib, seed):
    """The QPs of a closed loop (the MPC for ``new`` on a seeded fleet throttle, seeded setpoint
    steps across the angle range every 0.2 s), solved in order by the C at the runtime's loose
    ADMM tolerance: every z is DAQP's exact solution to 1e-8.  Most periods end on the last
    period's active set, the steps in ADMM rounds ended by a certified polish; ADMM's own residual
    test alone (relative to the slack's 1e4 multiplier) let answers 10-17 % off through here."""
    from mpc_reference import daqp_solve

    from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S, shape_reference
    from mpc_throttle.model.fleet import sample_fleet

    s, p = MPCSettings(), preset("new")
    plant = sample_fleet(1, seed).members[0]
    rng = np.random.default_rng(seed)
    targets = np.repeat(rng.uniform(p.theta_min + s.angle_margin, p.theta_max - s.angle_margin, 8), 100)
    refs = shape_reference(targets, DEFAULT_REF_RATE_DEG_S, s.dt)
    law = MPC(s)
    state = law.init(p, float(refs[0]), float(refs[0]))
    c = OSQPC(loose_osqp_lib)
    c.update_form(state.form)
    y, om = float(refs[0]), 0.0
    worst = 0.0
    for r, a in zip(refs, targets, strict=True):
        xhat = observe(state.observer, state.xhat, state.v_prev, y)
        pv = step_parameter(p, s, state.preview, xhat, state.v_prev, float(r), float(a))[0]
        z, status = c.solve(pv)
        assert status == 1
        worst = max(worst, float(np.abs(z - daqp_solve(state.form, pv)).max()))
        state, u = law.step(state, float(r), y, float(a))
        y, om = step_py(plant, y, om, u)
    assert worst <= 1e-8, worst


def test_generated_osqp_matrix_update_equals_a_fresh_python_setup(osqp_lib):
    aged = preset("aged_350k")
    c = OSQPC(osqp_lib)
    form = build_qp(aged, TIGHT)
    c.update_form(form)
    fresh = OSQPSolver(form, TIGHT)
    P = random_parameters(aged, 50, seed=22)
    assert max(abs(c.solve(pv)[0][0] - fresh.solve(pv)[0][0]) for pv in P) < 1e-6
    c.update_form(build_qp(preset("new"), TIGHT))  # back, for the other tests of this module


def test_generated_osqp_rejects_a_qp_of_another_size(osqp_lib):
    c = OSQPC(osqp_lib)
    with pytest.raises(CodegenError, match="regenerate"):
        c.update_form(build_qp(preset("new"), MPCSettings(blocks=(2, 4))))


def test_online_law_on_generated_osqp_runs_the_same_loop_as_python(osqp_lib):
    p = preset("new")
    law = MPC(TIGHT)
    y0 = math.radians(15.0)
    s_py = law.init(p, y0, y0)
    s_c = with_generated_osqp(law.init(p, y0, y0), osqp_lib)
    y, om = y0, 0.0
    worst = 0.0
    for k in range(120):
        r = math.radians(60.0 if k > 5 else 15.0)
        s_py, u1 = law.step(s_py, r, y)
        s_c, u2 = law.step(s_c, r, y)
        worst = max(worst, abs(u1 - u2))
        y, om = step_py(p, y, om, u1)
    assert worst < 1e-6
    assert s_c.n_fallback == 0


def test_explicit_c_agrees_with_python(tmp_path):
    law = cached_explicit(preset("new"))
    c = ExplicitC(build_explicit_c(law, tmp_path))
    assert c.n_regions == law.n_regions
    rng = np.random.default_rng(23)
    hint = 0
    for pv in seeded_points(preset("new"), MPCSettings(), build_qp(preset("new")), 2000, 23)[0]:
        pv = pv + 0.05 * law.half * rng.uniform(-1.0, 1.0, law.n_par)  # also a little off (and outside) the set
        w_c, k_c = c.evaluate(pv, hint)
        w_py, k_py = evaluate(law, pv, hint)
        assert abs(w_c - w_py) < 1e-6
        if k_c != k_py:  # a tie that rounding decides: a point on the facet two regions share, or
            # (off the reachable set) two least-violated regions violating the same facet equally
            xi = np.clip((pv - law.centre) / law.half, -1.0, 1.0)
            v_c, v_py = (np.max(law.A[k] @ xi - law.b[k]) for k in (k_c, k_py))
            assert abs(v_c - v_py) <= 1e-9 or max(v_c, v_py) <= 1e-8
        hint = k_c


def test_explicit_c_takes_a_new_table_without_recompiling(tmp_path):
    from mpc_throttle.control.mpc import ExplicitSettings, build_explicit

    small = ExplicitSettings(mpc=MPCSettings(blocks=(2, 4, 8)), n_check=2000)
    first, second = build_explicit(preset("new"), small), build_explicit(preset("aged_350k"), small)
    c = ExplicitC(build_explicit_c(first, tmp_path))
    c.set_table(second)
    assert c.n_regions == second.n_regions
    moved = 0.0
    for pv in seeded_points(preset("aged_350k"), small.mpc, build_qp(preset("aged_350k"), small.mpc), 500, 25)[0]:
        w_c, _ = c.evaluate(pv)
        assert abs(w_c - evaluate(second, pv)[0]) < 1e-6
        moved = max(moved, abs(w_c - evaluate(first, pv)[0]))
    assert moved > 1e-3  # it really is the other table


def test_explicit_c_refuses_a_table_with_more_facets_than_it_was_emitted_for(tmp_path):
    from mpc_throttle.control.mpc import ExplicitSettings, build_explicit

    small = ExplicitSettings(mpc=MPCSettings(blocks=(2, 4, 8)), n_check=2000)
    law = build_explicit(preset("new"), small)
    c = ExplicitC(build_explicit_c(law, tmp_path))
    # the same law with 300 more (redundant) facets on every region: 0.01·ξ₀ ≤ 2
    extra = np.zeros((law.n_regions, 300, law.n_par))
    extra[:, :, 0] = 0.01
    big = law._replace(A=np.concatenate([law.A, extra], axis=1),
                       b=np.concatenate([law.b, np.full((law.n_regions, 300), 2.0)], axis=1))
    assert evaluate(big, np.zeros(law.n_par))[0] == evaluate(law, np.zeros(law.n_par))[0]
    with pytest.raises(CodegenError, match="facets"):
        c.set_table(big)
    for pv in seeded_points(preset("new"), small.mpc, build_qp(preset("new"), small.mpc), 200, 26)[0]:
        assert abs(c.evaluate(pv)[0] - evaluate(law, pv)[0]) < 1e-6  # the table in use was kept


def test_explicit_c_step_runs_the_same_loop_as_python(tmp_path):
    p = preset("aged_350k")
    table = cached_explicit(preset("new"))
    law = ExplicitMPC()
    step_c = explicit_c_step(law, ExplicitC(build_explicit_c(table, tmp_path)))
    y0 = math.radians(70.0)
    s1 = law.init(p, y0, y0, table=table)
    s2 = law.init(p, y0, y0, table=table)
    y, om = y0, 0.0
    for _ in range(150):
        s1, u1 = law.step(s1, math.radians(12.0), y)
        s2, u2 = step_c(s2, math.radians(12.0), y)
        assert abs(u1 - u2) < 1e-6
        y, om = step_py(p, y, om, u1)


def test_casadi_prep_c_equals_the_python_observer_and_compensation(tmp_path):
    s = MPCSettings()
    p = preset("aged_350k")
    obs = build_observer(p, s)
    form = build_qp(p, s)
    pm = preview_map(form.preview, s, PY)
    prep = CasadiPrep(build_prep(tmp_path, s))
    prep.set_model(p, obs, form.preview)
    assert prep.n_par == form.n_par
    rng = np.random.default_rng(24)
    for k in range(500):  # angles across all three spring branches, the friction ramp, every preview slab
        xh = (rng.uniform(-0.05, 1.55), rng.uniform(-30, 30), rng.uniform(-20, 20))
        v, r, y = rng.uniform(-100, 100), rng.uniform(-0.1, 1.6), rng.uniform(0.0, 1.48)
        target = None if k % 4 == 0 else rng.uniform(-0.1, 1.6)
        x_py = observe(obs, xh, v, y)
        p_py, uc_py, _ = step_parameter(p, s, pm, x_py, v, r, target)
        x_c, p_c, uc_c = prep(xh, v, r, y, target)
        np.testing.assert_allclose(x_c, x_py, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(p_c, p_py, rtol=1e-11, atol=1e-9)
        assert uc_c == pytest.approx(uc_py, rel=1e-12, abs=1e-12)


def test_whole_period_in_c_runs_the_same_loop_as_python(tmp_path):
    p = preset("new")
    table = cached_explicit(p)
    law = ExplicitMPC()
    step_c = full_c_step(law, CasadiPrep(build_prep(tmp_path / "prep")),
                         ExplicitC(build_explicit_c(table, tmp_path / "empc")))
    rebuilt = cached_explicit(preset("aged_350k"))
    y0 = math.radians(10.0)
    s1 = law.init(p, y0, y0, table=table)
    s2 = law.init(p, y0, y0, table=table)
    y, om = y0, 0.0
    r = y0
    for k in range(200):
        target = math.radians(10.0 if k < 5 else (80.0 if k < 100 else 30.0))
        r = r + min(max(target - r, -s1.preview.step), s1.preview.step)  # the setpoint limit
        if k == 120:  # new parameters and a rebuilt table mid-run reach the C prep and law too
            s1 = law.swap(s1, preset("aged_350k"), table=rebuilt)
            s2 = law.swap(s2, preset("aged_350k"), table=rebuilt)
        s1, u1 = law.step(s1, r, y, target)
        s2, u2 = step_c(s2, r, y, target)
        assert abs(u1 - u2) < 1e-6
        y, om = step_py(p, y, om, u1)


def test_bad_prefix_is_refused(tmp_path):
    with pytest.raises(CodegenError, match="prefix"):
        generate_osqp(build_qp(preset("new")), tmp_path, prefix="1bad")


def test_codegen_command_writes_all_three_c_sources(tmp_path):
    from mpc_throttle.codegen.__main__ import main

    assert main(["--preset", "new", "--out", str(tmp_path), "--no-build"]) == 0
    for rel in ("osqp/thr_mpc.c", "osqp/thr_workspace.c", "empc/thr_empc.c", "prep/thr_prep.c", "params.json"):
        assert (tmp_path / rel).is_file(), rel
    assert main(["--params", str(tmp_path / "missing.json"), "--out", str(tmp_path)]) == 2
