"""Recursive least squares with forgetting, bounded covariance and an excitation gate (for the STR).

For the linear regression y_k = φ_kᵀ·θ + e_k the update is (Åström & Wittenmark, *Adaptive
Control* 2nd ed., §2.2, eq. 2.21, with exponential forgetting λ):

    ε = y_k − φᵀθ,    K = P·φ/(λ + φᵀ·P·φ),    θ ← θ + K·ε,    P ← (P − K·φᵀ·P)/λ

Two safeguards of §11.2 ("conditional updating" and "covariance resetting/bounding"):

* the update is applied only when ``active`` (the caller's dead zone on small excitation, e.g.
  the plate is not moving) — otherwise forgetting would blow P up in the unexcited directions;
* P is kept symmetric and its trace bounded by ``trace_max`` (scaled down when it grows past it).

The arithmetic is written on tuples of scalars with an array namespace ``xp``, so the same code
runs in ``jax.jit`` (unrolled; n is 3–4 here) and on plain floats in the Pi loop.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from ..model.sensors import ADS1115, DEFAULT_SENSORS, SensorPair
from .compensation import PY

__all__ = ["RLSState", "rls_init", "rls_update", "reading_noise_rms", "motion_threshold"]


class RLSState(NamedTuple):
    """theta: estimate (tuple of n); P: covariance (tuple of n tuples of n)."""

    theta: tuple
    P: tuple


def rls_init(theta0: tuple, p0: tuple) -> RLSState:
    """Start from θ0 with a diagonal covariance diag(p0)."""
    n = len(theta0)
    P = tuple(tuple(p0[i] if i == j else 0.0 * p0[i] for j in range(n)) for i in range(n))
    return RLSState(tuple(theta0), P)


def rls_update(
    s: RLSState,
    phi: tuple,
    y: Any,
    lam: float = 1.0,
    trace_max: float = float("inf"),
    active: Any = True,
    xp: Any = PY,
) -> tuple[RLSState, Any]:
    """One RLS step; returns (new state, prior prediction error ε).  ``active`` False keeps θ, P."""
    n = len(phi)
    theta, P = s.theta, s.P
    pred = sum(phi[i] * theta[i] for i in range(n))
    eps = y - pred
    Pphi = tuple(sum(P[i][j] * phi[j] for j in range(n)) for i in range(n))
    den = lam + sum(phi[i] * Pphi[i] for i in range(n))
    K = tuple(Pphi[i] / den for i in range(n))
    theta1 = tuple(theta[i] + K[i] * eps for i in range(n))
    # P − K·(Pφ)ᵀ, symmetrised, over λ
    P1 = [[(P[i][j] - K[i] * Pphi[j]) / lam for j in range(n)] for i in range(n)]
    P1 = [[0.5 * (P1[i][j] + P1[j][i]) for j in range(n)] for i in range(n)]
    tr = sum(P1[i][i] for i in range(n))
    scale = xp.minimum(1.0, trace_max / xp.maximum(tr, 1e-300))
    theta_out = tuple(xp.where(active, theta1[i], theta[i]) for i in range(n))
    P_out = tuple(tuple(xp.where(active, P1[i][j] * scale, P[i][j]) for j in range(n)) for i in range(n))
    return RLSState(theta_out, P_out), eps


def reading_noise_rms(sensors: SensorPair = DEFAULT_SENSORS, adc: ADS1115 = ADS1115()) -> float:
    """RMS noise [rad] of the angle reading: the mean of both potentiometers' angles, each with the
    ADS1115's input noise and its quantisation (LSB²/12, uniform), independent per sensor.  At the
    defaults (190 µV at 860 SPS, 187.5 µV LSB, 4 V over 85°) about 0.0029°."""
    per = [math.sqrt(adc.noise_V ** 2 + adc.lsb_V ** 2 / 12.0) / abs(s.gain_V_per_rad)
           for s in (sensors.first, sensors.second)]
    return 0.5 * math.sqrt(per[0] ** 2 + per[1] ** 2)


def motion_threshold(sensors: SensorPair = DEFAULT_SENSORS, adc: ADS1115 = ADS1115(), k: float = 3.0) -> float:
    """Least change of the reading between two periods [rad] that counts as motion: ``k`` standard
    deviations of the difference of two independent readings, k·√2·σ_y (about 0.012° at the
    defaults).  A plate held by stiction shows |Δy| below it in 99.7 % of periods (k = 3), so an
    adaptation gated on it does not learn the noise of a stuck plate as motion (a fixed 0.002°,
    below the noise, let about 64 % of a stuck plate's periods through)."""
    return k * math.sqrt(2.0) * reading_noise_rms(sensors, adc)
