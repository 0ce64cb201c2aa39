"""The JAX online estimator against the NumPy one (the Pi's), under jit/scan/vmap, and its behaviour.

Reference: :class:`identification.online.OnlineEstimator` fed the same samples one by one.  The
traces are simulated on the exact plant with seeded sensor noise: closed loop (the identification
experiment controller tracking WLTC-like ramps or random steps, with the plant switching from
``new`` to ``aged_350k``) and open loop (``simulate_jit`` driven by random duty steps and ramps).
"""

import dataclasses
import math

import numpy as np
import pytest

from identification.experiment import (
    random_steps_reference,
    simulate_closed_loop,
    simulate_open_loop,
    wltc_like_reference,
)
from identification.online import OnlineEstimator, OnlineSettings, prior_vector
from identification.online_jax import OnlineJaxError, estimate, estimate_std, jax_adaptation
from identification.regressors import NAMES
from mpc_throttle._jax import jax, jnp
from mpc_throttle.model import preset

DT = 0.002
NEW, AGED = preset("new"), preset("aged_350k")
FIELDS = [f.name for f in dataclasses.fields(NEW)]
T_SWITCH = 20.0


def _duty_steps_and_ramps(n: int, seed: int) -> np.ndarray:
    """Open-loop duty [%]: random levels in [−5, 30] %, reached by a step or a ramp, 0.2–1.2 s each."""
    rng = np.random.default_rng(seed)
    u = np.empty(n)
    k, level = 0, 15.0
    while k < n:
        m = int(rng.uniform(0.2, 1.2) / DT)
        new = rng.uniform(-5.0, 30.0)
        seg = np.full(m, new) if rng.uniform() < 0.5 else np.linspace(level, new, m)
        u[k: k + m] = seg[: n - k]
        k += m
        level = new
    return u


@pytest.fixture(scope="module")
def traces():
    """(u, θ_meas) of each test trace."""
    out = {}
    r = wltc_like_reference(3 * T_SWITCH, DT, seed=1)
    log = simulate_closed_loop(NEW, r, DT, seed=3, switch=(T_SWITCH, AGED))
    out["closed_wltc_switch"] = (log.u_pct, log.theta_rad)
    for i, seed in enumerate((4, 5)):
        ref = random_steps_reference(20.0, DT, seed=seed, lo_deg=14.0, hi_deg=75.0) if i == 0 else \
            wltc_like_reference(20.0, DT, seed=seed)
        log = simulate_closed_loop(AGED if i else NEW, ref, DT, seed=10 + seed, prior=NEW)
        out[f"closed_{seed}"] = (log.u_pct, log.theta_rad)
    log = simulate_open_loop(NEW, _duty_steps_and_ramps(10000, 7), DT, seed=11)
    out["open_loop"] = (log.u_pct, log.theta_rad)
    return out


@pytest.fixture(scope="module")
def estimator():
    return jax_adaptation(NEW, DT)


@pytest.fixture(scope="module")
def run_from(estimator):
    """jit(scan) of the JAX step over a trace from a state: final state, publish flags, parameters."""

    def run(e0, us, ys):
        def body(e, x):
            e, p, pub = estimator.step(e, x[0], x[1])
            return e, (pub, p, estimate(e))

        return jax.lax.scan(body, e0, (us, ys))

    return jax.jit(run)


@pytest.fixture(scope="module")
def run_jax(run_from, estimator):
    return lambda us, ys: run_from(estimator.init, us, ys)


def _run_numpy(u, theta):
    est = OnlineEstimator(NEW)
    pubs = []
    for k in range(u.size):
        p = est.update(float(u[k]), float(theta[k]))
        if p is not None:
            pubs.append((k, p))
    return est, pubs


@pytest.fixture(scope="module")
def numpy_runs(traces):
    return {name: _run_numpy(*tr) for name, tr in traces.items()}


