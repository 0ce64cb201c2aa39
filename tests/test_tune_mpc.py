"""The MPC tuner's JAX QP: the same QP and observer as the NumPy/SciPy forms, the box QP against
an independent solver, the law against the catalogue's explicit MPC in a closed loop, and the
tuning gradient against central finite differences."""

import math

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from benchmarks.tune.cost import NORMED, CostSettings
from benchmarks.tune.mpc_law import QPMPC, WEIGHTS, box_qp, observer_model, qp_matrices
from benchmarks.tune.smooth_loop import SmoothLoop
from benchmarks.tune.space import MPCSpace
from benchmarks.tune.tuner import ExactRunner, build_batch, loss_and_grad
from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.mpc import ExplicitMPCJax, ExplicitSettings, MPCSettings
from mpc_throttle.control.mpc.observer import build_observer
from mpc_throttle.control.mpc.qp import build_qp
from mpc_throttle.model.fleet import sample_fleet
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import load_throttle

DT = 0.002


def _weights(rng):
    d = MPCSettings()
    return {k: float(getattr(d, k)) * math.exp(rng.uniform(-1.5, 1.5)) for k in WEIGHTS}


def _jparams(p):
    return jax.tree.map(lambda a: jnp.asarray(a, dtype=float), p)


@pytest.mark.parametrize("preset, seed", [("new", 1), ("aged_350k", 2)])
def test_qp_and_observer_match_the_numpy_forms(preset, seed):
    p = load_throttle(preset)
    w = _weights(np.random.default_rng(seed))
    s = MPCSettings(**w)
    form = build_qp(p, s)
    m = len(s.blocks)
    H, F, Pi = qp_matrices(_jparams(p), s, {k: jnp.asarray(v) for k, v in w.items()})
    np.testing.assert_allclose(np.asarray(H), form.H[:m, :m], rtol=1e-9, atol=1e-12 * np.abs(form.H).max())
    np.testing.assert_allclose(np.asarray(F), form.F[:m], rtol=1e-9, atol=1e-12 * np.abs(form.F).max())
    np.testing.assert_allclose(np.asarray(Pi), form.preview, rtol=1e-9, atol=1e-12 * np.abs(form.preview).max())
    law = QPMPC(w, MPCSettings(dt=DT))
    st = law.init(_jparams(p), 0.3, 0.3)
    np.testing.assert_allclose(np.asarray(st.obs_L), build_observer(p, s).L, rtol=1e-7)


def test_box_qp_matches_bounded_least_squares():
    p = load_throttle("new")
    rng = np.random.default_rng(4)
    s = MPCSettings(**_weights(rng))
    form = build_qp(p, s)
    m = len(s.blocks)
    H = form.H[:m, :m]
    chol = np.linalg.cholesky(H)
    f = jax.jit(box_qp)
    for _ in range(100):  # parameter vectors of the throttle's range: errors, speeds, moves, compensation
        pv = np.r_[np.radians(rng.normal(0, 5)), rng.normal(0, 10), rng.normal(0, 30), rng.uniform(-40, 40),
                   rng.uniform(0.1, 1.4), rng.normal(0, 1, m) * np.abs(form.F[:m, :5]).max() * 0.05]
        q = form.F[:m] @ pv
        lo = np.full(m, -100.0) - pv[3]
        hi = np.full(m, 100.0) - pv[3]
        w = np.asarray(f(jnp.asarray(H), jnp.asarray(q), jnp.asarray(lo), jnp.asarray(hi)))
        ref = lsq_linear(chol.T, -np.linalg.solve(chol, q), bounds=(lo, hi), method="bvls", tol=1e-14).x
        np.testing.assert_allclose(w, ref, atol=1e-8)


def test_box_qp_gradient_is_the_kkt_derivative():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(5, 5))
    H = A @ A.T + 0.5 * np.eye(5)
    q = rng.normal(0, 3, 5)
    lo, hi = -np.ones(5), np.ones(5)

    def f(qq):
        return jnp.sum(box_qp(jnp.asarray(H), qq, jnp.asarray(lo), jnp.asarray(hi)) * jnp.arange(1.0, 6.0))

    g = np.asarray(jax.grad(f)(jnp.asarray(q)))
    eps = 1e-6
    fd = np.array([(float(f(jnp.asarray(q + eps * e))) - float(f(jnp.asarray(q - eps * e)))) / (2 * eps)
                   for e in np.eye(5)])
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)


