"""MRAC: the MIT rule against Åström & Wittenmark's first-order example, the reference model against
scipy, projection under zero excitation, and the JAX/Python forms against each other."""

import math

import numpy as np
import pytest
from scipy.signal import cont2discrete

from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.mrac import MRAC, MRACError, mit_update, model_step
from mpc_throttle.control.tuning import bandwidth
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset

NEW = preset("new")
AGED = preset("aged_350k")
DEG = math.pi / 180


def _first_order_example(rule: str, t_end: float = 600.0, h: float = 0.01):
    """A&W Adaptive Control 2nd ed., Example 5.2 (MIT) / 5.7 (Lyapunov): plant b/(s + a) with
    a = 1, b = 0.5, model bm/(s + am) with am = bm = 2, u = θ1·uc − θ2·y, γ = 1, uc a square wave
    of amplitude 1 and period 20 s.  Perfect following needs θ1 = bm/b = 4, θ2 = (am − a)/b = 2."""
    a, b, am, bm, gamma = 1.0, 0.5, 2.0, 2.0, 1.0
    y = ym = f1 = f2 = 0.0
    theta = (0.0, 0.0)
    history = []
    for k in range(int(t_end / h)):
        t = k * h
        uc = 1.0 if (t % 20.0) < 10.0 else -1.0
        u = theta[0] * uc - theta[1] * y
        e = y - ym
        grad = (f1, -f2) if rule == "mit" else (uc, -y)  # ∂e/∂θ (MIT: through am/(p + am))
        theta = mit_update(theta, e, grad, (gamma, gamma), h, normalised=False)
        f1 += h * am * (uc - f1)
        f2 += h * am * (y - f2)
        y += h * (-a * y + b * u)
        ym += h * (-am * ym + bm * uc)
        if k % int(100.0 / h) == 0:
            history.append(theta)
    return theta, history


@pytest.mark.parametrize("rule", ["mit", "lyapunov"])
def test_mit_rule_reproduces_the_first_order_textbook_example(rule):
    theta, history = _first_order_example(rule)
    assert theta[0] == pytest.approx(4.0, rel=0.02)
    assert theta[1] == pytest.approx(2.0, rel=0.02)
    # the gradient rule approaches the ideal values monotonically at this γ (A&W Figure 5.5)
    err = [abs(t[0] - 4.0) + abs(t[1] - 2.0) for t in history]
    assert all(e1 < e0 for e0, e1 in zip(err[1:], err[2:]))


def test_normalised_mit_step_is_bounded_by_gamma_h():
    th = mit_update((1.0, 1.0), 1e6, (1e6, -1e6), (0.5, 0.5), 0.01)
    assert all(abs(t - 1.0) <= 0.5 * 0.01 * 1e6 * 1e6 / (1 + 2e12) + 1e-12 for t in th)


def _model_matrices(p, gains):
    kp, ki, kd = gains
    A = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [p.K * ki / p.J, -p.K * kp / p.J, -(p.K_fv + p.K * kd) / p.J]])
    B = np.array([1.0, 0.0, p.K * kp / p.J])
    return A, B


@pytest.mark.parametrize("age", [0.0, 0.0012])
def test_reference_model_is_the_sampled_pid_loop_on_the_nominal_plant(age):
    """The reference model, one period at a time, against an independent build of the same loop:
    this package's PID (linear settings: no compensation, no PTOS, integrating everywhere, no
    anti-windup) closing scipy's ZOH image of J·θ'' + K_fv·θ' = K·u, read τ = ``age`` before
    each control instant (the plant run h − τ, read, then run τ: as the benchmark kernel does)."""
    from mpc_throttle.control.compensation import Compensation, FrictionCompensation
    from mpc_throttle.control.pid import PID

    law = MRAC()
    gains = law.nominal(NEW)
    h = 0.002
    A = np.array([[0.0, 1.0], [0.0, -NEW.K_fv / NEW.J]])
    B = np.array([[0.0], [NEW.K / NEW.J]])

    def zoh(t):
        return cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), t, method="zoh")[:2]

    Ad1, Bd1 = zoh(h - age)
    pid = PID(comp=Compensation(spring=False, friction=FrictionCompensation(enabled=False)), ptos=False,
              anti_windup="none", schedule=False, integrate_in_deadzone=True, integral_cap=100.0)
    rng = np.random.default_rng(3)
    refs = np.repeat(rng.uniform(-0.5, 0.5, 20), 25) * DEG + 30 * DEG
    ps = pid.init_py(NEW, 30 * DEG, 30 * DEG)
    ps = ps._replace(gains=(gains,) * 3, kp=gains[0], ki=gains[1], kd=gains[2])
    x = np.array([30 * DEG, 0.0])
    y = x[0]
    xm = (30 * DEG, 0.0, 0.0, 0.0, 30 * DEG, 30 * DEG)
    worst = 0.0
    for r in refs:
        ps, u = pid.step_py(ps, float(r), float(y))
        assert abs(u) < 100.0  # the loop stays linear (no saturation)
        x = Ad1 @ x + Bd1[:, 0] * u
        y = x[0]
        if age > 0.0:
            Ad2, Bd2 = zoh(age)
            x = Ad2 @ x + Bd2[:, 0] * u
        xm = model_step(NEW, gains, xm, float(r), h, pid.derivative_n, sample_age=age)
        worst = max(worst, abs(xm[5] - y), abs(xm[0] - x[0]), abs(xm[2] - ps.integ) * 1e-3)
    assert worst < 1e-12


