"""``deploy-pi calibrate`` on simulated hardware (virtual time): the sensor lines and the throttle."""

import json
import math

import pytest

from deploy_pi.calibrate import CalibrationError, CalibrationSettings, calibrate
from deploy_pi.loop import LoopSettings
from deploy_pi.rig import sim_rig
from deploy_pi.sim import VirtualClock
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import preset
from mpc_throttle.model.sensors import Potentiometer, SensorPair

FAST = LoopSettings(spin_s=0.0, freeze_gc=False)


def test_calibration_recovers_sensors_and_the_aged_throttle(tmp_path):
    true = preset("aged_350k")
    sensors = SensorPair(Potentiometer(0.62, 2.61), Potentiometer(4.43, -2.58))  # not the defaults
    clock = VirtualClock()
    rig = sim_rig(true, sensors=sensors, clock=clock, seed=4)
    rep = calibrate(rig.io, preset("new"), str(tmp_path), CalibrationSettings(sweep_periods=1.0), FAST,
                    clock=clock, sleep=clock.sleep)
    c = rep["calibration"]
    # two-point lines at the stops: offsets to ~1 LSB-averaged noise, gains to 0.1 %
    assert c["offset1_V"] == pytest.approx(0.62, abs=2e-3) and c["offset2_V"] == pytest.approx(4.43, abs=2e-3)
    assert c["gain1_V_per_rad"] == pytest.approx(2.61, rel=1e-3)
    assert c["gain2_V_per_rad"] == pytest.approx(-2.58, rel=1e-3)
    got = ThrottleParams.from_json(tmp_path / "params.json")
    # only torques relative to K are identifiable; K was held at the prior's (new) value
    n_got, n_true = got.normalised(), true.normalised()
    for name, rel in (("T_c_K", 0.05), ("m_lh_plus_K", 0.05), ("m_lh_minus_K", 0.08), ("k_plus_K", 0.10),
                      ("K_fv_K", 0.15)):
        assert getattr(n_got, name) == pytest.approx(getattr(n_true, name), rel=rel), name
    assert math.degrees(abs(got.theta_lh_plus - true.theta_lh_plus)) < 0.3
    assert math.degrees(abs(got.theta_lh_minus - true.theta_lh_minus)) < 0.3
    assert json.loads((tmp_path / "calibration.json").read_text())["sweep_misses"] == 0
    assert (tmp_path / "sweep.csv").read_text().count("\n") > 9000


def test_a_dead_sensor_stops_calibration(tmp_path):
    clock = VirtualClock()
    rig = sim_rig(preset("new"), clock=clock)
    rig.sim.sensor_override[1] = 0.0
    with pytest.raises(CalibrationError, match="sensor 2 reads 0.000 V"):
        calibrate(rig.io, preset("new"), str(tmp_path), CalibrationSettings(), FAST, clock=clock, sleep=clock.sleep)
