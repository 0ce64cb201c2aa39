"""The regression (R1) behind batch LS and the online estimator, and the NumPy smooth models."""

import math

import numpy as np
import pytest

from identification.online import prior_vector
from identification.regressors import Kernel, RegressionError, build_regression, noise_sigma, spring_columns
from identification.smooth_np import step_batch, step_batch_stick
from mpc_throttle.model import preset
from mpc_throttle.model.spring import spring_torque


@pytest.mark.parametrize("M", [3, 4, 8, 25])
def test_kernel_derivatives_are_exact_on_polynomials(M):
    dt = 0.002
    k = Kernel.make(M, dt)
    t = 0.3 + np.arange(-M, M + 1) * dt
    for c in ([1.0, -2.0, 3.0], [0.5, 1.0, -4.0, 7.0]):
        th = np.polyval(c, t)
        d1 = np.polyval(np.polyder(c), t)
        d2 = np.polyval(np.polyder(c, 2), t)
        assert k.w1 @ th == pytest.approx(k.w0 @ d1, rel=1e-9, abs=1e-9)
        assert k.w2 @ th == pytest.approx(k.w0 @ d2, rel=1e-9, abs=1e-9)
    assert k.w0.sum() == pytest.approx(1.0) and k.wu.sum() == pytest.approx(1.0)


def test_kernel_rejects_a_window_too_short_for_its_moments():
    with pytest.raises(RegressionError, match="≥ 3"):
        Kernel.make(2, 0.002)


def test_spring_columns_reproduce_spring_torque():
    p = preset("aged_350k")
    n = p.normalised()
    th = np.linspace(p.theta_min, p.theta_max, 997)
    c = spring_columns(th, p.theta_lh_minus, p.theta_lh_plus)
    ts = c @ np.array([n.m_lh_minus_K, n.m_lh_plus_K, n.k_minus_K, n.k_plus_K])
    np.testing.assert_allclose(ts, spring_torque(p, th) / p.K, rtol=1e-12, atol=1e-12)


def test_noise_free_sweep_satisfies_the_regression_with_the_true_parameters():
    """On the exact plant (no noise) the filtered equation holds to ~1e-3 % and LS returns p."""
    from mpc_throttle.model.plant import simulate_jit
    from mpc_throttle.model.static_map import triangle_sweep

    p = preset("new")
    u = triangle_sweep(40, 20, 1)
    xs = simulate_jit(p, (p.theta_lh, 0.0), u)
    th = np.concatenate([[p.theta_lh], np.asarray(xs.theta)[:-1]])
    # omega_min explicit: with no noise the default threshold falls to its 0.002 rad/s floor, where
    # windows next to a stuck sample pass the ±span motion detector (the gate, not the equation).
    reg = build_regression(th, u, 0.002, p.theta_lh_minus, p.theta_lh_plus, M=6, omega_min=0.01,
                           theta_limits=(p.theta_min, p.theta_max))
    truth = prior_vector(p)
    resid = reg.y - reg.Phi @ truth
    assert len(reg.y) > 2000
    assert np.sqrt(np.mean(resid**2)) < 2e-3  # % duty, against u of tens of %
    sol = np.linalg.lstsq(reg.Phi, reg.y, rcond=None)[0]
    np.testing.assert_allclose(sol[:5], truth[:5], rtol=5e-3)


def test_noise_sigma_recovers_white_noise():
    rng = np.random.default_rng(1)
    t = np.arange(20000) * 0.002
    th = 0.3 + 0.2 * np.sin(2 * t) + rng.normal(0, 5e-5, t.size)
    assert noise_sigma(th) == pytest.approx(5e-5, rel=0.05)


def test_regression_rejects_data_that_never_moves():
    th = np.full(500, 0.2)
    reg = build_regression(th, np.zeros(500), 0.002, 0.14, 0.21)
    assert len(reg.y) == 0
    with pytest.raises(RegressionError, match="too few"):
        build_regression(th[:10], np.zeros(10), 0.002, 0.14, 0.21)


def test_numpy_smooth_model_matches_the_jax_smooth_model():
    import jax

    from mpc_throttle.model.smooth import SmoothSettings, smooth_step

    p = preset("new")
    jstep = jax.jit(smooth_step, static_argnames=("dt", "substeps", "s"))
    s = SmoothSettings(eps_omega=0.05, eps_theta=2e-3, stop_stiffness=0.0)
    P = prior_vector(p)[None, :]
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = np.array([rng.uniform(0.02, 1.3), rng.uniform(-5, 5)])
        u = rng.uniform(-60, 60)
        ref = np.asarray(jstep(p, x, u, dt=0.002, substeps=10, s=s))
        got = step_batch(x[None, :], P, u, 0.002, 10, (p.theta_lh_minus, p.theta_lh_plus), 0.05, 2e-3)[0]
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12)


def _stick_vs_plant(substeps):
    from mpc_throttle.model.plant_py import step_py

    p = preset("new")
    P = prior_vector(p)[None, :]
    rng = np.random.default_rng(5)
    u_seq = np.repeat(rng.uniform(-25, 30, 20), 100)  # 0.2 s holds: the plate settles and sticks
    th_e, om_e = p.theta_lh, 0.0
    x = np.array([[p.theta_lh, 0.0]])
    err, stuck_both = [], 0
    for k, u in enumerate(u_seq):
        th_e, om_e = step_py(p, th_e, om_e, float(u))
        x = step_batch_stick(x, P, float(u), 0.002, substeps, (p.theta_lh_minus, p.theta_lh_plus), 1e-4,
                             (p.theta_min, p.theta_max))
        err.append(abs(x[0, 0] - th_e))
        if k % 100 == 99:
            stuck_both += (om_e == 0.0) and (x[0, 1] == 0.0)
    return math.degrees(max(err)), stuck_both


def test_stick_model_converges_to_the_exact_plant_through_stick_slip():
    """The time-stepping friction model tends to the Karnopp plant (steps, reversals, stops, sticking)."""
    e4, stuck4 = _stick_vs_plant(4)
    e16, stuck16 = _stick_vs_plant(16)
    # Within 0.01° of the Karnopp plant at 4 substeps already: the predictor loses the friction
    # impulse as the corrector does, so sliding is second order and what is left is at the level
    # of the plant's own discretisation (its restart is up to one of its substeps late).  Before
    # that fix the error was first order (≈ 0.5° at 4 substeps, 0.15° at 16).
    assert e4 < 0.01 and e16 < 0.01
    assert e16 <= e4
    assert stuck4 >= 15 and stuck16 >= 15  # at the end of most holds both plates are exactly at rest