def test_adaptation_stays_near_nominal_when_the_throttle_is_the_model():
    """No mismatch, no learning: 10 s of random steps on the throttle the law was built for leave
    every ratio within 5 % of 1 (before the sampled model, the stuck-plate gate and the seeded
    velocity, the MIT rule sent ρ_I to its bound of 1.5 within 1 s), while on the aged throttle
    the friction ratio rises toward the +25 % of T_c."""
    law = MRAC(sample_age=0.0)  # the plant below is read at the control instant
    rng = np.random.default_rng(0)
    levels = rng.uniform(15, 70, 40) * DEG
    rho = {}
    for name, plant in (("new", NEW), ("aged", AGED)):
        th, om = float(levels[0]), 0.0
        s = law.init_py(NEW, th, th)
        for k in range(5000):
            s, u = law.step_py(s, float(levels[k // 150]), th)
            th, om = step_py(plant, th, om, u)
        rho[name] = [float(v) for v in s.rho]
    assert max(abs(v - 1.0) for v in rho["new"]) < 0.05, rho["new"]
    assert rho["aged"][3] > rho["new"][3] + 0.01, rho


def _drift_on_own_throttle(law, p, seed, n=4000):
    """ρ after n periods of random setpoint-limited moves (400 °/s) on the throttle ``p`` the law
    is built for, read as the benchmark reads it: both potentiometers through the ADS1115 with
    seeded noise, 1.2 ms before each control instant."""
    from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S, shape_reference
    from mpc_throttle.model.sensors import measure_angle

    rng = np.random.default_rng(seed)
    raw = np.repeat(rng.uniform(15, 70, n // 200 + 1), 200)[:n] * DEG
    r = shape_reference(raw, DEFAULT_REF_RATE_DEG_S, 0.002)
    noise = rng.standard_normal((n, 2))
    th, om = float(r[0]), 0.0
    s, y = law.init_py(p, th, th), th
    for k in range(n):
        s, u = law.step_py(s, float(r[k]), y)
        th, om = step_py(p, th, om, u, 0.0008, 4)
        y = float(measure_angle(th, noise[k]))
        th, om = step_py(p, th, om, u, 0.0012, 6)
    return np.array(s.rho)


@pytest.mark.parametrize("seed", [0, 1])
def test_no_mismatch_no_learning_through_the_real_sensor_chain(seed):
    """Three seeded fleet throttles, each the law's own calibration, through the sensor chain of
    the benchmarks (noise, quantisation, conversion age): every ratio stays within 10 % of 1 over
    8 s of setpoint-limited moves.  The same law without the robust parts (the reading's age in
    the model, the gates and dead zone sized from the reading's noise, σ-modification; the
    integrator gate stays) drifts at least twice as far on some throttle."""
    from mpc_throttle.model.fleet import sample_fleet

    members = sample_fleet(3, seed).members
    robust = [np.max(np.abs(_drift_on_own_throttle(MRAC(), p, seed) - 1.0)) for p in members]
    plain = MRAC(sample_age=0.0, dy_min=math.radians(0.002), dead_zone=0.0, sigma=0.0, toward_only=False)
    naive = [np.max(np.abs(_drift_on_own_throttle(plain, p, seed) - 1.0)) for p in members]
    assert max(robust) < 0.1, (robust, naive)
    assert max(naive) > 2.0 * max(robust), (robust, naive)


def test_reference_model_is_the_nominal_pid_loop():
    """Its poles are the pole-placement target: a triple pole at −ω0."""
    law = MRAC()
    A, _ = _model_matrices(NEW, law.nominal(NEW))
    w0 = bandwidth(NEW, 0.002)
    assert w0 == pytest.approx(min(3 * NEW.K_fv / NEW.J, 0.2 / 0.002))
    assert np.allclose(np.sort(np.linalg.eigvals(A).real), [-w0] * 3, rtol=2e-3)
    assert np.allclose(np.linalg.eigvals(A).imag, 0.0, atol=w0 * 5e-3)


def test_projection_keeps_gains_in_the_set_for_ten_minutes_without_excitation():
    """Constant reference, measurement = reference + noise (no excitation, only noise, which drives
    the unprotected gradient rule): 10 min at 500 Hz, every adapted value stays in the box with
    the projection alone (the robust gates off); with the default gates (motion threshold and
    dead zone from the reading's noise, σ-modification) the same noise moves nothing."""
    n = 10 * 60 * 500
    key = jax.random.PRNGKey(7)
    r = 30 * DEG
    noise = 0.05 * DEG * jax.random.normal(key, (n,))

    def run(law):
        def body(s, w):
            s, u = law.step(s, r, r + w)
            return s, (jnp.stack(s.rho), u)

        s0 = law.init(NEW, r, r)
        _, (theta, u) = jax.jit(lambda s, w: jax.lax.scan(body, s, w))(s0, noise)
        return np.asarray(theta), np.asarray(u)

    law = MRAC(gamma=500.0, dy_min=0.0, dead_zone=0.0, sigma=0.0, toward_only=False)
    theta, u = run(law)
    lo, hi = law.bounds
    assert np.all(np.isfinite(theta)) and np.all(np.abs(u) <= 100.0)
    assert np.all(theta[:, :3] >= lo - 1e-12) and np.all(theta[:, :3] <= hi + 1e-12)
    flo, fhi = law.friction_bounds
    assert np.all(theta[:, 3] >= flo - 1e-12) and np.all(theta[:, 3] <= fhi + 1e-12)
    # the noise does push the gains, some of them onto the edge of the set
    assert np.max(np.ptp(theta, axis=0)) > 0.25 * (hi - lo)
    # 0.05° of noise is 17 times the default chain's: the defaults' gates are sized for that chain,
    # so here they let some through, but the leakage keeps ρ near 1
    theta, _ = run(MRAC(gamma=500.0))
    assert np.max(np.abs(theta[-n // 2:] - 1.0)) < 0.1 * (hi - lo), np.max(np.abs(theta - 1.0), axis=0)


def test_jax_and_python_forms_agree_on_a_closed_loop_trace():
    law = MRAC()
    rng = np.random.default_rng(11)
    refs = np.repeat(rng.uniform(3, 80, 30), 100) * DEG
    s = law.init_py(NEW, 10 * DEG, 10 * DEG)
    th, om, ys, us = 10 * DEG, 0.0, [], []
    for k, r in enumerate(refs):
        if k == 1500:
            s = law.set_params_py(s, AGED)
        ys.append(th)
        s, u = law.step_py(s, float(r), th)
        us.append(u)
        th, om = step_py(AGED, th, om, u)
    step = jax.jit(law.step)
    sj = law.init(NEW, 10 * DEG, 10 * DEG)
    uj = []
    for k, r in enumerate(refs):
        if k == 1500:
            sj = jax.jit(law.set_params)(sj, AGED)
        sj, u = step(sj, r, ys[k])
        uj.append(float(u))
    assert np.max(np.abs(np.array(uj) - np.array(us))) < 1e-7
    assert max(abs(v - 1.0) for v in s.rho) > 0.01  # the adaptation ran (and agreed) on this trace


def test_mrac_rejects_bad_settings():
    with pytest.raises(MRACError, match="bounds"):
        MRAC(bounds=(2.0, 3.0))
    with pytest.raises(MRACError, match="rule"):
        MRAC(rule="gradient")


def test_set_params_traces_with_partly_constant_parameters():
    """An estimator publishes parameters whose K is a Python constant and whose J, K_fv are traced:
    set_params must build the model maps with jax.numpy then (it used K alone to decide)."""
    law = MRAC()
    s = law.init(NEW, 20 * DEG, 20 * DEG)
    f = jax.jit(lambda st, j, kfv: law.set_params(st, AGED.replace(J=j, K_fv=kfv)))
    got = f(s, AGED.J, AGED.K_fv)
    want = law.set_params_py(law.init_py(NEW, 20 * DEG, 20 * DEG), AGED)
    assert np.allclose(np.asarray(got.mats[0]), np.asarray(want.mats[0]), rtol=1e-12, atol=1e-15)

