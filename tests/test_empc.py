"""Explicit MPC (mpc_throttle.control.mpc.explicit): same u as cvxpy, no gaps, closed loop = online MPC."""

import math

import numpy as np
import pytest
from mpc_reference import cvxpy_condensed, seeded_points

from mpc_throttle.control.mpc import (
    MPC,
    N_BASE,
    P_C,
    BackgroundRecompute,
    ExplicitMPC,
    ExplicitSettings,
    MPCError,
    MPCSettings,
    build_explicit,
    build_qp,
    cached_explicit,
    evaluate,
    linear_drift,
    locate,
)
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset

# A small problem for the tests that must build tables of their own (rebuild, drift).
SMALL = ExplicitSettings(mpc=MPCSettings(blocks=(2, 4, 8)), n_check=2000)


@pytest.fixture(scope="module")
def law_new():
    return cached_explicit(preset("new"))


def reachable(law, n, seed, name="new"):
    """Seeded parameters a running loop produces, and their box coordinates ξ."""
    P, _ = seeded_points(preset(name), MPCSettings(), build_qp(preset(name), MPCSettings()), n, seed)
    return P, (P - law.centre) / law.half


def test_explicit_law_gives_the_same_u_as_cvxpy_on_200_random_states(law_new):
    form = build_qp(preset("new"), MPCSettings())
    ref = cvxpy_condensed(form)
    P, _ = reachable(law_new, 200, 11)
    errs = []
    for pv in P:
        w0, _ = evaluate(law_new, pv)
        errs.append(abs((w0 + pv[P_C]) - (ref(pv)[0] + pv[P_C])))
    assert max(errs) < 1e-4  # Clarabel (interior point) ends ≈ 1e-5 % inside an active bound


def test_regions_cover_the_reachable_parameters_without_gaps(law_new):
    _, X = reachable(law_new, 20000, 12)  # a different sample from the one the build checked
    assert np.all(np.abs(X) <= 1.0)  # the box holds every reachable preview force
    R, m, n = law_new.A.shape
    A2 = law_new.A.reshape(R * m, n)
    gaps = 0
    for i in range(0, len(X), 2000):  # BLAS in chunks: (R·m) × 2000 at a time
        V = (A2 @ X[i:i + 2000].T).reshape(R, m, -1) - law_new.b[:, :, None]
        gaps += int(np.sum(~np.any(np.all(V <= 1e-9, axis=1), axis=0)))
    assert gaps <= 2, f"{gaps} of {len(X)} samples in no region"  # numerical slivers at most
    assert law_new.n_regions > 10


def test_piecewise_affine_law_is_continuous_across_regions(law_new):
    # the QP solution is continuous in p (strictly convex QP): neighbouring points agree
    rng = np.random.default_rng(13)
    P, _ = reachable(law_new, 300, 16)
    for a in P:
        d = np.zeros_like(a)
        d[:N_BASE] = rng.normal(size=N_BASE)
        b = a + law_new.half * d * (1e-7 / np.linalg.norm(d))
        assert abs(evaluate(law_new, a)[0] - evaluate(law_new, b)[0]) < 1e-3


def test_point_location_hint_gives_the_same_region_as_a_full_search(law_new):
    _, X = reachable(law_new, 200, 14)
    for xi in X:
        k = locate(law_new, xi, hint=0)
        assert np.all(law_new.A[k] @ xi <= law_new.b[k] + 1e-9)
        assert locate(law_new, xi, hint=k) == k


def test_explicit_law_runs_the_same_closed_loop_as_online_osqp(law_new):
    p = preset("new")
    online, explicit = MPC(MPCSettings(eps_abs=1e-9, eps_rel=1e-9)), ExplicitMPC()
    r = math.radians(70.0)
    y, om = math.radians(15.0), 0.0
    s1 = online.init(p, y, y)
    s2 = explicit.init(p, y, y, table=law_new)
    worst = 0.0
    for _ in range(150):
        s1, u1 = online.step(s1, r, y)
        s2, u2 = explicit.step(s2, r, y)
        worst = max(worst, abs(u1 - u2))
        y, om = step_py(p, y, om, u1)
    assert worst < 1e-5


def test_drift_below_threshold_keeps_the_table_and_above_rebuilds():
    law = ExplicitMPC(SMALL)
    p = preset("new")
    st = law.init(p, 0.3, 0.3)
    slightly = p.replace(J=p.J * 1.01)
    assert linear_drift(st.table, slightly) == pytest.approx(1.0 - 1.0 / 1.01, rel=1e-9)
    assert law.set_params(st, slightly).table is st.table
    aged = preset("aged_350k")
    assert linear_drift(st.table, aged) > SMALL.drift_threshold
    st2 = law.set_params(st, aged)
    assert st2.table is not st.table
    np.testing.assert_allclose(st2.table.g, build_explicit(aged, SMALL).g)


@pytest.mark.parametrize("worker", ["thread", "process"])
def test_background_recompute_swaps_the_table_atomically_between_steps(worker):
    law = ExplicitMPC(SMALL)
    p, aged = preset("new"), preset("aged_350k")
    st = law.init(p, 0.3, 0.3)
    bg = BackgroundRecompute(law, worker=worker)
    try:
        old = st.table
        st = bg.offer(st, aged)
        assert st.params is aged and st.table is old  # compensation switched, table not yet
        y = 0.3
        n_old = 0
        while bg.busy:  # the loop keeps running on the old table meanwhile
            st, _u = law.step(st, 0.35, y)
            st = bg.poll(st)
            n_old += 1
            bg.wait(0.01)
        st = bg.poll(st)
        assert bg.n_rebuilds == 1 and n_old > 0
        assert st.table is not old
        np.testing.assert_allclose(st.table.ratios, [aged.K / aged.J, aged.K_fv / aged.J,
                                                      aged.theta_max - aged.theta_min])
        np.testing.assert_allclose(st.table.g, build_explicit(aged, SMALL).g)
        st, u = law.step(st, 0.35, y)
        assert math.isfinite(u)
        assert bg.offer(st, aged).table is st.table and not bg.busy  # no drift now: no rebuild
    finally:
        bg.close()


def test_background_worker_must_be_named():
    with pytest.raises(MPCError, match="worker"):
        BackgroundRecompute(ExplicitMPC(SMALL), worker="fork")


def test_bad_explicit_settings_say_what_to_fix():
    with pytest.raises(MPCError, match="omega_max"):
        ExplicitSettings(omega_max=0.0)
    with pytest.raises(MPCError, match="max_regions"):
        build_explicit(preset("new"), ExplicitSettings(mpc=MPCSettings(blocks=(2, 4, 8)), max_regions=3))


def test_neighbours_are_adjacent_regions(law_new):
    # every listed neighbour shares a facet: a point just across some facet of region i lies in it
    nb = law_new.neighbours
    assert np.all(nb[:, 0] == np.arange(law_new.n_regions))
    assert np.mean([len(set(row)) for row in nb]) > 2.0
    rng = np.random.default_rng(15)
    for i in rng.choice(law_new.n_regions, 20, replace=False):
        for j in set(nb[i][1:]) - {i}:
            # the two polytopes touch: their intersection, slightly relaxed, is not empty
            from mpc_throttle.control.mpc import chebyshev_ball

            A = np.vstack([law_new.A[i], law_new.A[j]])
            b = np.concatenate([law_new.b[i], law_new.b[j]]) + 1e-6
            _, radius = chebyshev_ball(A, b)
            assert radius >= 0.0
