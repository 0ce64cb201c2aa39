"""Sensitivity sweep: ranges spanned by the presets, and a physically expected trend."""

import math

import numpy as np

from benchmarks.loop.sensitivity import SWEPT, run_sensitivity, sweep_ranges
from mpc_throttle.model import preset

NEW = preset("new")


def test_ranges_span_every_preset_value():
    ranges = sweep_ranges(NEW, points=5)
    assert set(ranges) == set(SWEPT)
    for name in ("T_c", "K", "K_fv", "m_lh_plus"):
        values = [getattr(preset(p), name) for p in ("new", "aged_350k", "hot", "cold")]
        assert ranges[name][0] < min(values) and ranges[name][-1] > max(values), name
    shifts = [preset(p).theta_lh - NEW.theta_lh for p in ("aged_350k", "hot", "cold")]
    assert ranges["theta_lh"][0] <= min(shifts) and ranges["theta_lh"][-1] >= max(shifts)


def test_weaker_motor_tracks_steps_worse():
    """Less torque per percent (a hot winding) cannot make 60° steps faster."""
    n = 1500
    r = np.where((np.arange(n) // 500) % 2 == 0, math.radians(15.0), math.radians(75.0))
    res = run_sensitivity(["pid"], r, NEW, points=3)
    k_rms = [m["rms_deg"] for m in res.metrics["pid"]["K"]]
    assert k_rms[0] > k_rms[1] > 0  # lowest K vs nominal-ish middle point
    assert all(len(v) == 3 for v in res.metrics["pid"].values())
