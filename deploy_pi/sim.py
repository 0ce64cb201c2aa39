"""Simulated Pi hardware: a throttle plant in real time behind a fake I2C bus and fake GPIO/PWM.

* :class:`SimThrottle` — the exact plant (:class:`mpc_throttle.model.plant_py.PlantPy`, plain
  Python) advanced lazily to the clock whenever the hardware is touched, with the duty that the
  bridge pins and PWM last set; both potentiometers through the sensor model
  (:mod:`mpc_throttle.model.sensors`).  Faults can be injected: a sensor open or shorted to a
  voltage, a stuck plate.
* :class:`FakeI2C` — answers like ADS1115 chips register by register (pointer register, big-endian
  words, config bits, continuous conversions completing every 1/rate after the config write,
  single-shot with the OS bit, reset values of the datasheet), through smbus2's block calls or
  ``i2c_rdwr``.  Codes are the sensor voltage plus seeded Gaussian noise of the ADS1115 model,
  quantised to the LSB and clipped to the range.  A conversion's value is the input at the moment
  it is read out after completing (at most 1/rate later than the real chip would sample it).
* :class:`FakeGPIO` — the RPi.GPIO calls the bridge uses (``setmode``, ``setup``, ``output``,
  ``PWM``, ``cleanup``), recording every change with its time for sequencing tests.

Coasting (both direction inputs low) is modelled as u = 0 with the plant's K_fv unchanged; on the
real bridge the open motor terminals also remove the back-EMF part of the damping.
"""

from __future__ import annotations

import ctypes
import math
import random
import time
from collections.abc import Callable
from typing import Any

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.plant_py import PlantPy
from mpc_throttle.model.sensors import ADS1115_FSR, ADS1115_RATES, DEFAULT_SENSORS, SensorPair

__all__ = ["SimThrottle", "FakeI2C", "FakeADS1115", "FakeGPIO", "SimError", "DEFAULT_WIRING", "VirtualClock"]

#: (I2C address, AIN channel) → sensor index: sensor 1 on 0x48/AIN0, sensor 2 on 0x49/AIN0 (and
#: also on 0x48/AIN1, for a single-chip setup).
DEFAULT_WIRING: dict[tuple[int, int], int] = {(0x48, 0): 0, (0x49, 0): 1, (0x48, 1): 1}


class SimError(ValueError):
    """A simulated-hardware call the real device would reject."""


class VirtualClock:
    """Virtual time for running the loop on simulated hardware faster than real time.

    ``clock()`` returns the time [s] and moves it on by ``tick`` (so a spin-wait ends);
    ``sleep(d)`` advances it by d.  Pass both to :class:`deploy_pi.loop.ControlLoop` and the rig.
    """

    def __init__(self, start: float = 1000.0, tick: float = 1e-7):
        self.t, self.tick = start, tick

    def __call__(self) -> float:
        self.t += self.tick
        return self.t

    def sleep(self, d: float) -> None:
        self.t += max(d, 0.0)


class SimThrottle:
    """A throttle plant running in real time.

    Args:
        params: the throttle.
        sensors: its potentiometers.
        theta0: initial angle [rad] (default limp-home).
        clock: seconds, monotonic (injectable to run faster than real time in tests).
        substep: plant substep [s].
    """

    def __init__(self, params: ThrottleParams, sensors: SensorPair = DEFAULT_SENSORS,
                 theta0: float | None = None, clock: Callable[[], float] = time.monotonic,
                 substep: float = 2e-4):
        self.plant = PlantPy(params, theta0=theta0, substep=substep)
        self.sensors = sensors
        self.clock = clock
        self.t_last = clock()
        self.u = 0.0
        self.sensor_override: dict[int, float] = {}  # sensor index → fixed voltage (open/short)
        self.stuck = False

    def sync(self) -> float:
        """Advance the plant to now with the duty held since the last change; returns θ [rad]."""
        now = self.clock()
        dt = now - self.t_last
        h = self.plant.h
        n = int(dt / h)
        if n > 0:
            if self.stuck:
                self.plant.omega = 0.0
                self.plant.t += n * h
            else:
                self.plant.advance(n * h, self.u)
            self.t_last += n * h
        return self.plant.theta

    def set_duty(self, u: float) -> None:
        self.sync()
        self.u = min(max(u, -100.0), 100.0)

    @property
    def theta(self) -> float:
        return self.plant.theta

    def volts(self, sensor: int) -> float:
        """Sensor voltage now [V] (after any injected fault)."""
        if sensor in self.sensor_override:
            return self.sensor_override[sensor]
        th = self.sync()
        pot = self.sensors.first if sensor == 0 else self.sensors.second
        return pot.volts(th)


