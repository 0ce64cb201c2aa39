"""The benchmark closed loop and its metrics against independent references."""

import math
from typing import NamedTuple

import numpy as np
import pytest

from benchmarks.loop.closed_loop import LoopInputs, LoopSettings, interpolate_params, run_loops
from benchmarks.loop.metrics import settled_mask, tracking_metrics
from benchmarks.loop.scenarios import BenchInputError, scenario_target, scenario_weights
from mpc_throttle._jax import jnp
from mpc_throttle.control.catalog import UnknownControllerError, parse_controllers
from mpc_throttle.model import ThrottleParams, preset
from mpc_throttle.model.plant import PlantState, simulate_jit, step
from mpc_throttle.model.sensors import measure_angle

NEW, AGED = preset("new"), preset("aged_350k")


class _S(NamedTuple):
    k: object
    ys: object


class OpenLoop:
    """A 'law' that plays a fixed duty sequence and records what it measured."""

    name = "open"

    def __init__(self, u):
        self.u = jnp.asarray(u)

    def init(self, params, y0, r0):
        return _S(jnp.asarray(0), jnp.zeros(len(self.u)))

    def step(self, s, r, y):
        return _S(s.k + 1, s.ys.at[s.k].set(y)), self.u[s.k]

    def set_params(self, s, params):
        return s


def test_open_loop_equals_plant_simulation_and_sensor_is_sampled_at_its_age():
    rng = np.random.default_rng(1)
    n = 400
    u = np.clip(np.cumsum(rng.normal(0, 5, n)) + 20, -100, 100)
    r = np.full((1, n), 0.3)
    law = OpenLoop(u)
    s = LoopSettings(noise=False, age_substeps=6)
    res = run_loops(law, NEW, NEW, NEW, LoopInputs(r, np.zeros((1, n)), np.zeros((1, n, 2))), s)
    ref = simulate_jit(NEW, (0.3, 0.0), u)
    # θ at control instant k is the state after k periods (starting at r[0])
    np.testing.assert_allclose(res.theta[0, 1:], np.asarray(ref.theta)[:-1], atol=1e-12)
    # the measurement used at k+1 is θ 1.2 ms before that instant, through the sensor chain
    x = PlantState(0.3, 0.0)
    x = step(NEW, x, u[0])
    x = step(NEW, x, u[1], dt=0.0008, substeps=4)
    expected = float(measure_angle(x.theta, 0.0, xp=jnp))
    assert res.y[0, 2] == pytest.approx(expected, abs=1e-12)
    assert abs(res.y[0, 2] - float(x.theta)) < math.radians(0.01)  # quantisation only


def test_drift_interpolates_parameters_along_the_run():
    w = scenario_weights("friction_step", 1000, 0.002)
    assert w[499] == 0.0 and w[500] == 1.0
    p = interpolate_params(NEW, scenario_target("friction_step", NEW), 0.5)
    assert float(p.T_c) == pytest.approx(1.25 * NEW.T_c)
    aged_like = scenario_target("aging", NEW)
    assert aged_like.T_c == pytest.approx(AGED.T_c) and aged_like.theta_lh == pytest.approx(AGED.theta_lh)
    hot = scenario_weights("hot", 1_000_000, 0.002)
    assert hot[0] == 0.0 and hot[-1] == 1.0 and hot[150_000] == pytest.approx(0.5)
    with pytest.raises(BenchInputError, match="unknown scenario"):
        scenario_weights("icy", 10, 0.002)


