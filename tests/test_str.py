"""STR: RLS against batch least squares and a known system, the Diophantine solution, the nominal
model against scipy, adaptation on the aged throttle, and the JAX/Python forms against each other."""

import math

import numpy as np
import pytest
from scipy.signal import cont2discrete

from mpc_throttle._jax import jax
from mpc_throttle.control.rls import rls_init, rls_update
from mpc_throttle.control.str_ import STR, STRError, diophantine, nominal_model, read_model
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset

NEW = preset("new")
AGED = preset("aged_350k")
DEG = math.pi / 180


def _arx_data(n, seed, noise=0.01):
    """y_k = 1.5 y_{k−1} − 0.7 y_{k−2} + u_{k−1} + 0.5 u_{k−2} + e_k (A&W Example 2.2's system)."""
    rng = np.random.default_rng(seed)
    u = rng.choice([-1.0, 1.0], n)
    y = np.zeros(n)
    for k in range(2, n):
        y[k] = 1.5 * y[k - 1] - 0.7 * y[k - 2] + u[k - 1] + 0.5 * u[k - 2] + noise * rng.normal()
    phi = np.stack([y[1:-1], y[:-2], u[1:-1], u[:-2]], axis=1)
    return phi, y[2:]


def test_rls_converges_to_the_true_parameters():
    phi, y = _arx_data(3000, seed=1)
    s = rls_init((0.0, 0.0, 0.0, 0.0), (100.0,) * 4)
    for f, t in zip(phi, y):
        s, _ = rls_update(s, tuple(f), t)
    assert np.allclose(s.theta, [1.5, -0.7, 1.0, 0.5], atol=2e-3)


def test_rls_without_forgetting_is_batch_least_squares():
    phi, y = _arx_data(400, seed=2, noise=0.1)
    p0 = 1e6
    s = rls_init((0.0,) * 4, (p0,) * 4)
    for f, t in zip(phi, y):
        s, _ = rls_update(s, tuple(f), t)
    # RLS with prior (θ0 = 0, P0 = p0·I) is ridge regression with weight 1/p0
    ref = np.linalg.solve(phi.T @ phi + np.eye(4) / p0, phi.T @ y)
    assert np.allclose(s.theta, ref, rtol=1e-7, atol=1e-9)
    assert np.allclose(np.array(s.P), np.linalg.inv(phi.T @ phi + np.eye(4) / p0), rtol=1e-6, atol=1e-12)


def test_rls_gate_and_covariance_bound():
    phi, y = _arx_data(500, seed=3)
    s0 = rls_init((0.0,) * 4, (1.0,) * 4)
    s1, _ = rls_update(s0, tuple(phi[10]), y[10], lam=0.9, active=False)
    assert s1 == s0  # no update without excitation: forgetting cannot blow P up
    s = s0
    for f, t in zip(phi, y):
        s, _ = rls_update(s, tuple(0.0 * f), t, lam=0.9, trace_max=5.0)  # zero regressor, λ < 1
    assert np.trace(np.array(s.P)) <= 5.0 + 1e-9


def test_diophantine_solution_satisfies_the_polynomial_identity():
    rng = np.random.default_rng(5)
    for _ in range(20):
        a1, a2 = rng.uniform(-1.9, -1.0), rng.uniform(0.0, 0.95)
        b0, b1 = rng.uniform(0.1, 2.0), rng.uniform(0.05, 2.0)
        c = tuple(np.poly(rng.uniform(0.1, 0.9, 4))[1:])
        r1, s0, s1, s2 = diophantine(a1, a2, b0, b1, c)
        lhs = np.polyadd(np.polymul(np.polymul([1, a1, a2], [1, -1]), [1, r1]), np.polymul([b0, b1], [s0, s1, s2]))
        assert np.allclose(lhs, np.concatenate([[1.0], c]), atol=1e-9)


def test_nominal_model_is_the_zoh_of_the_compensated_throttle():
    h = 0.002
    a1, a2, b0, b1 = nominal_model(NEW, h)
    num, den, _ = cont2discrete(([NEW.K], [NEW.J, NEW.K_fv, 0.0]), h, method="zoh")
    num = np.trim_zeros(np.ravel(num), "f")
    assert np.allclose(den, [1.0, a1, a2], rtol=1e-10)
    assert np.allclose(num, [b0, b1], rtol=1e-8)


def _closed_loop(law, p_ctrl, p_plant, refs, y0, age=0.0):
    """The law on the exact plant, reading the angle ``age`` [s] before each control instant (the
    plant run h − age, read, then run age with the same duty)."""
    s = law.init_py(p_ctrl, y0, y0)
    th, om, ys, us = y0, 0.0, [], []
    y = th
    for r in refs:
        ys.append(y)
        s, u = law.step_py(s, float(r), y)
        us.append(u)
        if age == 0.0:
            th, om = step_py(p_plant, th, om, u)
            y = th
        else:
            th, om = step_py(p_plant, th, om, u, law.dt - age, 4)
            y = th
            th, om = step_py(p_plant, th, om, u, age, 6)
    return s, np.array(ys), np.array(us)


