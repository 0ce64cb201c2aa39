"""Vmapped coupled runs agree with the single-lane drive simulation of the same throttle loop."""

import numpy as np
import pytest

from benchmarks.closed_loop import LoopSettings
from benchmarks.coupled import coupled_runs
from benchmarks.cycles import cycle
from benchmarks.drive_sim import ChainSettings, controller_loop, driveability, idle_point, simulate
from benchmarks.registry import make_law
from mpc_throttle.model import preset


def test_vmapped_coupled_runs_match_drive_sim_with_an_ideal_sensor():
    new, aged = preset("new"), preset("aged_350k")
    s = ChainSettings.for_throttle(new)
    c = cycle("ece15")
    law = make_law("pid", new)
    # no noise, no conversion age: the only difference left is the ADC's 187.5 µV quantisation
    ls = LoopSettings(noise=False, age_substeps=0)
    got = coupled_runs(law, new, [c], {"new": new, "aged": aged}, s, loop_settings=ls)
    ideal = simulate(c, s)
    theta0 = idle_point(s)[1]
    for name, plant in (("new", new), ("aged", aged)):
        ref = driveability(ideal, simulate(c, s, controller_loop(law, new, theta0, plant_params=plant)))
        d = got[("ece15", name)]
        assert d["speed_rms_kmh"] == pytest.approx(ref["speed_rms_kmh"], abs=5e-3)
        assert d["torque_rms_nm"] == pytest.approx(ref["torque_rms_nm"], rel=0.1)
        assert d["band_coupled"] == pytest.approx(ref["band_coupled"], abs=1e-3)
        assert d["band_ideal"] == pytest.approx(ideal.band_fraction(), abs=1e-9)
    assert np.isfinite(got[("ece15", "aged")]["speed_max_kmh"])
