"""The MPC in JAX (mpc_throttle.control.mpc.jax_form): same u as OSQP, same loop as the NumPy law."""

import math

import numpy as np
import pytest
from mpc_reference import seeded_points

from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.mpc import (
    P_C,
    ExplicitMPC,
    ExplicitMPCJax,
    ExplicitSettings,
    MPCSettings,
    OSQPSolver,
    build_qp,
    cached_explicit,
    evaluate_jax,
    jax_table,
)
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset


@pytest.fixture(scope="module")
def table():
    return cached_explicit(preset("new"))


def test_jax_law_gives_the_same_u_as_osqp_on_200_random_states(table):
    p = preset("new")
    s = MPCSettings(eps_abs=1e-9, eps_rel=1e-9)
    osqp = OSQPSolver(build_qp(p, s), s)
    jt = jax_table(table)
    ev = jax.jit(lambda pv, h: evaluate_jax(jt, pv, h))
    worst = 0.0
    hint = jnp.asarray(0, dtype=jnp.int32)
    for pv in seeded_points(p, s, build_qp(p, s), 200, 31)[0]:
        w_j, hint = ev(jnp.asarray(pv), hint)
        z, ok = osqp.solve(pv)
        assert ok
        worst = max(worst, abs((float(w_j) + pv[P_C]) - (z[0] + pv[P_C])))
    assert worst < 1e-5


def test_vmapped_searches_agree_with_the_full_search_and_numpy(table):
    from mpc_throttle.control.mpc import evaluate

    jt = jax_table(table)
    rng = np.random.default_rng(32)
    s = MPCSettings()
    P_np = seeded_points(preset("new"), s, build_qp(preset("new"), s), 64, 33)[0]
    P = jnp.asarray(P_np)
    hints = jnp.asarray(rng.integers(0, table.n_regions, 64), dtype=jnp.int32)  # mostly wrong hints
    w_full, k_full = jax.vmap(lambda pv, h: evaluate_jax(jt, pv, h, search_always=True))(P, hints)
    w_walk, k_walk = jax.vmap(lambda pv, h: evaluate_jax(jt, pv, h))(P, hints)  # neighbours, then chunks
    w_hint, _ = jax.vmap(lambda pv, h: evaluate_jax(jt, pv, h))(P, k_full)  # right hints
    one = jax.jit(lambda pv, h: evaluate_jax(jt, pv, h, batched=False))  # the single-lane (cond) form
    w_cond = np.array([float(one(P[i], hints[i])[0]) for i in range(64)])
    np.testing.assert_allclose(w_cond, np.asarray(w_full), atol=1e-12)
    np.testing.assert_allclose(np.asarray(w_walk), np.asarray(w_full), atol=1e-12)
    np.testing.assert_allclose(np.asarray(w_hint), np.asarray(w_full), atol=1e-12)
    for i in range(64):  # the same region as the NumPy point location, for the same hint
        assert int(k_walk[i]) == evaluate(table, P_np[i], int(hints[i]))[1]


def test_lane_selective_search_gives_every_lane_the_walks_region(table):
    """Under vmap only the lanes whose hint fails are searched, a group at a time: with lanes in and
    out of their regions (more out than one group holds), a table shared, per lane or in part per
    lane, and vmap nested, every lane gets the region of the per-lane walk and of the NumPy point
    location."""
    from mpc_throttle.control.mpc import evaluate
    from mpc_throttle.control.mpc.jax_form import SEARCH_GROUP

    jt = jax_table(table)
    rng = np.random.default_rng(34)
    s = MPCSettings()
    n = 6 * SEARCH_GROUP
    P_np = seeded_points(preset("new"), s, build_qp(preset("new"), s), n, 35)[0]
    P = jnp.asarray(P_np)
    _, k_full = jax.jit(jax.vmap(lambda pv, h: evaluate_jax(jt, pv, h, search_always=True)))(
        P, jnp.zeros(n, jnp.int32))
    wrong = rng.random(n) < 0.5  # about half the lanes left their region
    hints = jnp.asarray(np.where(wrong, rng.integers(0, table.n_regions, n), np.asarray(k_full)), dtype=jnp.int32)
    ref_w, ref_k = jax.jit(jax.vmap(lambda pv, h: evaluate_jax(jt, pv, h, batched=False)))(P, hints)  # walk
    w, k = jax.jit(jax.vmap(lambda pv, h: evaluate_jax(jt, pv, h)))(P, hints)
    per_lane = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *a.shape)), jt)
    w_b, k_b = jax.jit(jax.vmap(lambda t, pv, h: evaluate_jax(t, pv, h)))(per_lane, P, hints)
    # only the table's smaller arrays per lane (as a loop batches leaves below its sharing size)
    mixed_axes = jax.tree.map(lambda _: None, jt)._replace(b=0, neighbours=0, g0=0)
    mixed = jt._replace(b=per_lane.b, neighbours=per_lane.neighbours, g0=per_lane.g0)
    w_m, k_m = jax.jit(jax.vmap(lambda t, pv, h: evaluate_jax(t, pv, h), in_axes=(mixed_axes, 0, 0)))(
        mixed, P, hints)
    w_n, k_n = jax.jit(jax.vmap(jax.vmap(lambda pv, h: evaluate_jax(jt, pv, h))))(
        P.reshape(6, -1, P.shape[1]), hints.reshape(6, -1))
    for kk, ww in ((k, w), (k_b, w_b), (k_m, w_m), (k_n.reshape(-1), w_n.reshape(-1))):
        np.testing.assert_array_equal(np.asarray(kk), np.asarray(ref_k))
        np.testing.assert_allclose(np.asarray(ww), np.asarray(ref_w), atol=1e-12)
    for i in range(n):
        assert int(k[i]) == evaluate(table, P_np[i], int(hints[i]))[1]


