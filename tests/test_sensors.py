"""Sensors: ADS1115 quantisation and noise figures, conversion age, calibration at the stops."""

import math

import numpy as np
import pytest

from mpc_throttle.model.sensors import (
    ADS1115,
    Calibration,
    SensorError,
    SensorPair,
    conversion_age,
    measure_angle,
)


def test_lsb_is_187_5_microvolt_at_6v144():
    assert ADS1115().lsb_V == pytest.approx(187.5e-6)
    adc = ADS1115()
    v = np.array([0.0, 187.5e-6 * 0.49, 187.5e-6 * 0.51, 1.0, 7.0, -7.0])
    codes = adc.codes(v)
    np.testing.assert_array_equal(codes, [0, 0, 1, round(1.0 / 187.5e-6), 32767, -32768])


def test_noise_rms_matches_datasheet_figure_and_is_seeded():
    adc = ADS1115(rate_sps=860)
    rng = np.random.default_rng(11)
    v = np.full(200_000, 2.5)
    r = adc.read(v, rng)
    # quantisation adds LSB²/12 to the variance (Widrow): √(190² + 187.5²/12) ≈ 197.6 µV
    assert np.std(r) == pytest.approx(math.sqrt(190e-6**2 + 187.5e-6**2 / 12), rel=0.02)
    r2 = adc.read(v, np.random.default_rng(11))
    np.testing.assert_array_equal(r, r2)
    slow = ADS1115(rate_sps=475)
    assert slow.noise_V == pytest.approx(190e-6 * math.sqrt(475 / 860))


def test_conversion_age():
    lo, mean, hi = conversion_age(860)
    assert mean == pytest.approx(1 / 860) and lo == pytest.approx(0.5 / 860) and hi == pytest.approx(1.5 / 860)
    assert conversion_age(475)[1] > 0.002  # slower than a 2 ms loop
    with pytest.raises(SensorError, match="data rate must be one of"):
        conversion_age(500)
    with pytest.raises(SensorError, match="range"):
        ADS1115(fsr_V=5.0)


def test_calibration_from_stops_recovers_offsets_and_gains():
    sensors = SensorPair.typical(opposite=True)
    adc = ADS1115()
    rng = np.random.default_rng(5)
    closed, opened = 0.0, math.radians(85.0)
    v_closed = adc.read(np.tile(sensors.volts(closed), (500, 1)), rng).mean(axis=0)
    v_open = adc.read(np.tile(sensors.volts(opened), (500, 1)), rng).mean(axis=0)
    cal = Calibration.from_stops(tuple(v_closed), tuple(v_open), closed, opened)
    assert cal.offset1_V == pytest.approx(sensors.first.offset_V, abs=3e-5)
    assert cal.gain2_V_per_rad == pytest.approx(sensors.second.gain_V_per_rad, rel=1e-4)
    assert cal.gain2_V_per_rad < 0  # opposite slope
    theta = np.linspace(0.05, 1.4, 50)
    est = measure_angle(theta, rng.standard_normal((50, 2)), sensors, adc, cal)
    # one LSB over the ~2.7 V/rad slope is ~0.004°, the noise ~0.003° per sensor
    assert np.max(np.abs(np.degrees(est - theta))) < 0.02
    with pytest.raises(SensorError, match="barely changes"):
        Calibration.from_stops((0.5, 4.6), (0.5004, 0.6), closed, opened)