@pytest.mark.parametrize("name", ["closed_wltc_switch", "closed_4", "open_loop"])
def test_same_publications_and_estimate_as_the_numpy_estimator(name, traces, numpy_runs, run_jax):
    u, theta = traces[name]
    assert u.size >= 10000  # ≥ 20 s at 500 Hz
    ref, pubs = numpy_runs[name]
    est, (flags, params, _) = run_jax(jnp.asarray(u), jnp.asarray(theta))
    at = np.flatnonzero(np.asarray(flags))
    assert len(pubs) >= 10 and ref.rows > 500  # a trace that exercises the gate, RLS and offers
    np.testing.assert_array_equal(at, [k for k, _ in pubs])
    for f in FIELDS:
        got = np.asarray(getattr(params, f))[at]
        want = np.array([float(getattr(p, f)) for _, p in pubs])
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=0.0, err_msg=f)
    # Between offers the step returns the last published set (the prior before the first).
    first = at[0]
    np.testing.assert_allclose(np.asarray(params.T_c)[:first], NEW.T_c, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(params.T_c)[-1], float(ref.published.T_c), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(est.p), ref.state.p, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(estimate(est)), [ref.estimate[k] for k in NAMES], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(est.R), ref.state.R, rtol=1e-9, atol=1e-9 * np.abs(ref.state.R).max())
    np.testing.assert_allclose(np.asarray(estimate_std(est)), [ref.std[k] for k in NAMES], rtol=1e-9)
    assert int(est.rows) == ref.rows and int(est.rejected) == ref.rejected and int(est.count) == u.size


def test_vmap_over_traces_equals_single_runs(traces, numpy_runs, estimator, run_jax):
    names = ["closed_4", "closed_5", "open_loop"]
    n = min(traces[k][0].size for k in names)
    U = jnp.asarray(np.stack([traces[k][0][:n] for k in names]))
    Y = jnp.asarray(np.stack([traces[k][1][:n] for k in names]))
    est_b, (flags_b, params_b, _) = jax.jit(jax.vmap(run_jax))(U, Y)
    for i, name in enumerate(names):
        est, (flags, params, _) = run_jax(U[i], Y[i])
        np.testing.assert_array_equal(np.asarray(flags_b[i]), np.asarray(flags))
        for a, b in zip(jax.tree.leaves(est_b), jax.tree.leaves(est)):
            np.testing.assert_allclose(np.asarray(a[i]), np.asarray(b), rtol=1e-12, atol=0.0)
        np.testing.assert_allclose(np.asarray(params_b.K_fv[i]), np.asarray(params.K_fv), rtol=1e-12)
        # and each lane made the NumPy estimator's offers
        want = [k for k, _ in numpy_runs[name][1] if k < n]
        np.testing.assert_array_equal(np.flatnonzero(np.asarray(flags_b[i])), want)
    assert len({int(e) for e in est_b.rows}) == 3  # three different traces


def test_follows_the_plant_from_new_to_aged(traces, run_jax):
    """Issue 6 and tests/test_ident_online.py: after new → aged_350k the estimate of T_c/K is within
    5 % within 30 s, J/K and K_fv/K within 10 % at the end, and the offers move gradually there."""
    u, theta = traces["closed_wltc_switch"]
    _, (flags, params, est) = run_jax(jnp.asarray(u), jnp.asarray(theta))
    flags, est = np.asarray(flags), np.asarray(est)
    t = np.arange(u.size) * DT
    new, aged = prior_vector(NEW), prior_vector(AGED)
    i = NAMES.index("T_c_K")
    assert aged[i] / new[i] > 1.25  # the aged throttle has clearly more friction
    before = (t > 10.0) & (t < T_SWITCH)
    np.testing.assert_array_less(np.abs(est[before, i] / new[i] - 1.0), 0.05)
    after = t >= T_SWITCH + 30.0
    np.testing.assert_array_less(np.abs(est[after, i] / aged[i] - 1.0), 0.05)
    for name in ("J_K", "K_fv_K"):
        j = NAMES.index(name)
        assert abs(est[-1, j] / aged[j] - 1.0) < 0.10, name
    tc = (np.asarray(params.T_c) / np.asarray(params.K))[flags]
    assert np.sum(flags[t < T_SWITCH]) >= 5 and np.sum(flags[t >= T_SWITCH]) >= 20
    np.testing.assert_array_less(np.abs(np.diff(tc)) / tc[:-1], OnlineSettings().max_step + 1e-9)
    assert abs(tc[-1] / aged[i] - 1.0) < 0.05
    # K, the limp-home edges and the stops are held at the prior's
    for f in ("K", "theta_lh_minus", "theta_lh_plus", "theta_min", "theta_max"):
        assert np.all(np.asarray(getattr(params, f)) == getattr(NEW, f)), f


