"""Wiring the loop's hardware: the real Pi (smbus2 + RPi.GPIO) or the simulated rig.

Sensor wiring (both potentiometers every cycle): one ADS1115 per potentiometer, sensor 1 on the
chip at 0x48 (ADDR → GND, spec §3.3.1) and sensor 2 on 0x49 (ADDR → VDD), each on AIN0 in
continuous mode at 860 SPS.  One chip cannot serve both at 500 Hz: switching its multiplexer
restarts the conversion, so two channels need 2 × 1.16 ms > 2 ms.  ``single_chip=True`` reads
sensor 2 from AIN1 of the first chip instead — then the loop must alternate, which it does not;
use it only with ``SafetySettings`` that accept the reduced monitoring (not recommended).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.sensors import DEFAULT_SENSORS, Calibration, SensorPair

from .ads1115 import ADS1115Config, ADS1115Driver, open_smbus
from .hbridge import HBridge, HBridgePins, SoftwarePWM, SysfsPWM, load_rpi_gpio
from .loop import PiIO
from .sim import FakeGPIO, FakeI2C, SimThrottle

__all__ = ["SimRig", "sim_rig", "pi_io", "adc_configs"]


def adc_configs(rate_sps: int = 860) -> tuple[ADS1115Config, ADS1115Config]:
    return ADS1115Config(address=0x48, rate_sps=rate_sps), ADS1115Config(address=0x49, rate_sps=rate_sps)


@dataclass
class SimRig:
    """A simulated rig: the plant, its fake bus and GPIO, the loop's I/O and the ideal calibration."""

    sim: SimThrottle
    bus: FakeI2C
    gpio: FakeGPIO
    io: PiIO
    calibration: Calibration


def sim_rig(params: ThrottleParams, sensors: SensorPair = DEFAULT_SENSORS, seed: int = 0,
            rate_sps: int = 860, clock: Callable[[], float] = time.perf_counter, record: bool = False,
            theta0: float | None = None) -> SimRig:
    """Simulated hardware running in real time on ``clock`` (the loop's own clock by default)."""
    sim = SimThrottle(params, sensors=sensors, clock=clock, theta0=theta0)
    bus = FakeI2C(sim, seed=seed)
    gpio = FakeGPIO(sim, record=record)
    c1, c2 = adc_configs(rate_sps)
    io = PiIO(ADS1115Driver(bus, c1), ADS1115Driver(bus, c2), HBridge(gpio, SoftwarePWM(gpio)))
    return SimRig(sim, bus, gpio, io, Calibration.of(sensors))


def pi_io(pwm: str = "hardware", i2c_bus: int = 1, rate_sps: int = 860, pins: HBridgePins = HBridgePins(),
          pwm_frequency_hz: float | None = None, use_rdwr: bool = True) -> tuple[PiIO, Any]:
    """The real hardware; returns (io, bus).  ``pwm`` is ``"hardware"`` (sysfs) or ``"software"``."""
    gpio = load_rpi_gpio()
    gpio.setwarnings(False)
    bus = open_smbus(i2c_bus)
    if pwm == "hardware":
        backend: Any = SysfsPWM(frequency_hz=pwm_frequency_hz or 20_000.0)
    elif pwm == "software":
        backend = SoftwarePWM(gpio, pins.pwm, frequency_hz=pwm_frequency_hz or 2000.0)
    else:
        raise ValueError(f"pwm must be 'hardware' (kernel sysfs PWM) or 'software' (RPi.GPIO), got {pwm!r}")
    c1, c2 = adc_configs(rate_sps)
    io = PiIO(ADS1115Driver(bus, c1, use_rdwr=use_rdwr), ADS1115Driver(bus, c2, use_rdwr=use_rdwr),
              HBridge(gpio, backend, pins))
    return io, bus