class FakeADS1115:
    """Register-level model of one ADS1115 (datasheet SBAS444 §9.6)."""

    def __init__(self, volts_of_channel: Callable[[int], float], clock: Callable[[], float], seed: int = 0):
        self.volts_of_channel = volts_of_channel
        self.clock = clock
        self.rng = random.Random(seed)
        self.pointer = 0
        self.config = 0x8583  # reset value: OS=1, AIN0/AIN1 differential, ±2.048 V, single-shot, 128 SPS
        self.lo, self.hi = 0x8000, 0x7FFF
        self.conversion = 0
        self._t_start = clock()
        self._completed = 0
        self._busy_until: float | None = None

    # decoded fields
    @property
    def rate(self) -> int:
        return ADS1115_RATES[(self.config >> 5) & 0b111]

    @property
    def fsr(self) -> float:
        return ADS1115_FSR[min((self.config >> 9) & 0b111, 5)]

    @property
    def continuous(self) -> bool:
        return not (self.config >> 8) & 1

    def _sample(self) -> int:
        mux = (self.config >> 12) & 0b111
        if mux < 0b100:
            raise SimError(f"the simulated ADS1115 models single-ended inputs only (MUX 100…111), got {mux:03b}")
        v = self.volts_of_channel(mux & 0b11)
        rate = self.rate
        noise = 190e-6 * math.sqrt(rate / 860.0) * max(self.fsr / 6.144, 1e-3)
        lsb = self.fsr / 32768.0
        code = round((v + self.rng.gauss(0.0, noise)) / lsb)
        return min(max(code, -32768), 32767)

    def _update(self) -> None:
        now = self.clock()
        if self.continuous:
            n = int((now - self._t_start) * self.rate)
            if n > self._completed:
                self._completed = n
                self.conversion = self._sample() & 0xFFFF
        elif self._busy_until is not None and now >= self._busy_until:
            self._busy_until = None
            self.conversion = self._sample() & 0xFFFF

    def write(self, data: list[int]) -> None:
        if not data:
            raise SimError("an I2C write to the ADS1115 needs at least the pointer byte")
        self.pointer = data[0] & 0b11
        if len(data) == 1:
            return
        if len(data) != 3:
            raise SimError(f"ADS1115 register writes are pointer + 2 bytes, got {len(data)} bytes")
        word = (data[1] << 8) | data[2]
        if self.pointer == 0:
            raise SimError("the conversion register (0x00) is read-only")
        if self.pointer == 1:
            self._update()
            self.config = word & 0x7FFF
            now = self.clock()
            if self.continuous:
                self._t_start, self._completed = now, 0  # a config write restarts conversions
            elif word & 0x8000:
                self._busy_until = now + 1.0 / self.rate
        elif self.pointer == 2:
            self.lo = word
        else:
            self.hi = word

    def read(self, n: int) -> list[int]:
        self._update()
        if self.pointer == 0:
            word = self.conversion
        elif self.pointer == 1:
            # OS reads 1 only when no conversion is running: never in continuous mode.
            idle = not self.continuous and self._busy_until is None
            word = self.config | (0x8000 if idle else 0)
        else:
            word = self.lo if self.pointer == 2 else self.hi
        out = [(word >> 8) & 0xFF, word & 0xFF]
        return (out * ((n + 1) // 2))[:n]


class FakeI2C:
    """An smbus2-compatible bus with ADS1115 chips wired to a :class:`SimThrottle`'s sensors.

    Args:
        sim: the throttle whose sensors the chips read.
        wiring: (address, channel) → sensor index; unwired inputs read 0 V.
        seed: noise seed (each chip gets its own stream).
    """

    def __init__(self, sim: SimThrottle, wiring: dict[tuple[int, int], int] | None = None, seed: int = 0):
        self.sim = sim
        self.wiring = dict(DEFAULT_WIRING if wiring is None else wiring)
        self.devices: dict[int, FakeADS1115] = {}
        for addr in sorted({a for a, _ in self.wiring}):
            self.devices[addr] = FakeADS1115(self._source(addr), sim.clock, seed=seed * 7919 + addr)
        self.transactions = 0

    def _source(self, addr: int) -> Callable[[int], float]:
        def volts(channel: int) -> float:
            idx = self.wiring.get((addr, channel))
            return 0.0 if idx is None else self.sim.volts(idx)

        return volts

    def _dev(self, addr: int) -> FakeADS1115:
        dev = self.devices.get(addr)
        if dev is None:
            raise OSError(121, f"Remote I/O error: no device acknowledged at I2C address 0x{addr:02X}")
        self.transactions += 1
        return dev

    # smbus2.SMBus API
    def write_i2c_block_data(self, i2c_addr: int, register: int, data: list[int], force: Any = None) -> None:
        self._dev(i2c_addr).write([register] + list(data))

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int, force: Any = None) -> list[int]:
        dev = self._dev(i2c_addr)
        dev.write([register])
        return dev.read(length)

    def read_word_data(self, i2c_addr: int, register: int, force: Any = None) -> int:
        raise SimError("read_word_data returns the ADS1115's big-endian words byte-swapped; use block reads")

    def i2c_rdwr(self, *msgs: Any) -> None:
        for m in msgs:
            dev = self._dev(m.addr)
            if m.flags & 0x0001:  # I2C_M_RD
                data = bytes(dev.read(m.len))
                ctypes.memmove(m.buf, data, m.len)
            else:
                dev.write(list(m))

    def close(self) -> None:
        pass


class _FakePWM:
    def __init__(self, gpio: FakeGPIO, pin: int, frequency: float):
        self.gpio, self.pin, self.frequency, self.duty, self.running = gpio, pin, frequency, 0.0, False

    def start(self, dc: float) -> None:
        self.running = True
        self.ChangeDutyCycle(dc)

    def ChangeDutyCycle(self, dc: float) -> None:
        if not 0.0 <= dc <= 100.0:
            raise ValueError("dutycycle must have a value from 0.0 to 100.0")  # RPi.GPIO's own message
        self.duty = float(dc)
        self.gpio._changed()

    def ChangeFrequency(self, f: float) -> None:
        self.frequency = f

    def stop(self) -> None:
        self.running = False
        self.gpio._changed()


class FakeGPIO:
    """RPi.GPIO look-alike whose H-bridge outputs drive a :class:`SimThrottle` (or nothing).

    ``history`` holds (time, in1, in2, duty) after every change (when ``record``); :attr:`pins` the
    output levels.
    """

    BCM, BOARD, OUT, IN, LOW, HIGH = 11, 10, 0, 1, 0, 1

    def __init__(self, sim: SimThrottle | None = None, in1: int = 17, in2: int = 27, pwm_pin: int = 18,
                 clock: Callable[[], float] = time.monotonic, record: bool = True):
        self.sim, self.in1, self.in2, self.pwm_pin = sim, in1, in2, pwm_pin
        self.record = record
        self.clock = sim.clock if sim is not None else clock
        self.mode: int | None = None
        self.pins: dict[int, int] = {}
        self.pwm: _FakePWM | None = None
        self.history: list[tuple[float, int, int, float]] = []

    def setwarnings(self, flag: bool) -> None:
        pass

    def setmode(self, mode: int) -> None:
        self.mode = mode

    def setup(self, pin: int, direction: int, initial: int = 0) -> None:
        if self.mode != self.BCM:
            raise RuntimeError("Please set pin numbering mode using GPIO.setmode(GPIO.BOARD) or GPIO.setmode(GPIO.BCM)")
        self.pins[pin] = initial
        self._changed()

    def output(self, pin: int, value: int) -> None:
        if pin not in self.pins:
            raise RuntimeError("The GPIO channel has not been set up as an OUTPUT")
        self.pins[pin] = 1 if value else 0
        self._changed()

    def PWM(self, pin: int, frequency: float) -> _FakePWM:
        if pin not in self.pins:
            raise RuntimeError("You must setup() the GPIO channel as an output first")
        self.pwm = _FakePWM(self, pin, frequency)
        return self.pwm

    def cleanup(self, pins: Any = None) -> None:
        for p in (pins if pins is not None else list(self.pins)):
            self.pins.pop(p, None)
        self._changed()

    @property
    def u(self) -> float:
        """The duty the motor sees [%]: +duty with IN1 only, −duty with IN2 only, else 0."""
        a, b = self.pins.get(self.in1, 0), self.pins.get(self.in2, 0)
        duty = self.pwm.duty if (self.pwm is not None and self.pwm.running) else 0.0
        if a and not b:
            return duty
        if b and not a:
            return -duty
        return 0.0

    def _changed(self) -> None:
        a, b = self.pins.get(self.in1, 0), self.pins.get(self.in2, 0)
        duty = self.pwm.duty if self.pwm is not None else 0.0
        if self.record:
            self.history.append((self.clock(), a, b, duty))
        if self.sim is not None:
            self.sim.set_duty(self.u)