@pytest.fixture(scope="module")
def rest_trace():
    """10 minutes of closed loop at a constant 40° reference; the plate settles within 0.1 s."""
    r = np.full(int(600.0 / DT), math.radians(40.0))
    log = simulate_closed_loop(NEW, r, DT, seed=21)
    return log.u_pct, log.theta_rad, np.radians(log.extra["theta_true_deg"])


def test_constant_reference_for_ten_minutes_never_publishes_nor_changes_R(rest_trace, estimator, run_jax):
    u, theta, theta_true = rest_trace
    k0 = int(1.0 / DT)
    omega = np.diff(theta_true[k0:]) / DT
    assert np.abs(omega).max() < OnlineSettings().omega_min  # the plate is at rest (stuck) from 1 s on
    est, (flags, _, _) = run_jax(jnp.asarray(u[k0:]), jnp.asarray(theta[k0:]))
    assert not np.any(np.asarray(flags))
    np.testing.assert_array_equal(np.asarray(est.R), np.asarray(estimator.init.R))
    np.testing.assert_array_equal(np.asarray(est.p), prior_vector(NEW))
    np.testing.assert_array_equal(np.asarray(est.published), prior_vector(NEW))
    nbuf = estimator.init.theta.size
    assert int(est.rows) == 0 and int(est.rejected) == u.size - k0 - nbuf + 1


def test_after_the_initial_move_a_resting_plate_leaves_R_alone(rest_trace, run_jax, run_from):
    u, theta, _ = rest_trace
    k1 = int(1.0 / DT)
    est1, _ = run_jax(jnp.asarray(u[:k1]), jnp.asarray(theta[:k1]))
    assert int(est1.rows) > 0  # the move from limp-home to 40° did carry information
    rest, (flags, _, _) = run_from(est1, jnp.asarray(u[k1:]), jnp.asarray(theta[k1:]))
    assert not np.any(np.asarray(flags))
    np.testing.assert_array_equal(np.asarray(rest.R), np.asarray(est1.R))
    np.testing.assert_array_equal(np.asarray(rest.p), np.asarray(est1.p))



def test_a_non_finite_sample_is_skipped(estimator):
    step = jax.jit(estimator.step)
    e = estimator.init
    for k in range(40):
        e, _, _ = step(e, 20.0 + k, 0.5 + 0.01 * k)
    assert int(e.rows) > 0
    for bad in ((math.nan, 0.5), (20.0, math.inf)):
        e2, p, pub = step(e, *bad)
        assert not bool(pub)
        for a, b in zip(jax.tree.leaves(e2), jax.tree.leaves(e)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert float(p.T_c) == pytest.approx(NEW.T_c, rel=1e-12)


def test_bad_arguments_are_refused():
    with pytest.raises(OnlineJaxError, match="dt"):
        jax_adaptation(NEW, 0.001, OnlineSettings(dt=0.002))
    with pytest.raises(OnlineJaxError, match="batch"):
        jax_adaptation(type(NEW).stack([NEW, AGED]))
    with pytest.raises(OnlineJaxError, match="ThrottleParams"):
        jax_adaptation(NEW.as_dict())
    assert jax_adaptation(NEW, 0.001).init.theta.size == jax_adaptation(NEW, 0.001,
                                                                        OnlineSettings(dt=0.001)).init.theta.size
