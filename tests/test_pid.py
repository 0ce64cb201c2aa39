"""PID, its compensation (spec eq. 6, 11), tuning, anti-windup, bumpless transfer and rate limiting."""

import dataclasses
import math

import numpy as np
import pytest

from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.adapt import AdaptError, RateLimited
from mpc_throttle.control.compensation import (
    PY,
    Compensation,
    CompensationError,
    FrictionCompensation,
    compensation,
    feedforward,
    friction_compensation,
)
from mpc_throttle.control.mrac import MRAC
from mpc_throttle.control.pid import PID, PIDError
from mpc_throttle.control.str_ import STR
from mpc_throttle.control.tuning import PoleSpec, TuningError, bandwidth, pid_pole_placement
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset

NEW = preset("new")
AGED = preset("aged_350k")
DEG = math.pi / 180


# ------------------------------------------------------------------ compensation
def test_friction_compensation_follows_eq11_breakpoints():
    fc = FrictionCompensation(k_if=1.1, theta_d=0.05 * DEG, theta_r=0.2 * DEG)
    full = 1.1 * NEW.T_c / NEW.K
    assert friction_compensation(NEW, 0.04 * DEG, fc) == 0.0
    assert friction_compensation(NEW, 0.15 * DEG, fc) == pytest.approx(0.5 * full, rel=1e-12)
    assert friction_compensation(NEW, -0.15 * DEG, fc) == pytest.approx(-0.5 * full, rel=1e-12)
    assert friction_compensation(NEW, 3 * DEG, fc) == pytest.approx(full, rel=1e-12)
    # continuous at both corners
    for corner in (0.05 * DEG, 0.25 * DEG):
        lo = friction_compensation(NEW, corner - 1e-9, fc)
        hi = friction_compensation(NEW, corner + 1e-9, fc)
        assert abs(hi - lo) < 1e-4
    e = np.linspace(-0.01, 0.01, 101)
    assert np.allclose(friction_compensation(NEW, jnp.asarray(e), fc, jnp),
                       [friction_compensation(NEW, float(x), fc) for x in e], atol=1e-12)


def test_spring_feedforward_is_the_static_holding_duty():
    # At the limp-home edges T_s = +m_lh+ and −m_lh- (spec eq. 6).
    assert feedforward(NEW, NEW.theta_lh_plus) == pytest.approx(NEW.m_lh_plus / NEW.K, rel=1e-12)
    assert feedforward(NEW, NEW.theta_lh_minus) == pytest.approx(-NEW.m_lh_minus / NEW.K, rel=1e-12)
    # Holding duty: the exact plant does not move when driven with the feed-forward at 40°.
    th = 40 * DEG
    th1, om1 = step_py(NEW, th, 0.0, feedforward(NEW, th))
    assert th1 == th and om1 == 0.0
    c = Compensation(spring_at="reference")
    assert compensation(NEW, 0.5, 0.4, c) == pytest.approx(
        feedforward(NEW, 0.5) + friction_compensation(NEW, 0.1, c.friction))


def test_compensation_rejects_degrees_and_bad_choices():
    with pytest.raises(CompensationError, match="radians"):
        FrictionCompensation(theta_d=2.0, theta_r=5.0)
    with pytest.raises(CompensationError, match="spring_at"):
        Compensation(spring_at="plate")
    with pytest.raises(PIDError, match="anti_windup"):
        PID(anti_windup="sometimes")
    with pytest.raises(PIDError, match="0.002"):
        PID(dt=2.0)
    with pytest.raises(TuningError):
        PoleSpec(zeta=-1.0)


# ------------------------------------------------------------------ tuning
@pytest.mark.parametrize("k_r", [0.0, NEW.k_lh])
def test_pole_placement_places_the_closed_loop_poles(k_r):
    w0 = bandwidth(NEW, 0.002)
    spec = PoleSpec(zeta=0.8, alpha=1.5)
    kp, ki, kd = pid_pole_placement(NEW, w0, spec, k_r)
    # J s³ + (K_fv + K K_D) s² + (k_r + K K_P) s + K K_I, compared with numpy's roots
    char = [NEW.J, NEW.K_fv + NEW.K * kd, k_r + NEW.K * kp, NEW.K * ki]
    want = np.concatenate([[-spec.alpha * w0], np.roots([1, 2 * spec.zeta * w0, w0 * w0])])
    got = np.roots(char)
    assert np.allclose(np.sort_complex(got), np.sort_complex(want), rtol=1e-8)
    assert w0 == pytest.approx(min(3 * NEW.K_fv / NEW.J, 0.2 / 0.002))


