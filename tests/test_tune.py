"""The fleet tuner: its gradient through the smooth closed loop against central finite
differences, its parameter map, and the PID settings it writes."""

import math

import numpy as np
import pytest

from benchmarks.tune.cost import NORMED, CostSettings
from benchmarks.tune.smooth_loop import SmoothLoop
from benchmarks.tune.space import PIDSpace
from benchmarks.tune.tuner import build_batch, loss_and_grad
from mpc_throttle._jax import jnp
from mpc_throttle.control.pid import PID, PIDError
from mpc_throttle.model.fleet import sample_fleet
from mpc_throttle.model.presets import load_throttle

DT = 0.002


def _ramp_windows(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Two seeded windows of the shaped kind: ramps at the setpoint limit between random angles
    inside the travel, with the raw α_ref (the target) they head to."""
    rng = np.random.default_rng(seed)
    rs, ts = [], []
    for _ in range(2):
        a, b = np.radians(rng.uniform(20.0, 60.0, 2))
        k = np.arange(n)
        ramp = np.clip(a + np.sign(b - a) * np.radians(300.0) * DT * np.maximum(k - 20, 0), min(a, b), max(a, b))
        rs.append(ramp)
        ts.append(np.where(k < 20, a, b))
    return np.stack(rs), np.stack(ts)


_S = SmoothLoop(chunk=50)
_LEADS = PIDSpace(leads=True)  # the gains and the reference leads: every PID parameter the tuner has
_VG = loss_and_grad(_LEADS, _S, CostSettings())  # one compile for every seed (same shapes)


def _central_differences(vg, z, batch, norms, eps=1e-5):
    """The cost's central differences in each entry of z (step eps), the reference of the gradients."""
    fd = np.zeros_like(z)
    for i in range(z.size):
        zp, zm = z.copy(), z.copy()
        zp[i] += eps
        zm[i] -= eps
        cp, cm = (float(vg(jnp.asarray(zz), batch, norms)[0][0]) for zz in (zp, zm))
        fd[i] = (cp - cm) / (2 * eps)
    return fd


@pytest.mark.parametrize("seed", [3, 11])
def test_gradient_matches_central_differences(seed):
    s = _S
    fleet = sample_fleet(2, seed)
    r, tg = _ramp_windows(seed, 100)
    batch = build_batch(fleet.members, load_throttle("new"), r, tg, [100, 100], s,
                        step_moves=((20.0, 21.0),), step_after_s=0.1)
    space = _LEADS
    vg = _VG
    norms = {k: jnp.asarray(np.float64(1.0)) for k in NORMED}
    z = np.random.default_rng(seed).normal(0.0, 0.2, space.size)
    (_, _), g = vg(jnp.asarray(z), batch, norms)
    g = np.asarray(g)
    fd = _central_differences(vg, z, batch, norms)
    assert np.all(np.isfinite(g)) and np.linalg.norm(fd) > 0
    assert np.linalg.norm(g - fd) / np.linalg.norm(fd) <= 1e-3, (g, fd)


def test_map_is_the_hand_rule_at_zero_and_inverts():
    sp = PIDSpace()
    assert sp.size == 4 and sp.settings_json(sp.zero()) == {"gain_scale": [1.0, 1.0, 1.0], "derivative_n": 10.0}
    z = np.random.default_rng(5).normal(0.0, 0.5, sp.size)
    st = sp.settings_json(z)
    assert all(0.25 < v < 4.0 for v in st["gain_scale"]) and 4.0 < st["derivative_n"] < 25.0
    np.testing.assert_allclose(sp.from_settings(st), z, rtol=1e-9, atol=1e-12)
    sl = PIDSpace(leads=True)
    assert sl.size == 6 and sl.settings_json(sl.zero()) == {**sp.settings_json(sp.zero()), "ref_lead": 0.0,
                                                           "rate_lead": 0.0}
    z = np.random.default_rng(6).normal(0.0, 0.5, sl.size)
    st = sl.settings_json(z)
    assert all(0.0 < abs(st[k]) < 2 * DT for k in ("ref_lead", "rate_lead"))
    np.testing.assert_allclose(sl.from_settings(st), z, rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="leads"):
        sp.from_settings(st)  # a tuning with leads does not fit the space without them


def test_pid_gain_scale_scales_every_region_and_rejects_bad_factors():
    p = load_throttle("aged_350k")
    g0 = PID().gains(p)
    g1 = PID(gain_scale=(2.0, 0.5, 1.5)).gains(p)
    for a, b in zip(g0, g1):
        np.testing.assert_allclose(b, (2.0 * a[0], 0.5 * a[1], 1.5 * a[2]), rtol=1e-12)
    for bad in ((1.0, 0.0, 1.0), (1.0, math.nan, 1.0), (1.0, 1.0)):
        with pytest.raises(PIDError):
            PID(gain_scale=bad)


def _future(r: float, alpha: float, rate: float, periods: int) -> float:
    """The shaped reference ``periods`` control periods ahead, by the setpoint limit itself."""
    from mpc_throttle.control.setpoint import shape_step_py

    for _ in range(periods):
        r = shape_step_py(r, alpha, rate * DT)
    return r


@pytest.mark.parametrize("seed", [2, 9])
def test_reference_leads_act_as_the_shaped_reference_ahead(seed):
    """In the linear band (no PTOS, unsaturated), the proportional lead adds K_P·(r(t + τ_P) − r)
    and the rate lead (K_D + K_fv/K)·(ṙ(t + τ_D) − ṙ), the future taken from the setpoint limit's
    own recursion; a plate on its target (α = r) sees no lead, and the plain-float form agrees.
    (A setpoint limit of 20 °/s keeps the law out of saturation, where the terms add.)"""
    rng = np.random.default_rng(seed)
    p = sample_fleet(3, seed).members[rng.integers(3)]
    rate = math.radians(20.0)
    hand = PID(ptos=False, schedule=False, ref_rate=rate)
    kp, _, kd = hand.gains(p)[2]
    checked = 0
    for _ in range(20):
        y = math.radians(rng.uniform(25.0, 70.0))
        r = y + math.radians(rng.uniform(-0.1, 0.1))
        alpha = r + math.radians(rng.choice([-1.0, 1.0]) * rng.uniform(0.01, 0.2))
        m = int(rng.integers(1, 3))  # leads of 1 or 2 periods: within the map's ±2·dt
        st = hand.init_py(p, y, r)._replace(yd=rng.uniform(-0.05, 0.05), y_prev=y - rng.uniform(-1e-4, 1e-4))
        _, u0 = hand.step_py(st, r, y, target=alpha)
        _, u_p = PID(ptos=False, schedule=False, ref_rate=rate, ref_lead=m * DT).step_py(st, r, y, target=alpha)
        _, u_d = PID(ptos=False, schedule=False, ref_rate=rate, rate_lead=m * DT).step_py(st, r, y, target=alpha)
        if not all(abs(u) < 95.0 for u in (u0, u_p, u_d)):
            continue
        checked += 1
        np.testing.assert_allclose(u_p - u0, kp * (_future(r, alpha, rate, m) - r), rtol=1e-9, atol=1e-9)
        rd0 = (_future(r, alpha, rate, 1) - r) / DT
        rdm = (_future(r, alpha, rate, m + 1) - _future(r, alpha, rate, m)) / DT
        np.testing.assert_allclose(u_d - u0, (kd + p.K_fv / p.K) * (rdm - rd0), rtol=1e-9, atol=1e-9)
        led = PID(ref_lead=-1.5 * DT, rate_lead=1.7 * DT)
        assert led.step_py(st, r, y, target=r)[1] == PID().step_py(st, r, y, target=r)[1]
        sj, uj = led.step(st, jnp.asarray(r), jnp.asarray(y), target=jnp.asarray(alpha))
        np.testing.assert_allclose(float(uj), led.step_py(st, r, y, target=alpha)[1], rtol=1e-9, atol=1e-9)
    assert checked >= 15, f"only {checked} of 20 seeded states were unsaturated"


def test_reference_leads_reject_bad_values():
    for bad in (math.nan, 0.2, -0.06):
        with pytest.raises(PIDError):
            PID(ref_lead=bad)
        with pytest.raises(PIDError):
            PID(rate_lead=bad)


def _staircase_windows(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Two seeded windows of an ECU staircase (α_ref updated every 5 periods by random
    increments, a trend and noise, inside the travel) and their shaped references."""
    from mpc_throttle.control.setpoint import shape_reference

    rng = np.random.default_rng(seed)
    k = np.arange(n)
    ts = []
    for _ in range(2):
        inc = np.radians(rng.normal(rng.uniform(-1.0, 1.0), 0.3, n // 5 + 1))
        ts.append(np.radians(rng.uniform(25.0, 55.0)) + np.cumsum(inc)[(k + int(rng.integers(5))) // 5])
    tg = np.stack(ts)
    return shape_reference(tg, 400.0, DT), tg


def test_trend_gradient_matches_central_differences():
    """The gradient through the PID with the α_ref trend predictor (its leads on the predicted
    reference, the predictor's gain and damping) against central differences, on staircases."""
    from benchmarks.tune.space import space as space_of

    s, seed = _S, 4
    sp = space_of("pid", trend=True)
    fleet = sample_fleet(1, seed)
    r, tg = _staircase_windows(seed, 50)
    batch = build_batch(fleet.members, load_throttle("new"), r, tg, [50, 50], s,
                        step_moves=((20.0, 21.0),), step_after_s=0.05)
    vg = loss_and_grad(sp, s, CostSettings())
    norms = {k: jnp.asarray(np.float64(1.0)) for k in NORMED}
    z = np.random.default_rng(seed).normal(0.0, 0.3, sp.size)
    g = np.asarray(vg(jnp.asarray(z), batch, norms)[1])
    fd = _central_differences(vg, z, batch, norms)
    assert np.all(np.isfinite(g)) and np.all(np.abs(fd) > 0), fd  # every parameter moves the cost
    assert np.linalg.norm(g - fd) / np.linalg.norm(fd) <= 1e-3, (g, fd)


def test_trend_map_is_the_hand_rule_with_the_trend_at_zero_and_inverts():
    from benchmarks.tune.space import MPCSpace
    from benchmarks.tune.space import space as space_of
    from mpc_throttle.control.pid import TREND_RATE_LEAD_S

    sp = space_of("pid", trend=True)
    st0 = sp.settings_json(sp.zero())
    assert sp.size == 4 and st0["ref_lead"] == 0.0 and st0["trend"] == pytest.approx([0.8, 0.8])
    assert st0["rate_lead"] == pytest.approx(TREND_RATE_LEAD_S, rel=1e-12)
    law = sp.law(jnp.asarray(sp.zero()), DT)
    assert law.gain_scale == (1.0, 1.0, 1.0) and law.derivative_n == 10.0 and law.trend.ecu_periods == 5
    z = np.random.default_rng(8).normal(0.0, 0.7, sp.size)
    st = sp.settings_json(z)
    assert all(abs(st[k]) < 2 * DT for k in ("ref_lead", "rate_lead")) and all(0 < v < 1 for v in st["trend"])
    np.testing.assert_allclose(sp.from_settings(st), z, rtol=1e-9, atol=1e-12)
    assert PID(**{**st, "trend": tuple(st["trend"])}).trend.gain == pytest.approx(st["trend"][0])
    with pytest.raises(ValueError, match="leads|trend"):
        PIDSpace().from_settings(st)  # a tuning with the trend does not fit the space without it
    with pytest.raises(ValueError, match="trend"):
        PIDSpace(leads=True).from_settings(st)
    with pytest.raises(ValueError, match="gains"):
        sp.from_settings({"gain_scale": [1.2, 1.0, 1.0]})
    sm = MPCSpace(trend=True)
    zm = np.random.default_rng(9).normal(0.0, 0.5, sm.size)
    np.testing.assert_allclose(sm.from_settings(sm.settings_json(zm)), zm, rtol=1e-9, atol=1e-12)
    assert sm.law(jnp.asarray(zm), DT).trend.damping == pytest.approx(sm.settings_json(zm)["trend"][1])
