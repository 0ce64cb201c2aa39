"""The α_ref trend predictor (mpc_throttle.control.setpoint): its JAX and plain-float forms agree
sample for sample, it is exact on the staircase it models, it is the held-target preview without
a trend, and the laws that take it (PID, the tuner's MPC) are the laws without it when it
predicts no trend."""

import math

import numpy as np
import pytest

from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.compensation import PY
from mpc_throttle.control.mpc import MPCSettings
from mpc_throttle.control.mpc.preview import preview_reference
from mpc_throttle.control.pid import PID, PIDError
from mpc_throttle.control.setpoint import (
    TrendSettings,
    ecu_periods,
    shape_step_py,
    trend_init,
    trend_preview,
    trend_step,
)
from mpc_throttle.model.fleet import sample_fleet
from mpc_throttle.model.plant_py import step_py

DT = 0.002
STEP = math.radians(400.0) * DT  # the setpoint limit per period [rad]
LO, HI = math.radians(0.0), math.radians(88.0)


def _staircase(seed: int, n: int, periods: int = 5) -> np.ndarray:
    """A seeded ECU staircase [rad]: α updated every ``periods`` samples at a random phase, by
    random increments (some zero, some jumps), inside the travel."""
    rng = np.random.default_rng(seed)
    phase = int(rng.integers(periods))
    a, out = math.radians(rng.uniform(10, 70)), []
    for k in range(n):
        if (k - phase) % periods == 0:
            kind = rng.random()
            a += 0.0 if kind < 0.2 else math.radians(rng.normal(0, 3.0 if kind > 0.9 else 0.3))
            a = min(max(a, math.radians(5.0)), math.radians(80.0))
        out.append(a)
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 3, 11])
def test_jax_and_float_forms_agree_sample_for_sample(seed):
    """trend_step and trend_preview in jax.numpy (jitted, under a scan) and on plain floats give
    the same state and predicted reference at every sample of a random staircase."""
    rng = np.random.default_rng(seed)
    s = TrendSettings(gain=float(rng.uniform(0.3, 1.0)), damping=float(rng.uniform(0.0, 1.0)),
                      max_increment=math.radians(float(rng.uniform(0.5, 4.0))), confirm=bool(seed % 2))
    a = _staircase(seed, 400)
    n_ahead = 12

    def body(c, x):
        st, r = c
        r1 = r + jnp.clip(x - r, -STEP, STEP)
        st1 = trend_step(st, x, s, STEP, jnp)
        return (st1, r1), (st1.rate, st1.count, jnp.stack(trend_preview(st1, r1, n_ahead, s, STEP, LO, HI, jnp)))

    run = jax.jit(lambda a: jax.lax.scan(body, (trend_init(a[0], jnp), a[0]), a)[1])
    rate_j, count_j, prev_j = (np.asarray(v) for v in run(jnp.asarray(a)))
    st, r = trend_init(float(a[0]), PY), float(a[0])
    for k, x in enumerate(a):
        r = shape_step_py(r, float(x), STEP)
        st = trend_step(st, float(x), s, STEP, PY)
        assert isinstance(st.rate, float) and isinstance(st.count, float)
        assert st.count == count_j[k]
        np.testing.assert_allclose(st.rate, rate_j[k], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(trend_preview(st, r, n_ahead, s, STEP, LO, HI, PY), prev_j[k], rtol=1e-12,
                                   atol=1e-15)


@pytest.mark.parametrize("seed", [1, 5])
def test_exact_on_a_steady_staircase_and_the_held_preview_without_trend(seed):
    """On a staircase of equal increments (an α_ref ramp below the setpoint limit), once two
    ticks are seen, the predictor with g = 1, φ = 1 predicts the shaped reference of the true
    future exactly; with φ = 0 its preview is the held-target preview of the laws
    (mpc_throttle.control.mpc.preview.preview_reference) at every sample of any staircase."""
    rng = np.random.default_rng(seed)
    P = 5
    inc = math.radians(rng.uniform(0.2, 1.5)) * rng.choice([-1, 1])
    phase = int(rng.integers(P))
    n, n_ahead = 120, 15
    k = np.arange(n + n_ahead + 1)
    a = math.radians(40.0) + inc * np.floor((k - phase) / P + 1).clip(0)
    r_true = [float(a[0])]
    for x in a[1:]:
        r_true.append(shape_step_py(r_true[-1], float(x), STEP))
    lin, hold = TrendSettings(gain=1.0, damping=1.0), TrendSettings(gain=0.7, damping=0.0)
    st, st0 = trend_init(float(a[0]), PY), trend_init(float(a[0]), PY)
    for j in range(1, n):
        st, st0 = trend_step(st, float(a[j]), lin, STEP, PY), trend_step(st0, float(a[j]), hold, STEP, PY)
        if j >= phase + 2 * P:
            np.testing.assert_allclose(trend_preview(st, r_true[j], n_ahead, lin, STEP, LO, HI, PY),
                                       r_true[j + 1:j + 1 + n_ahead], rtol=0, atol=1e-12)
    b = _staircase(seed, 300)
    st0, r = trend_init(float(b[0]), PY), float(b[0])
    for x in b:
        r = shape_step_py(r, float(x), STEP)
        st0 = trend_step(st0, float(x), hold, STEP, PY)
        ahead = np.array(trend_preview(st0, r, n_ahead, hold, STEP, LO, HI, PY)) - r
        np.testing.assert_allclose(ahead, preview_reference(STEP, float(x) - r, n_ahead), rtol=0, atol=1e-15)


def test_ticks_rate_bound_and_travel():
    """A change marks a tick (phase re-synchronised); P periods without one are a zero-increment
    tick (v decays by 1 − g); |v| stays within the setpoint limit over one ECU period and α̂
    within the travel."""
    s = TrendSettings(gain=0.5, damping=1.0)
    st = trend_init(0.5, PY)
    st = trend_step(st, 0.5, s, STEP, PY)
    st = trend_step(st, 0.52, s, STEP, PY)  # a change two periods in: a tick
    assert st.count == 0.0 and st.rate == pytest.approx(0.01)
    for _ in range(5):
        st = trend_step(st, 0.52, s, STEP, PY)
    assert st.count == 0.0 and st.rate == pytest.approx(0.005)  # the silent tick
    st = trend_step(st, 0.52 + 1.0, s, STEP, PY)  # a 57° jump: the rate is bounded
    assert st.rate == pytest.approx(5 * STEP)
    ahead = trend_preview(st, 1.5, 40, s, STEP, LO, 1.55, PY)  # the trend runs into the travel's end
    assert max(ahead) <= 1.55 and ahead[-1] == pytest.approx(1.55) and ahead[0] > 1.5
    assert ecu_periods(0.002) == 5 and ecu_periods(0.004) == 2
    # confirm: an isolated step is not extrapolated, the second step of a run is (the smaller of the two)
    c = TrendSettings(gain=1.0, damping=1.0, confirm=True)
    st = trend_step(trend_init(0.5, PY), 0.53, c, STEP, PY)
    assert st.rate == 0.0 and trend_preview(st, 0.53, 12, c, STEP, LO, HI, PY) == [0.53] * 12
    for _ in range(5):  # the fifth period is a silent tick
        st = trend_step(st, 0.53, c, STEP, PY)
    st = trend_step(st, 0.55, c, STEP, PY)  # after a silent tick: isolated again
    assert st.rate == 0.0 and st.last == pytest.approx(0.02)
    for _ in range(4):
        st = trend_step(st, 0.55, c, STEP, PY)
    st = trend_step(st, 0.56, c, STEP, PY)  # the next tick continues the run
    assert st.rate == pytest.approx(0.01)  # minmod(0.01, 0.02)


@pytest.mark.parametrize("kw, words", [({"gain": 0.0}, "gain"), ({"damping": 1.5}, "damping"),
                                       ({"max_increment": -1.0}, "max_increment"), ({"ecu_periods": 0}, "ecu_periods"),
                                       ({"gain": math.nan}, "gain")])
def test_bad_settings_say_what(kw, words):
    with pytest.raises(ValueError, match=words):
        TrendSettings(**kw)
    with pytest.raises(PIDError, match="trend"):
        PID(trend=(0.5,))


def test_pid_with_trend_agrees_in_both_forms_and_is_the_plain_law_without_a_trend():
    """The PID with the trend: the jitted JAX step and the Pi's float step agree in a closed loop
    on a staircase; with φ = 0 and no leads it is the PID without the trend, step for step."""
    p = sample_fleet(2, 4).members[1]
    a = _staircase(7, 250)
    trend = PID(trend=TrendSettings(gain=0.8, damping=0.8), rate_lead=2.2e-3, ref_lead=0.5e-3)
    flat, plain = PID(trend=TrendSettings(damping=0.0)), PID()
    sj = jax.jit(lambda st, r, y, t: trend.step(st, r, y, target=t))
    r = float(a[0])
    th, om = r, 0.0
    s_py, s_j = trend.init_py(p, th, r), trend.init(p, jnp.asarray(th), jnp.asarray(r))
    s_f, s_p = flat.init_py(p, th, r), plain.init_py(p, th, r)
    for x in a:
        r = shape_step_py(r, float(x), STEP)
        s_py, u = trend.step_py(s_py, r, th, target=float(x))
        s_j, uj = sj(s_j, jnp.asarray(r), jnp.asarray(th), jnp.asarray(float(x)))
        np.testing.assert_allclose(float(uj), u, rtol=1e-9, atol=1e-9)
        s_f, uf = flat.step_py(s_f, r, th, target=float(x))
        s_p, up = plain.step_py(s_p, r, th, target=float(x))
        assert uf == pytest.approx(up, abs=1e-9)
        th, om = step_py(p, th, om, u)


@pytest.mark.parametrize("seed", [0, 4])
def test_preview_forces_of_a_flat_trend_are_the_mpc_preview_map(seed):
    """What the tuner's MPC feeds its QP with the trend predictor, π = Π·R̂ (the QP is affine in
    π), is at φ = 0 the preview forces of the MPC's own map (mpc_throttle.control.mpc.preview) at
    every sample of a staircase, and differs from them once the staircase has a trend."""
    from mpc_throttle.control.mpc.preview import preview_forces, preview_map, step_parameter
    from mpc_throttle.control.mpc.qp import build_qp

    p = sample_fleet(2, seed).members[seed % 2]
    ms = MPCSettings(dt=DT)
    form = build_qp(p, ms)
    Pi = np.asarray(form.preview)
    pm = preview_map(Pi, ms, PY)
    a = _staircase(seed, 300)
    flat, lin = TrendSettings(damping=0.0), TrendSettings(gain=1.0, damping=1.0)
    s0, s1, r = trend_init(float(a[0]), PY), trend_init(float(a[0]), PY), float(a[0])
    moved = 0
    for x in a:
        r = shape_step_py(r, float(x), STEP)
        s0, s1 = trend_step(s0, float(x), flat, STEP, PY), trend_step(s1, float(x), lin, STEP, PY)
        pi_flat = Pi @ (np.array(trend_preview(s0, r, Pi.shape[1], flat, STEP, LO, HI, PY)) - r)
        np.testing.assert_allclose(pi_flat, preview_forces(pm, float(x) - r, PY), rtol=1e-9, atol=1e-9)
        ahead = trend_preview(s1, r, Pi.shape[1], lin, STEP, LO, HI, PY)
        pi_lin = Pi @ (np.array(ahead) - r)
        moved += bool(np.max(np.abs(pi_lin - pi_flat)) > 1e-6)
        lo, hi = p.theta_min + ms.angle_margin, p.theta_max - ms.angle_margin
        if lo < min(r, float(x), *ahead) and max(r, float(x), *ahead) < hi:  # inside the soft limits: the same π
            xhat, n_b = (r - 0.001, 0.1, 0.5), len(ms.blocks)
            p_a = step_parameter(p, ms, pm, xhat, 3.0, r, float(x), PY, ahead=ahead)[0]
            p_h = step_parameter(p, ms, pm, xhat, 3.0, r, float(x), PY)[0]
            np.testing.assert_allclose(p_a[-n_b:], pi_lin, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(p_a[:-n_b], p_h[:-n_b], rtol=0, atol=0)
    assert moved > 100
