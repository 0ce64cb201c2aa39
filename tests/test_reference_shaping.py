"""The throttle task's setpoint gradient limit against a plain loop, and its properties."""

import math

import numpy as np
import pytest

from benchmarks.vehicle.reference import reference_trace
from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S, shape_reference

DT = 0.002


def _plain(alpha, rate_deg_s, dt):
    lim = math.radians(rate_deg_s) * dt
    out = [float(alpha[0])]
    for a in alpha[1:]:
        out.append(out[-1] + min(max(float(a) - out[-1], -lim), lim))
    return np.array(out)


def test_shaping_equals_the_plain_rate_limiter_and_keeps_the_bound():
    rng = np.random.default_rng(5)
    alpha = np.repeat(rng.uniform(0.05, 1.4, 60), 37)  # steps of up to 77° every 74 ms
    r = shape_reference(alpha, 400.0, DT)
    assert np.max(np.abs(r - _plain(alpha, 400.0, DT))) < 1e-12
    assert np.max(np.abs(np.diff(r))) <= math.radians(400.0) * DT * (1 + 1e-12)
    # a held level is reached, exactly, once the ramp has had the time it needs
    level = np.r_[np.zeros(3), np.full(200, math.radians(30.0))]
    shaped = shape_reference(level, 400.0, DT)
    n_ramp = math.ceil(30.0 / (400.0 * DT))
    assert shaped[3 + n_ramp - 1] == pytest.approx(math.radians(30.0), abs=1e-15)
    assert shaped[3 + n_ramp - 2] < math.radians(30.0)


def test_lanes_and_no_limit():
    rng = np.random.default_rng(6)
    alpha = rng.uniform(0.1, 1.0, (3, 400))
    both = shape_reference(alpha, 250.0, DT)
    for i in range(3):
        assert np.array_equal(both[i], shape_reference(alpha[i], 250.0, DT))
    assert np.array_equal(shape_reference(alpha[0], 0.0, DT), alpha[0])
    assert np.array_equal(shape_reference(alpha[0], None, DT), alpha[0])
    with pytest.raises(ValueError, match="rate limit must be > 0"):
        shape_reference(alpha[0], -1.0, DT)


def test_the_ecu_reference_jumps_and_the_shaped_one_does_not():
    """Why the benchmark shapes: a WLTC's α_ref jumps by more than 20° within one 10 ms ECU period
    dozens of times; after shaping no period moves more than 400 °/s · 2 ms = 0.8°."""
    alpha = np.asarray(reference_trace("wltc3b").alpha_ref)
    jumps = np.abs(alpha[5::5] - alpha[:-5:5])
    assert np.count_nonzero(jumps > math.radians(20.0)) > 20
    r = shape_reference(alpha, DEFAULT_REF_RATE_DEG_S, DT)
    assert np.max(np.abs(np.diff(r))) <= math.radians(DEFAULT_REF_RATE_DEG_S) * DT * (1 + 1e-12)
    assert np.sqrt(np.mean((r - alpha) ** 2)) < math.radians(2.0)  # the shaped reference stays close
