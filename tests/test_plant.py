"""The exact plant against references: an ODE solver, the analytic static band, stiction physics."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mpc_throttle._jax import jax, jnp
from mpc_throttle.model import preset, spring_torque
from mpc_throttle.model.plant import PlantState, simulate_jit, step
from mpc_throttle.model.plant_py import PlantPy, step_py
from mpc_throttle.model.spring import inverse_spring

NEW = preset("new")


def _rhs_frictionless(p):
    def f(t, x, u):
        th, om = x
        return [om, (p.K * u - float(spring_torque(p, th)) - p.K_fv * om) / p.J]

    return f


@pytest.mark.parametrize("theta0_deg,u", [(40.0, 24.0), (10.0, 5.0), (4.0, -5.0)])
def test_frictionless_free_motion_matches_solve_ivp(theta0_deg, u):
    """T_c = 0: the plant is a smooth ODE (with spring kinks); RK4 substeps agree with LSODA/DOP853."""
    p = NEW.replace(T_c=0.0)
    x0 = (math.radians(theta0_deg), 3.0)
    n, dt = 100, 0.002  # 0.2 s of motion
    xs = simulate_jit(p, x0, np.full(n, u), dt=dt, substeps=200)
    t_eval = dt * np.arange(1, n + 1)
    ref = solve_ivp(_rhs_frictionless(p), (0, t_eval[-1]), x0, method="DOP853", args=(u,),
                    t_eval=t_eval, rtol=1e-12, atol=1e-13)
    assert ref.success
    th = np.asarray(xs.theta)
    # Stay inside the travel so the end stops play no part in this comparison.
    assert np.all((th > p.theta_min) & (th < p.theta_max))
    np.testing.assert_allclose(th, ref.y[0], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(np.asarray(xs.omega), ref.y[1], rtol=1e-6, atol=1e-6)


def test_plant_spring_is_eq6():
    """The plant's ramp form of the spring is the piecewise definition of spec eq. 6."""
    from mpc_throttle.model.plant import pack, packed_view, spring_packed

    for p in (NEW, preset("aged_350k")):
        th = np.linspace(p.theta_min - 0.1, p.theta_max + 0.1, 5001)
        got = np.asarray(spring_packed(packed_view(pack(p)), jnp.asarray(th)))
        np.testing.assert_allclose(got, spring_torque(p, th), rtol=0, atol=1e-13)


def test_stiction_holds_below_breakaway_and_breaks_above():
    """Eq. 7: at rest the plate holds while |K·u − T_s| ≤ T_c and breaks away when it exceeds T_c."""
    for p in (NEW, preset("aged_350k")):
        th0 = math.radians(40.0)
        u_eq = float(spring_torque(p, th0)) / p.K
        band = p.T_c / p.K
        for frac in (-0.98, -0.5, 0.0, 0.5, 0.98):
            xs = simulate_jit(p, (th0, 0.0), np.full(50, u_eq + frac * band))
            assert float(xs.theta[-1]) == th0 and float(xs.omega[-1]) == 0.0
        up = simulate_jit(p, (th0, 0.0), np.full(50, u_eq + 1.05 * band))
        down = simulate_jit(p, (th0, 0.0), np.full(50, u_eq - 1.05 * band))
        assert float(up.theta[-1]) > th0 + 1e-4
        assert float(down.theta[-1]) < th0 - 1e-4


def test_breakaway_acceleration_is_net_torque_over_inertia():
    """Just after breakaway the acceleration is (K·u − T_s − T_c)/J (Newton, friction opposing motion)."""
    p = NEW
    th0 = math.radians(30.0)
    u = float(spring_torque(p, th0) + 2.0 * p.T_c) / p.K
    h = 1e-6
    x = step(p, PlantState(th0, 0.0), u, dt=h, substeps=1)
    a_expected = (p.K * u - float(spring_torque(p, th0)) - p.T_c) / p.J
    assert float(x.omega) / h == pytest.approx(a_expected, rel=1e-3)


def test_slow_staircase_settles_on_analytic_hysteresis_band():
    """Spec Fig. 4/11: rising, the plate settles where K·u = T_s(θ) + T_c; falling, T_s(θ) − T_c."""
    for p in (NEW, preset("aged_350k")):
        levels_up = np.linspace(-5.0, 24.0, 30)
        levels = np.concatenate([levels_up, levels_up[::-1]])
        hold = 6000  # 12 s per level: ≫ the spring–damper time constant K_fv/k ≈ 1.2 s
        u = np.repeat(levels, hold)
        xs = simulate_jit(p, (p.theta_min, 0.0), u)
        settled = np.asarray(xs.theta).reshape(len(levels), hold)[:, -1]
        checked = 0
        for i, (ui, th) in enumerate(zip(levels, settled)):
            if not (p.theta_min + 1e-3 < th < p.theta_max - 1e-3):
                continue
            moved = i > 0 and abs(th - settled[i - 1]) > 1e-6
            if not moved:
                continue  # inside the band: the plate did not move at this level
            went_up = th > settled[i - 1]
            target = inverse_spring(p, p.K * ui - p.T_c) if went_up else inverse_spring(p, p.K * ui + p.T_c)
            assert abs(math.degrees(th - target)) < 0.1, (i, ui, math.degrees(th), math.degrees(target))
            checked += 1
        assert checked >= 15


