"""Angle sensors: two potentiometers read by an ADS1115, and their calibration.

* Potentiometer: V = V_offset + gain·θ [V] (spec §3.1: from its offset at the closed stop to about
  5 V when open; offsets differ per sensor and per throttle, the second may have the opposite
  slope — production throttles use a complementary pair so that a short shows as disagreement).
* ADS1115 (TI datasheet SBAS444): 16-bit two's complement over ±FSR; at ±6.144 V one LSB is
  6.144/2¹⁵ = 187.5 µV.  Noise: ~190 µV RMS at 860 SPS (DESIGN.md); at lower data rates the
  sinc filter averages longer, and we assume white noise, so RMS ∝ √rate (≈141 µV at 475 SPS).
* Conversion age: in continuous mode the register holds the last *completed* conversion, which
  averaged the input over the conversion period T = 1/rate.  Read at a random phase, the sample is
  between T/2 and 3T/2 old (mean T): 1.16 ms at 860 SPS, 2.11 ms at 475 SPS — at 475 SPS a
  2 ms loop sometimes reads the same conversion twice.
* Calibration: drive to the closed and open stops, average each sensor's voltage there, and solve
  the two-point line per sensor; the angle estimate is the mean of both sensors' angles.

The functions work on NumPy arrays (noise from a seeded ``numpy.random.Generator``); the JAX
closed loop uses :func:`measure_angle` with a JAX key through ``xp=jax.numpy``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "ADS1115_RATES",
    "ADS1115_FSR",
    "Potentiometer",
    "SensorPair",
    "ADS1115",
    "Calibration",
    "conversion_age",
    "DEFAULT_SENSORS",
    "SensorError",
    "measure_angle",
]

#: Data rates the ADS1115 offers [samples/s] (datasheet Table 8, DR bits 000…111).
ADS1115_RATES = (8, 16, 32, 64, 128, 250, 475, 860)
#: Full-scale ranges [V] (PGA bits 000…101).
ADS1115_FSR = (6.144, 4.096, 2.048, 1.024, 0.512, 0.256)
_NOISE_860 = 190e-6  # V RMS at ±6.144 V, 860 SPS


class SensorError(ValueError):
    """A sensor setting that the hardware does not have."""


@dataclass(frozen=True)
class Potentiometer:
    """One angle potentiometer: V = offset_V + gain_V_per_rad·θ."""

    offset_V: float
    gain_V_per_rad: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.offset_V) and math.isfinite(self.gain_V_per_rad)):
            raise SensorError(f"potentiometer offset and gain must be finite, got {self}")
        if self.gain_V_per_rad == 0:
            raise SensorError("potentiometer gain must be non-zero V/rad")

    def volts(self, theta: Any) -> Any:
        return self.offset_V + self.gain_V_per_rad * theta


@dataclass(frozen=True)
class SensorPair:
    """The two potentiometers of one throttle."""

    first: Potentiometer
    second: Potentiometer

    @classmethod
    def typical(cls, travel_rad: float = math.radians(85.0), opposite: bool = True) -> SensorPair:
        """0.5 V → 4.5 V over the travel; the second sensor 4.6 V → 0.6 V when ``opposite``."""
        g = 4.0 / travel_rad
        second = Potentiometer(4.6, -g) if opposite else Potentiometer(0.6, g)
        return cls(Potentiometer(0.5, g), second)

    def volts(self, theta: Any, xp: Any = np) -> Any:
        """Both sensor voltages, shape (..., 2)."""
        return xp.stack([self.first.volts(theta), self.second.volts(theta)], axis=-1)


DEFAULT_SENSORS = SensorPair.typical()


def _check_rate(rate_sps: int) -> None:
    if rate_sps not in ADS1115_RATES:
        raise SensorError(f"ADS1115 data rate must be one of {ADS1115_RATES} SPS, got {rate_sps!r}")


def conversion_age(rate_sps: int) -> tuple[float, float, float]:
    """(min, mean, max) age [s] of a continuous-mode conversion read at a random phase."""
    _check_rate(rate_sps)
    T = 1.0 / rate_sps
    return 0.5 * T, T, 1.5 * T


@dataclass(frozen=True)
class ADS1115:
    """Quantisation, range and noise of an ADS1115 channel.

    Attributes:
        rate_sps: data rate (one of :data:`ADS1115_RATES`), default 860.
        fsr_V: full-scale range (one of :data:`ADS1115_FSR`), default ±6.144 V.
        noise_rms_V: input-referred noise; ``None`` = 190 µV·√(rate/860), scaled with the range.
    """

    rate_sps: int = 860
    fsr_V: float = 6.144
    noise_rms_V: float | None = None

    def __post_init__(self) -> None:
        _check_rate(self.rate_sps)
        if self.fsr_V not in ADS1115_FSR:
            raise SensorError(f"ADS1115 range must be one of ±{ADS1115_FSR} V, got {self.fsr_V!r}")

    @property
    def lsb_V(self) -> float:
        """One code step [V]: FSR/2¹⁵ (187.5 µV at ±6.144 V)."""
        return self.fsr_V / 32768.0

    @property
    def noise_V(self) -> float:
        if self.noise_rms_V is not None:
            return self.noise_rms_V
        return _NOISE_860 * math.sqrt(self.rate_sps / 860.0) * max(self.fsr_V / 6.144, 1e-3)

    def codes(self, volts: Any, noise: Any = 0.0, xp: Any = np) -> Any:
        """Signed 16-bit output codes for input voltages plus a noise sample [V]."""
        c = xp.round((volts + noise) / self.lsb_V)
        return xp.clip(c, -32768, 32767)

    def read(self, volts: Any, rng: np.random.Generator | None = None) -> np.ndarray:
        """Quantised voltages [V] with seeded noise (no noise when ``rng`` is None)."""
        v = np.asarray(volts, dtype=float)
        noise = 0.0 if rng is None else rng.normal(0.0, self.noise_V, size=v.shape)
        return self.codes(v, noise) * self.lsb_V


@dataclass(frozen=True)
class Calibration:
    """Per-sensor line θ = (V − offset)/gain, as measured at the stops."""

    offset1_V: float
    gain1_V_per_rad: float
    offset2_V: float
    gain2_V_per_rad: float

    @classmethod
    def from_stops(
        cls,
        v_closed: tuple[float, float],
        v_open: tuple[float, float],
        theta_closed: float,
        theta_open: float,
    ) -> Calibration:
        """Two-point calibration from both sensors' mean voltages at the two stops [V, rad]."""
        span = theta_open - theta_closed
        if not span > 0:
            raise SensorError(
                f"the open stop ({theta_open!r} rad) must be above the closed one ({theta_closed!r} rad)"
            )
        gains = [(vo - vc) / span for vc, vo in zip(v_closed, v_open)]
        for i, g in enumerate(gains, start=1):
            if abs(g) < 1e-3:
                raise SensorError(
                    f"sensor {i} barely changes between the stops ({v_closed[i - 1]:.4f} V closed, "
                    f"{v_open[i - 1]:.4f} V open): is it connected, and did the plate move?"
                )
        offsets = [vc - g * theta_closed for vc, g in zip(v_closed, gains)]
        return cls(offsets[0], gains[0], offsets[1], gains[1])

    @classmethod
    def of(cls, sensors: SensorPair) -> Calibration:
        """The ideal calibration of a known sensor pair."""
        return cls(
            sensors.first.offset_V,
            sensors.first.gain_V_per_rad,
            sensors.second.offset_V,
            sensors.second.gain_V_per_rad,
        )

    def angles(self, volts: Any) -> Any:
        """Both sensors' angle estimates [rad] from volts of shape (..., 2)."""
        v = volts
        a1 = (v[..., 0] - self.offset1_V) / self.gain1_V_per_rad
        a2 = (v[..., 1] - self.offset2_V) / self.gain2_V_per_rad
        return a1, a2

    def angle(self, volts: Any) -> Any:
        """The mean of both sensors' angles [rad]."""
        a1, a2 = self.angles(volts)
        return 0.5 * (a1 + a2)


def measure_angle(
    theta: Any,
    noise: Any,
    sensors: SensorPair = DEFAULT_SENSORS,
    adc: ADS1115 = ADS1115(),
    calibration: Calibration | None = None,
    xp: Any = np,
) -> Any:
    """The measured angle [rad]: θ → both potentiometers → ADS1115 codes → calibrated mean.

    ``noise`` is standard-normal of shape (..., 2) (scaled here by the ADC's RMS noise), or 0.
    """
    cal = Calibration.of(sensors) if calibration is None else calibration
    v = sensors.volts(theta, xp)
    vq = adc.codes(v, noise * adc.noise_V, xp) * adc.lsb_V
    return cal.angle(vq)
