"""ADS1115 driver against the register-level fake; H-bridge sequencing with both PWM backends."""

import math
import os

import pytest

from deploy_pi.ads1115 import (
    REG_CONFIG,
    REG_CONVERSION,
    ADCConfigError,
    ADS1115Config,
    ADS1115Driver,
    HardwareUnavailable,
    _signed16,
)
from deploy_pi.hbridge import BridgeError, HBridge, SoftwarePWM, SysfsPWM, load_rpi_gpio
from deploy_pi.sim import FakeGPIO, FakeI2C, SimThrottle
from mpc_throttle.model.presets import preset
from mpc_throttle.model.sensors import ADS1115_FSR, ADS1115_RATES, DEFAULT_SENSORS


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


@pytest.fixture
def rig():
    clock = Clock()
    sim = SimThrottle(preset("new"), clock=clock)
    return clock, sim, FakeI2C(sim, seed=3)


# Datasheet SBAS444 Table 8, written out by hand: field values for each rate and range.
DR_BITS = {8: 0b000, 16: 0b001, 32: 0b010, 64: 0b011, 128: 0b100, 250: 0b101, 475: 0b110, 860: 0b111}
PGA_BITS = {6.144: 0b000, 4.096: 0b001, 2.048: 0b010, 1.024: 0b011, 0.512: 0b100, 0.256: 0b101}


def test_default_config_word_is_the_datasheet_value():
    # OS=0 | MUX=100 (AIN0) | PGA=000 | MODE=0 | DR=111 | COMP_QUE=11  ->  0x40E3
    assert ADS1115Config().word() == 0x40E3
    assert ADS1115Config(channel=1, continuous=False).word(start=True) == 0x8000 | 0x5000 | 0x0100 | 0x00E3


@pytest.mark.parametrize("rate", ADS1115_RATES)
@pytest.mark.parametrize("fsr", ADS1115_FSR)
def test_config_bits_for_each_rate_and_range(rig, rate, fsr):
    _, _, bus = rig
    drv = ADS1115Driver(bus, ADS1115Config(fsr_V=fsr, rate_sps=rate))
    drv.configure()
    w = bus.devices[0x48].config
    assert (w >> 5) & 0b111 == DR_BITS[rate] and (w >> 9) & 0b111 == PGA_BITS[fsr]
    assert (w >> 12) & 0b111 == 0b100 and not (w >> 8) & 1 and w & 0b11 == 0b11
    assert bus.devices[0x48].rate == rate and bus.devices[0x48].fsr == fsr  # the fake decodes the same


def test_register_bytes_are_big_endian():
    class Spy:
        def __init__(self):
            self.calls = []

        def write_i2c_block_data(self, addr, reg, data):
            self.calls.append((addr, reg, list(data)))

        def read_i2c_block_data(self, addr, reg, n):
            return [0xFE, 0x0C]

    spy = Spy()
    drv = ADS1115Driver(spy, ADS1115Config(address=0x49))
    drv.configure()
    assert spy.calls == [(0x49, REG_CONFIG, [0x40, 0xE3])]
    assert drv.read_code() == 0xFE0C - 0x10000  # big-endian, two's complement


def test_sign_handling():
    assert _signed16(0x7F, 0xFF) == 32767 and _signed16(0x80, 0x00) == -32768 and _signed16(0xFF, 0xFF) == -1


@pytest.mark.parametrize("volts", [-1.0, -0.01, 0.0, 2.5, 6.0, 7.5, -7.5])
@pytest.mark.parametrize("use_rdwr", [False, True])
def test_codes_follow_the_input_with_sign_and_clipping(rig, volts, use_rdwr):
    clock, sim, bus = rig
    sim.sensor_override[0] = volts
    drv = ADS1115Driver(bus, ADS1115Config(), use_rdwr=use_rdwr)
    drv.configure()
    clock.t += 0.002
    expected = min(max(round(volts / (6.144 / 32768)), -32768), 32767)
    assert abs(drv.read_code() - expected) <= 5  # 190 µV RMS noise ≈ 1 LSB; 5 LSB is > 4σ


def test_continuous_mode_returns_stale_data_until_the_first_conversion(rig):
    clock, sim, bus = rig
    drv = ADS1115Driver(bus, ADS1115Config(rate_sps=475))
    drv.configure()
    clock.t += 0.5 / 475
    assert drv.read_code() == 0  # nothing converted yet since the config write
    clock.t += 0.6 / 475
    v = drv.read_volts()
    assert v == pytest.approx(DEFAULT_SENSORS.first.volts(sim.theta), abs=1e-3)
    assert not drv.conversion_ready()  # continuous: always converting, OS reads 0