def test_end_stops_hold_and_release():
    p = NEW
    xs = simulate_jit(p, (math.radians(80.0), 0.0), np.full(200, 100.0))
    th = np.asarray(xs.theta)
    assert th.max() <= p.theta_max and th[-1] == p.theta_max and float(xs.omega[-1]) == 0.0
    xs = simulate_jit(p, (math.radians(5.0), 0.0), np.full(200, -100.0))
    assert float(xs.theta[-1]) == p.theta_min and float(xs.omega[-1]) == 0.0
    # Released at the open stop with no drive, the spring closes the plate again towards limp-home.
    back = simulate_jit(p, (p.theta_max, 0.0), np.zeros(1500))
    assert float(back.theta[-1]) < math.radians(30.0)


def test_unpowered_plate_returns_to_limp_home_region():
    """Coasting (u = 0) is the safe state: the springs bring the plate into the limp-home region."""
    for p in (NEW, preset("aged_350k"), preset("hot"), preset("cold")):
        for th0 in (p.theta_min, math.radians(60.0)):
            xs = simulate_jit(p, (th0, 0.0), np.zeros(3000))
            assert p.theta_lh_minus - 1e-9 <= float(xs.theta[-1]) <= p.theta_lh_plus + 1e-9


def test_input_saturates_at_100_percent():
    a = simulate_jit(NEW, (0.3, 0.0), np.full(20, 100.0))
    b = simulate_jit(NEW, (0.3, 0.0), np.full(20, 250.0))
    np.testing.assert_array_equal(np.asarray(a.theta), np.asarray(b.theta))


def test_vmap_over_64_parameter_sets_equals_python_loop():
    rng = np.random.default_rng(7)
    scale = rng.uniform(0.7, 1.4, size=(64, 4))
    singles = [NEW.replace(T_c=NEW.T_c * a, K_fv=NEW.K_fv * b, k_plus=NEW.k_plus * c, J=NEW.J * d)
               for a, b, c, d in scale]
    batch = type(NEW).stack(singles)
    assert batch.batch_shape == (64,)
    u = 30.0 * np.sin(np.linspace(0, 12, 400)) + 15.0
    run = jax.jit(jax.vmap(lambda p: simulate_jit(p, (0.2, 0.0), u).theta))
    got = np.asarray(run(batch))
    for i, pi in enumerate(batch.unstack()):
        assert pi == singles[i]
        ref = np.asarray(simulate_jit(pi, (0.2, 0.0), u).theta)
        np.testing.assert_allclose(got[i], ref, rtol=0, atol=1e-12)


def test_python_plant_agrees_with_jax_plant():
    """The Pi's simulated hardware steps the same plant in plain Python."""
    rng = np.random.default_rng(3)
    for p in (NEW, preset("aged_350k")):
        u = np.clip(np.cumsum(rng.normal(0, 6.0, 1500)), -100, 100)
        xs = simulate_jit(p, (p.theta_lh, 0.0), u)
        th, om = p.theta_lh, 0.0
        ths = []
        for uk in u:
            th, om = step_py(p, th, om, float(uk))
            ths.append(th)
        np.testing.assert_allclose(np.array(ths), np.asarray(xs.theta), rtol=0, atol=1e-9)
    plant = PlantPy(NEW, substep=2e-4)
    for uk in u[:100]:
        plant.advance(0.002, float(uk))
    np.testing.assert_allclose(plant.theta, np.asarray(simulate_jit(NEW, (NEW.theta_lh, 0.0), u[:100]).theta)[-1],
                               atol=1e-9)


def test_gradient_through_exact_plant_matches_finite_difference_while_sliding():
    """JAX differentiates through the exact plant (piecewise smooth) away from stick/stop events."""
    def final_angle(scale):
        return simulate_jit(NEW, (0.5, 2.0), jnp.full(5, 40.0) * scale).theta[-1]

    g = float(jax.grad(final_angle)(1.0))
    fd = (float(final_angle(1.0 + 1e-6)) - float(final_angle(1.0 - 1e-6))) / 2e-6
    assert g > 0 and g == pytest.approx(fd, rel=1e-5)
