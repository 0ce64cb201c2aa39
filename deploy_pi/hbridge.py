"""The H-bridge AEK-MOT-2DC70S1 (spec §3.2): direction on GPIO17/GPIO27, PWM on GPIO18.

The bridge needs three signals: clockwise (IN1, GPIO17), anticlockwise (IN2, GPIO27) — set
opposite to each other to drive — and the PWM duty (GPIO18).  Both direction inputs low is
*coast*: the bridge lets go of the motor and the return springs take the plate to limp-home
(DESIGN.md: the safe state).  Sequencing on every change of direction is break-before-make:
duty to 0, both direction inputs low, then the new direction, then the new duty — so the two
direction inputs are never high together and the motor never sees full duty while reversing.

Two PWM backends:

* :class:`SoftwarePWM` — RPi.GPIO's ``GPIO.PWM``: software-timed by a thread, ≲ 5 kHz and jittery
  by tens of µs, audible at low frequency; works on any pin, needs nothing but RPi.GPIO.
* :class:`SysfsPWM` — the kernel's hardware PWM (``dtoverlay=pwm,pin=18,func=2`` puts PWM0 on
  GPIO18) through ``/sys/class/pwm/pwmchip0/pwm0/{period,duty_cycle,enable}`` in ns; exact and
  silent at 20 kHz.

``gpio`` is the RPi.GPIO module (from :func:`load_rpi_gpio`) or :class:`deploy_pi.sim.FakeGPIO`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Protocol

from .ads1115 import HardwareUnavailable

__all__ = ["HBridge", "HBridgePins", "PWMBackend", "SoftwarePWM", "SysfsPWM", "load_rpi_gpio", "BridgeError"]


class BridgeError(ValueError):
    """A bad H-bridge setting or command."""


def load_rpi_gpio() -> Any:
    """Import RPi.GPIO lazily, explaining what is missing off a Pi."""
    try:
        import RPi.GPIO as GPIO  # type: ignore[import-not-found]
    except ImportError as exc:
        raise HardwareUnavailable(
            "RPi.GPIO is not installed: on the Pi run pip install 'mpc-throttle[pi]' (or apt install "
            "python3-rpi.gpio); on a laptop use the simulated hardware (deploy-pi run --sim)"
        ) from exc
    except RuntimeError as exc:  # RPi.GPIO raises this when imported off a Raspberry Pi
        raise HardwareUnavailable(f"RPi.GPIO cannot run here ({exc}); use --sim off a Raspberry Pi") from exc
    return GPIO


@dataclass(frozen=True)
class HBridgePins:
    """BCM pin numbers (spec §3.4: GPIO18 = pin 12 PWM, GPIO17 = pin 11 and GPIO27 = pin 13 direction)."""

    in1: int = 17
    in2: int = 27
    pwm: int = 18

    def __post_init__(self) -> None:
        pins = (self.in1, self.in2, self.pwm)
        if len(set(pins)) != 3 or not all(0 <= p <= 27 for p in pins):
            raise BridgeError(f"need three different BCM pins 0…27, got in1={self.in1}, in2={self.in2}, pwm={self.pwm}")


class PWMBackend(Protocol):
    def start(self) -> None: ...
    def set_duty(self, duty_pct: float) -> None: ...
    def stop(self) -> None: ...


class SoftwarePWM:
    """RPi.GPIO software PWM on one pin (frequency [Hz], default 2 kHz)."""

    def __init__(self, gpio: Any, pin: int = 18, frequency_hz: float = 2000.0):
        if not 1.0 <= frequency_hz <= 10_000.0:
            raise BridgeError(f"RPi.GPIO software PWM runs at 1…10000 Hz, got {frequency_hz!r} Hz")
        self.gpio, self.pin, self.frequency_hz = gpio, pin, frequency_hz
        self._pwm: Any = None
        self.duty_pct = 0.0

    def start(self) -> None:
        self.gpio.setup(self.pin, self.gpio.OUT, initial=self.gpio.LOW)
        self._pwm = self.gpio.PWM(self.pin, self.frequency_hz)
        self._pwm.start(0.0)

    def set_duty(self, duty_pct: float) -> None:
        self._pwm.ChangeDutyCycle(duty_pct)
        self.duty_pct = duty_pct

    def stop(self) -> None:
        if self._pwm is not None:
            self._pwm.ChangeDutyCycle(0.0)
            self._pwm.stop()
            self._pwm = None
        self.duty_pct = 0.0


class SysfsPWM:
    """Kernel hardware PWM through sysfs (times in ns).

    Args:
        chip, channel: ``pwmchip{chip}/pwm{channel}`` (PWM0 on GPIO18 with ``dtoverlay=pwm``).
        frequency_hz: PWM frequency [Hz], default 20 kHz (above hearing).
        root: the sysfs directory (injectable for tests).
    """

    def __init__(self, chip: int = 0, channel: int = 0, frequency_hz: float = 20_000.0,
                 root: str = "/sys/class/pwm"):
        if not 10.0 <= frequency_hz <= 1e6:
            raise BridgeError(f"hardware PWM frequency must be 10 Hz…1 MHz, got {frequency_hz!r}")
        self.chip_dir = os.path.join(root, f"pwmchip{chip}")
        self.channel = channel
        self.pwm_dir = os.path.join(self.chip_dir, f"pwm{channel}")
        self.period_ns = int(round(1e9 / frequency_hz))
        self.duty_pct = 0.0
        self._duty_fd: int | None = None

    def _write(self, name: str, value: int) -> None:
        with open(os.path.join(self.pwm_dir, name), "w") as fh:
            fh.write(f"{value}\n")

    def start(self) -> None:
        if not os.path.isdir(self.chip_dir):
            raise HardwareUnavailable(
                f"{self.chip_dir} does not exist: add dtoverlay=pwm,pin=18,func=2 to /boot/config.txt "
                "and reboot, or use the software PWM backend (--pwm software)"
            )
        if not os.path.isdir(self.pwm_dir):
            with open(os.path.join(self.chip_dir, "export"), "w") as fh:
                fh.write(f"{self.channel}\n")
        self._write("duty_cycle", 0)
        self._write("period", self.period_ns)
        self._write("enable", 1)
        # Keep duty_cycle open: one write per change on the loop path, no open/close.
        self._duty_fd = os.open(os.path.join(self.pwm_dir, "duty_cycle"), os.O_WRONLY)

    def set_duty(self, duty_pct: float) -> None:
        ns = int(self.period_ns * duty_pct / 100.0)
        os.pwrite(self._duty_fd, f"{ns}\n".encode(), 0)
        self.duty_pct = duty_pct

    def stop(self) -> None:
        if self._duty_fd is not None:
            self.set_duty(0.0)
            os.close(self._duty_fd)
            self._duty_fd = None
            self._write("enable", 0)
        self.duty_pct = 0.0


class HBridge:
    """Drive the motor with a signed duty u [%]; :meth:`coast` is the safe state.

    Args:
        gpio: RPi.GPIO-compatible module (direction pins).
        pwm: the duty backend.
        pins: BCM pin numbers.
    """

    def __init__(self, gpio: Any, pwm: PWMBackend, pins: HBridgePins = HBridgePins()):
        self.gpio, self.pwm, self.pins = gpio, pwm, pins
        self.direction = 0  # +1 IN1 high (opening), −1 IN2 high (closing), 0 coast
        self.u = 0.0
        self._duty = 0.0
        self._started = False

    def start(self) -> None:
        g = self.gpio
        g.setmode(g.BCM)
        g.setup(self.pins.in1, g.OUT, initial=g.LOW)
        g.setup(self.pins.in2, g.OUT, initial=g.LOW)
        self.pwm.start()
        self.direction, self.u, self._duty, self._started = 0, 0.0, 0.0, True

    def apply(self, u: float) -> None:
        """Set duty u ∈ [−100, 100] % (sign = direction); non-finite u coasts and raises."""
        if not math.isfinite(u):
            self.coast()
            raise BridgeError(f"duty must be finite, got {u!r} (the bridge now coasts)")
        u = min(max(u, -100.0), 100.0)
        d = 1 if u > 0.0 else (-1 if u < 0.0 else 0)
        g = self.gpio
        if d != self.direction:
            if self._duty != 0.0:
                self.pwm.set_duty(0.0)  # break before make
                self._duty = 0.0
            if self.direction != 0:
                g.output(self.pins.in1 if self.direction > 0 else self.pins.in2, g.LOW)
            if d != 0:
                g.output(self.pins.in1 if d > 0 else self.pins.in2, g.HIGH)
            self.direction = d
        duty = abs(u)
        if duty != self._duty:
            self.pwm.set_duty(duty)
            self._duty = duty
        self.u = u

    def coast(self) -> None:
        """Duty 0 and both direction inputs low: the motor is let go (safe state)."""
        g = self.gpio
        self.pwm.set_duty(0.0)
        g.output(self.pins.in1, g.LOW)
        g.output(self.pins.in2, g.LOW)
        self.direction, self.u, self._duty = 0, 0.0, 0.0

    @property
    def coasting(self) -> bool:
        return self.direction == 0

    def close(self) -> None:
        """Coast, stop the PWM and release the pins."""
        if self._started:
            self.coast()
            self.pwm.stop()
            self.gpio.cleanup((self.pins.in1, self.pins.in2, self.pins.pwm))
            self._started = False