def test_single_shot_conversion_ready(rig):
    clock, sim, bus = rig
    drv = ADS1115Driver(bus, ADS1115Config(rate_sps=128, continuous=False))
    drv.configure()
    assert drv.conversion_ready()  # powered down, idle
    drv.write_register(REG_CONFIG, drv.config.word(start=True))
    clock.t += 0.5 / 128
    assert not drv.conversion_ready()
    clock.t += 0.6 / 128
    assert drv.conversion_ready()
    assert drv.read_code() * drv.config.lsb_V == pytest.approx(DEFAULT_SENSORS.first.volts(sim.theta), abs=1e-3)


def test_rdwr_reads_the_conversion_with_one_message_once_the_pointer_is_set(rig):
    clock, sim, bus = rig
    drv = ADS1115Driver(bus, ADS1115Config(address=0x49), use_rdwr=True)
    drv.configure()
    clock.t += 0.002
    drv.read_code()
    n = bus.transactions
    for _ in range(5):
        clock.t += 0.002
        a2 = drv.read_volts()
    assert bus.transactions - n == 5
    assert a2 == pytest.approx(DEFAULT_SENSORS.second.volts(sim.theta), abs=1e-3)
    assert drv._pointer == REG_CONVERSION


def test_bad_settings_and_absent_device(rig):
    _, _, bus = rig
    with pytest.raises(ADCConfigError, match="data rate"):
        ADS1115Config(rate_sps=500)
    with pytest.raises(ADCConfigError, match="address"):
        ADS1115Config(address=0x50)
    with pytest.raises(OSError, match="0x4B"):
        ADS1115Driver(bus, ADS1115Config(address=0x4B)).configure()
    with pytest.raises(ADCConfigError, match="continuous=False"):
        ADS1115Driver(bus).single_shot()


def _bridge(sim=None):
    gpio = FakeGPIO(sim)
    br = HBridge(gpio, SoftwarePWM(gpio))
    br.start()
    return gpio, br


def test_direction_changes_break_before_make_and_stop_coasts():
    gpio, br = _bridge()
    for u in (40.0, 80.0, -30.0, -30.0, 55.0, 0.0, -10.0):
        br.apply(u)
        assert gpio.u == pytest.approx(u)
    br.close()
    hist = gpio.history
    assert all(not (a and b) for _, a, b, _ in hist)  # never both direction inputs high
    for (_, a0, b0, _), (_, a1, b1, _d1) in zip(hist, hist[1:]):
        if (a0, b0) != (a1, b1) and (a1 or b1):
            assert not (a0 or b0)  # a direction is set only from coast...
    for (_, a0, b0, d0), (_, a1, b1, _) in zip(hist, hist[1:]):
        if (a0, b0) != (a1, b1):
            assert d0 == 0.0  # ...and pins change only at zero duty
    assert gpio.u == 0.0 and br.coasting and hist[-1][1:3] == (0, 0)


def test_nonfinite_duty_coasts_and_raises():
    gpio, br = _bridge()
    br.apply(70.0)
    with pytest.raises(BridgeError, match="finite"):
        br.apply(math.nan)
    assert br.coasting and gpio.u == 0.0


def test_bridge_drives_the_simulated_plant_and_coast_returns_to_limp_home():
    clock = Clock()
    p = preset("new")
    sim = SimThrottle(p, clock=clock)
    gpio, br = _bridge(sim)
    br.apply(60.0)
    clock.t += 0.3
    assert math.degrees(sim.sync()) > 40.0
    br.coast()
    clock.t += 1.5
    assert p.theta_lh_minus - 1e-6 <= sim.sync() <= p.theta_lh_plus + 1e-6


def test_sysfs_pwm_writes_nanoseconds(tmp_path):
    chip = tmp_path / "pwmchip0"
    (chip / "pwm0").mkdir(parents=True)
    (chip / "export").write_text("")
    pwm = SysfsPWM(frequency_hz=20_000.0, root=str(tmp_path))
    gpio = FakeGPIO()
    br = HBridge(gpio, pwm)
    br.start()
    assert (chip / "pwm0" / "period").read_text() == "50000\n"
    assert (chip / "pwm0" / "enable").read_text() == "1\n"
    br.apply(-25.0)
    # sysfs takes each write as a whole value; a plain file keeps the tail, so read the first line
    assert (chip / "pwm0" / "duty_cycle").read_text().split()[0] == "12500" and gpio.pins[27] == 1
    br.close()
    assert (chip / "pwm0" / "enable").read_text() == "0\n"
    assert (chip / "pwm0" / "duty_cycle").read_text().split()[0] == "0"


def test_missing_hardware_is_explained(tmp_path):
    with pytest.raises(HardwareUnavailable, match="dtoverlay=pwm"):
        SysfsPWM(root=str(tmp_path)).start()
    if not os.path.exists("/proc/device-tree/model"):
        with pytest.raises(HardwareUnavailable, match="RPi.GPIO"):
            load_rpi_gpio()