def test_metrics_on_known_signals():
    dt = 0.002
    n = 5000
    r = np.full(n, math.radians(20.0))
    e = math.radians(0.3) * np.sin(np.arange(n) * dt * 2 * np.pi * 5)
    u = np.where(np.arange(n) % 2 == 0, 10.0, -10.0)  # reverses every sample
    m = tracking_metrics(r, r + e, u, NEW, dt)
    assert m["rms_deg"] == pytest.approx(0.3 / math.sqrt(2), rel=1e-3)
    assert m["max_deg"] == pytest.approx(0.3, rel=1e-3)
    assert m["outside_0p5_s"] == 0.0
    assert m["reversals_per_s"] == pytest.approx((n - 2) / (n * dt), rel=1e-6)
    assert m["effort_rms_pct"] == pytest.approx(10.0)
    # a reference crossing limp-home from 5° to 15° that the plate follows at once
    r2 = np.r_[np.full(500, math.radians(5.0)), np.full(500, math.radians(15.0))]
    m2 = tracking_metrics(r2, r2, np.zeros(1000), NEW, dt)
    assert m2["lh_crossings"] == 1 and m2["lh_crossings_ok"] == 1
    mask = settled_mask(r2, dt)
    assert mask[:500].all() and not mask[500:574].any() and mask[574:].all()  # 75-sample window


def test_pid_loop_vmaps_over_throttles_like_single_runs():
    from mpc_throttle import PID

    n = 1500
    r = np.where(np.arange(n) < 500, math.radians(20.0), math.radians(45.0))
    rng = np.random.default_rng(4)
    noise = rng.standard_normal((n, 2))
    plants = ThrottleParams.stack([NEW, AGED])
    both = run_loops(PID(), ThrottleParams.stack([NEW, NEW]), plants, plants,
                     LoopInputs(np.stack([r, r]), np.zeros((2, n)), np.stack([noise, noise])))
    for i, p in enumerate((NEW, AGED)):
        one = run_loops(PID(), NEW, p, p, LoopInputs(r[None], np.zeros((1, n)), noise[None]))
        np.testing.assert_allclose(both.theta[i], one.theta[0], atol=1e-10)


def test_run_returns_the_final_law_and_estimator_states():
    """The carry at the end: the PID's last input and reading are the trace's last samples (chunk
    dividing the run: no padding), the estimator has counted every sample."""
    from identification.online_jax import jax_adaptation
    from mpc_throttle import PID

    n = 1500
    rng = np.random.default_rng(11)
    r = np.repeat(np.radians(rng.uniform(15.0, 60.0, n // 250)), 250)
    noise = rng.standard_normal((2, n, 2))
    plants = ThrottleParams.stack([NEW, AGED])
    res = run_loops(PID(), ThrottleParams.stack([NEW, NEW]), plants, plants,
                    LoopInputs(np.stack([r, r]), np.zeros((2, n)), noise), LoopSettings(chunk=500),
                    adapt=jax_adaptation(NEW))
    np.testing.assert_array_equal(np.asarray(res.law_state.u_prev), res.u[:, -1])
    np.testing.assert_array_equal(np.asarray(res.law_state.r_prev), r[-1])
    assert np.all(np.asarray(res.est_state.count) == n)
    fixed = run_loops(PID(), NEW, NEW, NEW, LoopInputs(r[None], np.zeros((1, n)), noise[:1]))
    assert fixed.est_state is None and np.asarray(fixed.law_state.u_prev)[0] == fixed.u[0, -1]


@pytest.mark.parametrize("name", ["pid", "str", "mrac", "mpc"])
def test_every_controller_holds_the_reference_through_the_real_sensor_chain(name):
    """Quantised, noisy, 1.2 ms old measurements (ADS1115 at 860 SPS): no limit cycle above 0.2°."""
    from mpc_throttle.control.catalog import jax_law as make_law

    n = 2000
    r = np.where(np.arange(n) < 500, math.radians(20.0), math.radians(45.0))
    noise = np.random.default_rng(5).standard_normal((2, n, 2))
    plants = ThrottleParams.stack([NEW, AGED])
    res = run_loops(make_law(name, NEW), ThrottleParams.stack([NEW, NEW]), plants, plants,
                    LoopInputs(np.stack([r, r]), np.zeros((2, n)), noise))
    late = np.abs(np.degrees(res.theta[:, -500:] - r[-500:]))
    assert late.max() < 0.2, (name, late.max(axis=1))


def test_controller_names_are_checked():
    assert parse_controllers("PID, mpc,pid") == ["pid", "mpc"]
    with pytest.raises(UnknownControllerError, match="choose from"):
        parse_controllers("pid,lqg")