def test_str_learns_the_aged_throttle():
    """Tuned for new, run on aged: the estimate moves to the aged throttle's own ZOH model."""
    rng = np.random.default_rng(0)
    refs = np.repeat(rng.uniform(15, 70, 40), 250) * DEG
    law = STR(sample_age=0.0)
    s, ys, _ = _closed_loop(law, NEW, AGED, refs, 10 * DEG)
    a1, a2, b0, b1 = nominal_model(AGED, law.dt)
    beta = nominal_model(NEW, law.dt)[2]
    a_hat, b0n, b1n, _ = s.rls.theta
    assert a_hat == pytest.approx(a2, abs=2e-3)
    assert b0n * beta == pytest.approx(b0, rel=0.02)
    assert b1n * beta == pytest.approx(b1, rel=0.02)
    # and the start (new) is measurably different from the truth (aged), so this is learning
    assert abs(beta - b0) / b0 > 0.08
    assert np.max(np.abs(ys[-200:] - refs[-200:])) < 0.1 * DEG


def test_read_model_is_the_zoh_of_a_late_reading():
    """The velocity form's input coefficients for a reading τ old, against scipy: simulate the
    ZOH plant from rest with a unit pulse of u and read θ(t_k − τ)."""
    h, tau = 0.002, 0.0012
    A = np.array([[0.0, 1.0], [0.0, -AGED.K_fv / AGED.J]])
    B = np.array([[0.0], [AGED.K / AGED.J]])

    def zoh(t):
        return cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), t, method="zoh")[:2]

    (Ad1, Bd1), (Ad2, Bd2) = zoh(h - tau), zoh(tau)
    x, ys = np.zeros(2), [0.0]
    for k in range(6):
        u = 1.0 if k == 0 else 0.0
        x = Ad1 @ x + Bd1[:, 0] * u
        ys.append(x[0])
        x = Ad2 @ x + Bd2[:, 0] * u
    dy = np.diff(ys)  # Δy_k = a·Δy_{k−1} + b0τ·u_{k−1} + b1τ·u_{k−2} + b2τ·u_{k−3}, u a unit pulse at 0
    _, a, _, _ = nominal_model(AGED, h)
    b = read_model(AGED, h, tau)
    assert dy[0] == pytest.approx(b[0], rel=1e-9)
    assert dy[1] - a * dy[0] == pytest.approx(b[1], rel=1e-9)
    assert dy[2] - a * dy[1] == pytest.approx(b[2], rel=1e-9)
    assert abs(dy[3] - a * dy[2]) < 1e-12 * abs(b[0])
    assert sum(b) == pytest.approx(sum(nominal_model(AGED, h)[2:]), rel=1e-9)
    assert read_model(AGED, h, 0.0) == pytest.approx((*nominal_model(AGED, h)[2:], 0.0), abs=1e-15)


def test_str_on_a_late_reading_learns_the_model_its_design_is_for():
    """The aged run again with the angle read 1.2 ms before each instant: told that age, the RLS
    estimates the aged throttle's (undelayed) model within 5 %; not told, the lag is learnt as a
    slower input (b0 about 30 % low, b1 30 % high) — at least five times further off."""
    rng = np.random.default_rng(0)
    refs = np.repeat(rng.uniform(15, 70, 40), 250) * DEG
    _, a2, b0, b1 = nominal_model(AGED, 0.002)
    beta = nominal_model(NEW, 0.002)[2]
    err = {}
    for told in (0.0, 0.0012):
        s, ys, _ = _closed_loop(STR(sample_age=told), NEW, AGED, refs, 10 * DEG, 0.0012)
        a_hat, b0n, b1n, _ = s.rls.theta
        err[told] = max(abs(b0n * beta / b0 - 1.0), abs(b1n * beta / b1 - 1.0))
        if told:
            assert a_hat == pytest.approx(a2, abs=3e-3)
            assert np.max(np.abs(ys[-200:] - refs[-200:])) < 0.1 * DEG
    assert err[0.0012] < 0.05 and err[0.0012] < err[0.0] / 5.0, err


def test_jax_and_python_forms_agree_on_a_closed_loop_trace():
    law = STR()
    rng = np.random.default_rng(9)
    refs = np.repeat(rng.uniform(3, 80, 30), 100) * DEG
    s, ys, us = _closed_loop(law, NEW, AGED, refs, 10 * DEG, 0.0012)
    step = jax.jit(law.step)
    sj = law.init(NEW, 10 * DEG, 10 * DEG)
    uj = []
    for k, r in enumerate(refs):
        sj, u = step(sj, r, ys[k])
        uj.append(float(u))
    assert np.max(np.abs(np.array(uj) - us)) < 1e-6
    assert np.allclose(np.array(sj.rls.theta), s.rls.theta, rtol=1e-9, atol=1e-12)
    assert s.rls.theta != law.init_py(NEW, 0.1, 0.1).rls.theta  # the trace did adapt


def test_set_params_is_bumpless():
    law = STR(sample_age=0.0)
    s = law.init_py(NEW, 20 * DEG, 20 * DEG)
    th, om, us = 20 * DEG, 0.0, []
    for k in range(300):
        if k == 150:
            s = law.set_params_py(s, AGED)
        s, u = law.step_py(s, 20 * DEG, th)
        th, om = step_py(NEW, th, om, u)
        us.append(u)
    assert max(abs(np.diff(us[140:]))) <= 0.5


def test_str_rejects_bad_settings():
    with pytest.raises(STRError, match="forgetting"):
        STR(lam=0.5)
    with pytest.raises(STRError, match="rad"):
        STR(dy_min=1.0)