def test_schedule_differs_by_region_when_the_spring_stays_in_the_loop():
    law = PID(comp=Compensation(spring_at="reference"))
    below, inside, above = law.gains(NEW)
    assert inside[0] < above[0] and below[0] < above[0]
    assert (NEW.K * (above[0] - inside[0])) == pytest.approx(NEW.k_lh - NEW.k_plus, rel=1e-9)


# ------------------------------------------------------------------ one law, two forms
def _random_trace(n, seed):
    rng = np.random.default_rng(seed)
    r = np.repeat(rng.uniform(2, 80, n // 50 + 1), 50)[:n] * DEG
    y = np.clip(r + rng.normal(0, 1.5, n) * DEG, 0, 85 * DEG)
    return r, y


@pytest.mark.parametrize("law", [PID(), PID(anti_windup="clamp", comp=Compensation(spring_at="reference"))])
def test_jax_and_python_forms_agree_step_by_step(law):
    r, y = _random_trace(3000, seed=4)
    step = jax.jit(law.step)
    s_j = law.init(NEW, y[0], r[0])
    s_p = law.init_py(NEW, float(y[0]), float(r[0]))
    u_j, u_p = [], []
    for k in range(len(r)):
        if k == 1500:  # new parameters half way
            s_j = jax.jit(law.set_params)(s_j, AGED)
            s_p = law.set_params_py(s_p, AGED)
        s_j, uj = step(s_j, r[k], y[k])
        s_p, up = law.step_py(s_p, float(r[k]), float(y[k]))
        u_j.append(float(uj))
        u_p.append(up)
    assert isinstance(u_p[-1], float)
    assert np.max(np.abs(np.array(u_j) - np.array(u_p))) < 1e-8
    assert np.std(u_p) > 10.0  # the trace exercises the law (saturation, regions)


def test_law_runs_under_scan_and_vmap():
    law = PID()
    y0 = jnp.array([5.0, 10.0, 40.0]) * DEG

    def run(y0):
        s = law.init(NEW, y0, y0)
        return jax.lax.scan(lambda s, r: law.step(s, r, y0), s, jnp.full(20, y0 + 0.5 * DEG))[1]

    u = jax.jit(jax.vmap(run))(y0)
    assert u.shape == (3, 20) and bool(jnp.all(jnp.isfinite(u)))
    for i in range(3):
        s = law.init_py(NEW, float(y0[i]), float(y0[i]))
        for k in range(20):
            s, up = law.step_py(s, float(y0[i]) + 0.5 * DEG, float(y0[i]))
            assert abs(up - float(u[i, k])) < 1e-9


# ------------------------------------------------------------------ anti-windup and bumpless transfer
def _stuck_then_released(law, p, theta, err, t_stuck=1.0, t_after=0.6):
    """Plate blocked at theta for t_stuck [s] with the reference err above it, then released."""
    s = law.init_py(p, theta, theta)
    r = theta + err
    for _ in range(int(t_stuck / law.dt)):
        s, u = law.step_py(s, r, theta)
    th, om, peak = theta, 0.0, theta
    for _ in range(int(t_after / law.dt)):
        s, u = law.step_py(s, r, th)
        th, om = step_py(p, th, om, u)
        peak = max(peak, th)
    return (peak - r) / DEG, (th - r) / DEG


def test_anti_windup_keeps_overshoot_small_after_a_long_stuck_phase():
    over = {aw: _stuck_then_released(PID(anti_windup=aw), NEW, 30 * DEG, 0.5 * DEG)
            for aw in ("backcalc", "clamp", "none")}
    for aw in ("backcalc", "clamp", "none"):  # "none" still has the derived integral cap (§5.4)
        assert over[aw][0] < 0.5, over
        assert abs(over[aw][1]) < 0.1, over
    # Without any anti-windup (cap at 100 %) the integrator fills up and the overshoot is much larger.
    wound = _stuck_then_released(PID(anti_windup="none", integral_cap=100.0), NEW, 30 * DEG, 0.5 * DEG)
    assert wound[0] > 1.5 * max(over["backcalc"][0], over["clamp"][0]), (wound, over)


def test_bumpless_gain_change_keeps_u_of_the_old_gains():
    law = PID()
    s = law.init_py(NEW, 30 * DEG, 30 * DEG)
    for k in range(50):
        s, u = law.step_py(s, 30.3 * DEG, 30 * DEG + 0.001 * k * DEG)
    old_gains = s.gains
    s_same, u_same = law.step_py(s, 30.3 * DEG, 30.06 * DEG)
    other = PID(poles=PoleSpec(zeta=1.6, alpha=0.7)).gains(NEW)
    s_changed, u_changed = law.step_py(s._replace(gains=other), 30.3 * DEG, 30.06 * DEG)
    assert other != old_gains
    assert abs(u_changed - u_same) < 1e-9  # eq. 12–13: the switch itself does not move u
    assert abs(s_changed.kp - s_same.kp) > 1.0  # and the new gains are in use


@pytest.mark.parametrize("make", [PID, STR, MRAC], ids=["PID", "STR", "MRAC"])
def test_new_parameters_are_taken_without_a_bump(make):
    """Holding 20° at rest, the aged parameters arrive: |Δu| at the change ≤ 0.5 %."""
    for law in (make(), RateLimited(make())):
        s = law.init_py(NEW, 20 * DEG, 20 * DEG)
        th, om, us = 20 * DEG, 0.0, []
        for k in range(400):
            if k == 200:
                s = law.set_params_py(s, AGED)
            s, u = law.step_py(s, 20 * DEG, th)
            th, om = step_py(NEW, th, om, u)
            us.append(u)
        assert abs(us[200] - us[199]) <= 0.5, law.name
        assert max(abs(np.diff(us))) <= 0.5, law.name


def test_rate_limiter_ramps_parameters_at_the_stated_rate():
    law = RateLimited(PID(), rate=0.5)
    s = law.set_params_py(law.init_py(NEW, 20 * DEG, 20 * DEG), AGED)
    s, _ = law.step_py(s, 20 * DEG, 20 * DEG)
    lim = 0.5 * 0.002 * max(NEW.T_c, AGED.T_c)
    assert s.current.T_c - NEW.T_c == pytest.approx(lim, rel=1e-12)
    for _ in range(2000):  # 4 s: every parameter reaches its target
        s, _ = law.step_py(s, 20 * DEG, 20 * DEG)
    assert s.current == AGED
    with pytest.raises(AdaptError):
        RateLimited(PID(), rate=0.0)


def test_rate_limited_law_runs_jitted_and_agrees_with_its_python_form():
    law = RateLimited(PID(), rate=0.2)
    r, y = _random_trace(400, seed=8)
    sj = law.init(NEW, y[0], r[0])
    sp = law.init_py(NEW, float(y[0]), float(r[0]))
    step, setp = jax.jit(law.step), jax.jit(law.set_params)
    for k in range(len(r)):
        if k == 100:
            sj, sp = setp(sj, AGED), law.set_params_py(sp, AGED)
        sj, uj = step(sj, r[k], y[k])
        sp, up = law.step_py(sp, float(r[k]), float(y[k]))
        assert abs(float(uj) - up) < 1e-8
    assert float(sj.current.T_c) == pytest.approx(sp.current.T_c, rel=1e-12)
    assert NEW.T_c < sp.current.T_c < AGED.T_c  # still on its way after 0.6 s at 0.2 /s


def test_py_namespace_matches_jax_numpy():
    for f, args in (("clip", (3.0, -1.0, 2.0)), ("sign", (-0.0,)), ("sign", (-2.0,)), ("abs", (-2.5,)),
                    ("minimum", (1.0, 2.0)), ("maximum", (1.0, 2.0)), ("sqrt", (2.0,))):
        assert getattr(PY, f)(*args) == float(getattr(jnp, f)(*args))


def test_frozen_settings():
    with pytest.raises(dataclasses.FrozenInstanceError):
        PID().dt = 0.001  # type: ignore[misc]


def test_the_preview_of_the_next_reference_move_tracks_a_shaped_ramp_closer():
    """With target= the PID feeds the shaped reference's next move forward (K_D·ṙ, K_fv/K·ṙ);
    the Pi form and the JAX form agree, and a 400 °/s ramp is followed closer than without."""
    from mpc_throttle._jax import jnp
    from mpc_throttle.model.plant_py import step_py as plant_step

    p = preset("new")
    law = PID()
    step = law.ref_rate * law.dt
    errs = {}
    for preview in (False, True):
        y, om = math.radians(10.0), 0.0
        st, st_j = law.init_py(p, y, y), law.init(p, y, y)
        r, e = y, []
        for k in range(200):
            alpha = math.radians(10.0 if k < 5 else 60.0)
            r = r + min(max(alpha - r, -step), step)
            tgt = alpha if preview else None
            st, u = law.step_py(st, r, y, tgt)
            st_j, u_j = law.step(st_j, jnp.asarray(r), jnp.asarray(y), target=None if tgt is None else jnp.asarray(tgt))
            assert abs(float(u_j) - u) < 1e-9
            e.append(r - y)
            y, om = plant_step(p, y, om, u)
        errs[preview] = float(np.sqrt(np.mean(np.square(e))))
    assert errs[True] < 0.7 * errs[False], errs