def test_law_follows_the_catalogue_mpc_in_a_closed_loop():
    """At the hand weights the JAX QP law and the explicit law (the catalogue's MPC in the JAX
    loop) give the same duty on the exact plant, away from the end stops (mid-travel ramps)."""
    p = load_throttle("new")
    n = 600
    k = np.arange(n)
    r = np.radians(np.stack([np.clip(25 + 0.8 * np.maximum(k - 20, 0), 25, 60),
                             np.clip(50 - 0.8 * np.maximum(k - 20, 0), 20, 50)]))
    tg = np.radians(np.stack([np.where(k < 20, 25.0, 60.0), np.where(k < 20, 50.0, 20.0)]))
    noise = np.random.default_rng(0).standard_normal((2, n, 2))
    pp = _jparams(ThrottleParams.stack([p, p]))
    sp = MPCSpace()
    th_qp = ExactRunner(sp, DT)(sp.zero(), pp, pp, r, tg, noise)
    from benchmarks.loop.closed_loop import LoopInputs, LoopSettings, run_loops

    law = ExplicitMPCJax.from_params(p, ExplicitSettings(mpc=MPCSettings(dt=DT)))
    res = run_loops(law, pp, pp, pp, LoopInputs(r, np.zeros_like(r), noise, tg), LoopSettings(dt=DT))
    assert np.max(np.abs(np.degrees(th_qp - res.theta))) < 1e-3


def test_mpc_gradient_matches_central_differences():
    s = SmoothLoop(chunk=50)
    fleet = sample_fleet(2, 5)
    k = np.arange(100)
    r = np.radians(np.stack([np.clip(30 + 0.8 * np.maximum(k - 20, 0), 30, 50), np.full(100, 40.0)]))
    tg = np.radians(np.stack([np.where(k < 20, 30.0, 50.0), np.full(100, 40.0)]))
    batch = build_batch(fleet.members, load_throttle("new"), r, tg, [100, 100], s,
                        step_moves=((20.0, 21.0),), step_after_s=0.1)
    sp = MPCSpace()
    vg = loss_and_grad(sp, s, CostSettings())
    norms = {key: jnp.asarray(np.float64(1.0)) for key in NORMED}
    z = np.random.default_rng(5).normal(0.0, 0.3, sp.size)
    (_, _), g = vg(jnp.asarray(z), batch, norms)
    g = np.asarray(g)
    eps = 1e-5
    fd = np.zeros_like(z)
    for i in range(z.size):
        zp, zm = z.copy(), z.copy()
        zp[i] += eps
        zm[i] -= eps
        cp = float(vg(jnp.asarray(zp), batch, norms)[0][0])
        fd[i] = (cp - float(vg(jnp.asarray(zm), batch, norms)[0][0])) / (2 * eps)
    assert np.all(np.isfinite(g)) and np.linalg.norm(fd) > 0
    assert np.linalg.norm(g - fd) / np.linalg.norm(fd) <= 1e-3, (g, fd)


def test_mpc_map_is_the_hand_setting_at_zero_and_inverts():
    sp = MPCSpace()
    assert sp.settings_json(sp.zero()) == pytest.approx(sp.hand(), rel=1e-12)
    z = np.random.default_rng(2).normal(0.0, 0.8, sp.size)
    st = sp.settings_json(z)
    for key, v in st.items():
        assert sp.hand()[key] / 10 < v < sp.hand()[key] * 10
    np.testing.assert_allclose(sp.from_settings(st), z, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("age", [1.2e-3])
def test_observer_with_the_reading_age_is_scipys_kalman_gain(age):
    """QPMPC(sample_age=τ): the steady-state Kalman gain of the reading θ − τ·ω (C = (1, −τ, 0))
    on the catalogue observer's model, against SciPy's DARE; τ = 0 keeps the catalogue's gain."""
    import scipy.linalg

    p = load_throttle("new")
    s = MPCSettings(dt=DT)
    obs = build_observer(p, s)
    C = np.array([[1.0, -age, 0.0]])
    Qn = np.diag([1e-14, s.sigma_omega ** 2, s.sigma_d ** 2])
    Rn = np.array([[s.sigma_theta ** 2]])
    Pp = scipy.linalg.solve_discrete_are(obs.phi.T, C.T, Qn, Rn)
    L = (Pp @ C.T / (C @ Pp @ C.T + Rn)).ravel()
    w = {k: jnp.asarray(float(getattr(s, k))) for k in WEIGHTS}
    np.testing.assert_allclose(np.asarray(observer_model(_jparams(p), s, w, age).L), L, rtol=1e-6)
    assert not np.allclose(L, obs.L, rtol=1e-3)  # the age changes the gain
    np.testing.assert_allclose(np.asarray(observer_model(_jparams(p), s, w).L), obs.L, rtol=1e-7)
