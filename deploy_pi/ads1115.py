"""ADS1115 16-bit ADC over I2C (TI SBAS444), the throttle's angle sensor interface (spec §3.3).

Registers (pointer byte, then big-endian 16-bit words — *not* SMBus word order, so block
transfers or ``i2c_rdwr`` are used, never ``read_word_data``):

    0x00 conversion (signed 16 bit)   0x01 config   0x02 Lo_thresh   0x03 Hi_thresh

Config word (datasheet Table 8):

    bit 15     OS         write 1: start a single conversion; read 0: converting, 1: idle
    14:12      MUX        100…111: AIN0…AIN3 against GND (single-ended)
    11:9       PGA        000 ±6.144 V, 001 ±4.096, 010 ±2.048, 011 ±1.024, 100 ±0.512, 101 ±0.256
    8          MODE       0 continuous, 1 single-shot (power-down between conversions)
    7:5        DR         000…111: 8, 16, 32, 64, 128, 250, 475, 860 SPS
    4          COMP_MODE  3 COMP_POL  2 COMP_LAT  1:0 COMP_QUE (11: comparator off)

With Hi_thresh MSB = 1 and Lo_thresh MSB = 0 and COMP_QUE ≠ 11 the ALERT/RDY pin pulses at the end
of each conversion ("conversion ready", §9.3.8); :meth:`ADS1115Driver.enable_ready_pin` sets that.

The bus is any smbus2-compatible object (``smbus2.SMBus`` on the Pi, :class:`deploy_pi.sim.FakeI2C`
in tests and ``--sim``): it needs ``write_i2c_block_data`` / ``read_i2c_block_data`` or ``i2c_rdwr``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from mpc_throttle.model.sensors import ADS1115_FSR, ADS1115_RATES

__all__ = [
    "ADS1115Config",
    "ADS1115Driver",
    "HardwareUnavailable",
    "ADCConfigError",
    "open_smbus",
    "REG_CONVERSION",
    "REG_CONFIG",
    "REG_LO_THRESH",
    "REG_HI_THRESH",
]

REG_CONVERSION, REG_CONFIG, REG_LO_THRESH, REG_HI_THRESH = 0x00, 0x01, 0x02, 0x03
_OS, _MODE_SINGLE = 1 << 15, 1 << 8
_COMP_QUE_OFF = 0b11


class HardwareUnavailable(RuntimeError):
    """A hardware library or device is missing (off a Pi); the message says what to install/enable."""


class ADCConfigError(ValueError):
    """An ADS1115 setting the chip does not have."""


@dataclass(frozen=True)
class ADS1115Config:
    """Settings of one ADS1115.

    Attributes:
        address: 7-bit I2C address (0x48: ADDR to GND, spec §3.3.1; 0x49 VDD, 0x4A SDA, 0x4B SCL).
        channel: single-ended input AIN0…AIN3.
        fsr_V: full-scale range ± [V] (6.144 default: the 5 V sensors need the range above 5 V).
        rate_sps: data rate [samples/s]; 860 default (a conversion per 1.16 ms fits a 2 ms loop),
            475 is quieter but slower than the loop.
        continuous: continuous conversion (default) or single-shot.
    """

    address: int = 0x48
    channel: int = 0
    fsr_V: float = 6.144
    rate_sps: int = 860
    continuous: bool = True

    def __post_init__(self) -> None:
        if self.address not in (0x48, 0x49, 0x4A, 0x4B):
            raise ADCConfigError(f"ADS1115 address must be 0x48…0x4B (set by the ADDR pin), got {self.address!r}")
        if self.channel not in (0, 1, 2, 3):
            raise ADCConfigError(f"channel must be AIN0…AIN3 (0…3), got {self.channel!r}")
        if self.fsr_V not in ADS1115_FSR:
            raise ADCConfigError(f"range must be one of ±{ADS1115_FSR} V, got {self.fsr_V!r}")
        if self.rate_sps not in ADS1115_RATES:
            raise ADCConfigError(f"data rate must be one of {ADS1115_RATES} SPS, got {self.rate_sps!r}")

    @property
    def lsb_V(self) -> float:
        return self.fsr_V / 32768.0

    def word(self, start: bool = False) -> int:
        """The 16-bit config register value (``start`` sets OS to begin a single-shot conversion)."""
        w = (0b100 | self.channel) << 12
        w |= ADS1115_FSR.index(self.fsr_V) << 9
        w |= 0 if self.continuous else _MODE_SINGLE
        w |= ADS1115_RATES.index(self.rate_sps) << 5
        w |= _COMP_QUE_OFF
        if start:
            w |= _OS
        return w


def _signed16(hi: int, lo: int) -> int:
    v = (hi << 8) | lo
    return v - 0x10000 if v & 0x8000 else v


def open_smbus(bus_number: int = 1) -> Any:
    """``smbus2.SMBus(bus_number)``, with a clear message when smbus2 or /dev/i2c-N is missing."""
    try:
        import smbus2
    except ImportError as exc:
        raise HardwareUnavailable("smbus2 is not installed: pip install smbus2") from exc
    try:
        return smbus2.SMBus(bus_number)
    except (FileNotFoundError, PermissionError) as exc:
        raise HardwareUnavailable(
            f"cannot open /dev/i2c-{bus_number} ({exc}); on a Pi enable I2C (raspi-config → Interface "
            "Options → I2C, or dtparam=i2c_arm=on) and add the user to the i2c group; off a Pi use --sim"
        ) from exc


class ADS1115Driver:
    """One ADS1115 on an injectable bus.

    Args:
        bus: smbus2-compatible bus.
        config: the chip settings.
        use_rdwr: use ``i2c_rdwr`` (combined messages; reading the conversion register is then a
            single 2-byte read once the pointer is set) instead of SMBus block transfers.
    """

    def __init__(self, bus: Any, config: ADS1115Config = ADS1115Config(), use_rdwr: bool = False):
        self.bus = bus
        self.config = config
        self.use_rdwr = use_rdwr
        self._pointer: int | None = None
        self._msg: Any = None
        if use_rdwr:
            from smbus2 import i2c_msg

            self._msg = i2c_msg

    # --- register access (big-endian words) ---
    def write_register(self, reg: int, value: int) -> None:
        data = [(value >> 8) & 0xFF, value & 0xFF]
        if self.use_rdwr:
            self.bus.i2c_rdwr(self._msg.write(self.config.address, [reg] + data))
        else:
            self.bus.write_i2c_block_data(self.config.address, reg, data)
        self._pointer = reg

    def read_register(self, reg: int) -> int:
        """The raw 16-bit register value."""
        if self.use_rdwr:
            rd = self._msg.read(self.config.address, 2)
            if self._pointer == reg:
                self.bus.i2c_rdwr(rd)
            else:
                self.bus.i2c_rdwr(self._msg.write(self.config.address, [reg]), rd)
            hi, lo = list(rd)
        else:
            hi, lo = self.bus.read_i2c_block_data(self.config.address, reg, 2)
        self._pointer = reg
        return (hi << 8) | lo

    # --- the chip ---
    def configure(self) -> None:
        """Write the config register (in continuous mode conversions start at once)."""
        self.write_register(REG_CONFIG, self.config.word())
        if self.config.continuous:
            self._pointer = REG_CONFIG

    def enable_ready_pin(self) -> None:
        """ALERT/RDY as conversion-ready: Hi_thresh MSB 1, Lo_thresh MSB 0, comparator on (assert after 1)."""
        self.write_register(REG_HI_THRESH, 0x8000)
        self.write_register(REG_LO_THRESH, 0x0000)
        self.write_register(REG_CONFIG, self.config.word() & ~_COMP_QUE_OFF)

    def read_code(self) -> int:
        """The latest conversion as a signed code (−32768…32767)."""
        v = self.read_register(REG_CONVERSION)
        return _signed16(v >> 8, v & 0xFF)

    def read_volts(self) -> float:
        return self.read_code() * self.config.lsb_V

    def conversion_ready(self) -> bool:
        """True when no single-shot conversion is in progress (OS bit reads 1)."""
        return bool(self.read_register(REG_CONFIG) & _OS)

    def single_shot(self, timeout_s: float = 0.2) -> int:
        """Start one conversion, poll OS until it completes, and return its code."""
        if self.config.continuous:
            raise ADCConfigError("single_shot needs ADS1115Config(continuous=False)")
        self.write_register(REG_CONFIG, self.config.word(start=True))
        deadline = time.monotonic() + timeout_s
        time.sleep(0.8 / self.config.rate_sps)
        while not self.conversion_ready():
            if time.monotonic() > deadline:
                raise HardwareUnavailable(
                    f"ADS1115 at 0x{self.config.address:02X} did not finish a conversion in {timeout_s} s"
                )
            time.sleep(50e-6)
        return self.read_code()