def test_jax_law_under_scan_matches_the_numpy_law_step_by_step(table):
    p = preset("new")
    np_law = ExplicitMPC()
    jx = ExplicitMPCJax(table, ExplicitSettings())
    y0 = math.radians(20.0)
    r_seq = np.where(np.arange(250) < 10, math.radians(20.0), math.radians(75.0))
    st = np_law.init(p, y0, y0, table=table)
    y, om = y0, 0.0
    ys, us = [], []
    for r in r_seq:
        ys.append(y)
        st, u = np_law.step(st, float(r), y)
        us.append(u)
        y, om = step_py(p, y, om, u)

    def run(params, ys, rs):
        s0 = jx.init(params, ys[0], rs[0])

        def body(s, ry):
            s, u = jx.step(s, ry[0], ry[1])
            return s, u

        return jax.lax.scan(body, s0, jnp.stack([rs, ys], axis=1))[1]

    u_j = jax.jit(run)(p, jnp.asarray(ys), jnp.asarray(r_seq))
    np.testing.assert_allclose(np.asarray(u_j), np.asarray(us), atol=1e-8)


def test_set_params_inside_jit_takes_the_new_compensation(table):
    jx = ExplicitMPCJax(table, ExplicitSettings())
    new, aged = preset("new"), preset("aged_350k")

    @jax.jit
    def two(params_a, params_b):
        s = jx.init(params_a, 0.5, 0.5)
        s, u1 = jx.step(s, 0.5, 0.5)
        s = jx.set_params(s, params_b)
        s, u2 = jx.step(s, 0.5, 0.5)
        return u1, u2

    u1, u2 = two(new, aged)
    assert np.isfinite(float(u1)) and np.isfinite(float(u2))
    assert abs(float(u2) - float(u1)) < 1.0  # bumpless: the disturbance estimate was rebased


def test_set_params_outside_jit_rebuilds_once_when_the_linear_part_drifts():
    from mpc_throttle.control.mpc import MPCSettings as S

    small = ExplicitSettings(mpc=S(blocks=(2, 4, 8)), n_check=2000)
    new, aged = preset("new"), preset("aged_350k")
    jx = ExplicitMPCJax.from_params(new, small)
    s0 = jx.init(new, 0.5, 0.5)
    s1 = jx.set_params(s0, aged)
    assert s1.table.A.shape != s0.table.A.shape or not np.allclose(s1.table.g0[:5], s0.table.g0[:5])
    np.testing.assert_allclose(np.asarray(s1.table.ratios)[0], aged.K / aged.J)
    s2 = jx.set_params(s1, aged)  # same parameters again: no second rebuild
    assert s2.table is s1.table


def test_jax_law_meets_the_step_targets_inside_the_jax_step_suite(table):
    from benchmarks.loop.steps import STEP_SUITE, run_step_suite

    large = tuple(c for c in STEP_SUITE if c.large)
    res = run_step_suite(ExplicitMPCJax(table), preset("new"), cases=large, backend="jax", plant_name="new")
    for m in res.metrics:
        assert m.ratio <= 1.3 and m.overshoot_deg <= 0.2 and m.sse_deg <= 0.05, m
