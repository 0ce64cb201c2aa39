"""The smooth JAX model: converges to the exact plant, differentiable, linearisation and ZOH."""

import math

import numpy as np
import pytest
from scipy.signal import cont2discrete

from mpc_throttle._jax import jax, jnp
from mpc_throttle.model import preset, spring_torque
from mpc_throttle.model.plant import simulate_jit
from mpc_throttle.model.smooth import SmoothSettings, linearise, smooth_simulate, smooth_spring_torque

NEW = preset("new")


def test_smooth_spring_tends_to_eq6():
    th = np.sort(np.r_[np.linspace(NEW.theta_min, NEW.theta_max, 2001), NEW.theta_lh_minus, NEW.theta_lh_plus])
    exact = spring_torque(NEW, th)
    errs = [float(jnp.max(jnp.abs(smooth_spring_torque(NEW, th, e) - exact))) for e in (1e-2, 1e-3, 1e-4)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-3
    # the softplus blend's largest error is at a kink: Δslope·ε·log 2
    kink = max(abs(NEW.k_lh - NEW.k_minus), abs(NEW.k_plus - NEW.k_lh))
    assert errs[1] == pytest.approx(kink * 1e-3 * math.log(2), rel=0.05)


def test_smooth_model_converges_to_exact_plant_as_eps_goes_to_zero():
    """A decreasing error sequence as ε_ω, ε_θ → 0 on a trajectory with sticking and limp-home crossings."""
    t = np.arange(600) * 0.002
    u = 18.0 * np.sin(2 * np.pi * 1.5 * t) + 6.0
    x0 = (NEW.theta_lh, 0.0)
    exact = np.asarray(simulate_jit(NEW, x0, u, substeps=100).theta)
    errs = []
    for eps in (0.3, 0.1, 0.03, 0.01):
        s = SmoothSettings(eps_omega=eps, eps_theta=eps * 0.02)
        sm = np.asarray(jax.jit(lambda uu, s=s: smooth_simulate(NEW, jnp.array(x0), uu, substeps=100, s=s))(u))
        errs.append(float(np.sqrt(np.mean((sm[:, 0] - exact) ** 2))))
    assert all(a > b for a, b in zip(errs, errs[1:])), errs
    assert math.degrees(errs[-1]) < 0.1, errs


def test_gradient_through_simulation_matches_finite_differences():
    u = jnp.asarray(20.0 * np.sin(np.linspace(0, 6, 150)) + 10.0)
    x0 = jnp.array([NEW.theta_lh, 0.0])

    def cost(theta):
        p = jax.tree.unflatten(jax.tree.structure(NEW), theta)
        xs = smooth_simulate(p, x0, u)
        return jnp.sum(xs[:, 0] ** 2)

    leaves = [jnp.asarray(v) for v in jax.tree.leaves(NEW)]
    g = jax.grad(cost)(leaves)
    names = ["J", "K", "K_fv", "T_c"]
    for i, name in enumerate(names):
        h = 1e-6 * float(leaves[i])
        up = [lv if j != i else lv + h for j, lv in enumerate(leaves)]
        dn = [lv if j != i else lv - h for j, lv in enumerate(leaves)]
        fd = (float(cost(up)) - float(cost(dn))) / (2 * h)
        assert float(g[i]) == pytest.approx(fd, rel=1e-4), name


def test_linearisation_of_compensated_plant_is_analytic():
    th0 = math.radians(40.0)
    A, B, Phi, Gamma = linearise(NEW, th0, dt=0.002, s=SmoothSettings(eps_theta=1e-5))
    A_ref = np.array([[0, 1], [-NEW.k_plus / NEW.J, -NEW.K_fv / NEW.J]])
    B_ref = np.array([[0], [NEW.K / NEW.J]])
    np.testing.assert_allclose(np.asarray(A), A_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(B), B_ref, rtol=1e-12)
    Ad, Bd, *_ = cont2discrete((A_ref, B_ref, np.eye(2), np.zeros((2, 1))), 0.002, method="zoh")
    np.testing.assert_allclose(np.asarray(Phi), Ad, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(Gamma), Bd, rtol=1e-10, atol=1e-14)
    # inside limp-home the spring slope is the steep one
    A_lh, *_ = linearise(NEW, NEW.theta_lh, s=SmoothSettings(eps_theta=1e-5))
    assert float(A_lh[1, 0]) == pytest.approx(-NEW.k_lh / NEW.J, rel=1e-6)


def test_linearisation_with_friction_includes_smoothed_coulomb_slope():
    s = SmoothSettings(eps_omega=0.05)
    A, *_ = linearise(NEW, math.radians(40.0), s=s, friction=True)
    assert float(A[1, 1]) == pytest.approx(-(NEW.K_fv + NEW.T_c / 0.05) / NEW.J, rel=1e-9)
