"""Driveability: how the car driven through a real throttle loop differs from the ideal-throttle car.

Both runs drive the same cycle (spec §1.1: "like driving a normal car"); the driver closes the
loop on speed, so speed differences stay small for any sound throttle loop.  What a calibration
engineer looks at is the engine torque the driver feels at pedal changes:

* ``torque_rms_nm``, ``torque_max_nm``: RMS and max |T_e − T_e,ideal| over the run [N·m];
* tip-ins and tip-outs: instants where the ideal run's torque rises (falls) by more than
  :data:`TIP_FRACTION` of its peak within :data:`TIP_WINDOW_S`, at least :data:`TIP_HOLD_S`
  apart.  For each, with T0 the ideal torque at the event and T1 its level :data:`TIP_HOLD_S`
  later: the **response delay** is the time the coupled torque needs to cross the half-way level
  (T0 + T1)/2 minus the time the ideal torque needs (a 2 ms throttle loop adds a few ms, a slow
  one tens); the **overshoot** is the largest excess of the coupled torque over the ideal in the
  direction of the change during the following :data:`TIP_HOLD_S` [N·m].  Means over the
  events: ``tipin_delay_ms``, ``tipin_overshoot_nm``, ``tipout_delay_ms``,
  ``tipout_overshoot_nm``, with the counts ``tipins``, ``tipouts``;
* ``speed_rms_kmh``, ``speed_max_kmh``: RMS and max |v − v_ideal| [km/h];
* ``band_ideal``, ``band_coupled``: the share of time inside the cycle's ±2 km/h, ±1 s tolerance
  band, for each run.

The thresholds are physical, not fitted: a tip is a torque change of a tenth of what the engine
gave over the cycle within the 0.2 s of a pedal stab, and 0.5 s is longer than the manifold's
filling time constant (20–100 ms) and the driver's reaction, so both runs have settled.
"""

from __future__ import annotations

import math

import numpy as np

from benchmarks.vehicle.cycles import DriveCycle, tolerance_band

__all__ = ["drive_figures", "tip_events", "TIP_FRACTION", "TIP_WINDOW_S", "TIP_HOLD_S", "DRIVE_UNITS"]

TIP_FRACTION = 0.1  #: a tip changes the ideal torque by this share of its peak over the run
TIP_WINDOW_S = 0.2  #: ... within this time [s] (a pedal stab)
TIP_HOLD_S = 0.5  #: settled level after, minimum spacing of tips, and the window of the figures [s]

DRIVE_UNITS = {
    "speed_rms_kmh": "km/h", "speed_max_kmh": "km/h", "torque_rms_nm": "N·m", "torque_max_nm": "N·m",
    "tipins": "", "tipin_delay_ms": "ms", "tipin_overshoot_nm": "N·m",
    "tipouts": "", "tipout_delay_ms": "ms", "tipout_overshoot_nm": "N·m",
    "band_ideal": "share", "band_coupled": "share", "theta_rms_deg": "°",
}


def tip_events(T_ideal: np.ndarray, rate_hz: float) -> list[tuple[int, int]]:
    """(sample index, +1 tip-in / −1 tip-out) of the ideal torque trace T_ideal [N·m] at rate_hz."""
    T = np.asarray(T_ideal, dtype=float)
    w, hold = max(int(round(TIP_WINDOW_S * rate_hz)), 1), max(int(round(TIP_HOLD_S * rate_hz)), 1)
    if T.size <= w + hold:
        return []
    dT = TIP_FRACTION * float(np.max(np.abs(T)))
    if dT <= 0:
        return []
    rise = T[w:] - T[:-w]
    events, k = [], 0
    last = -hold
    for k in np.nonzero(np.abs(rise) > dT)[0]:
        if k - last >= hold and k + hold < T.size:
            events.append((int(k), 1 if rise[k] > 0 else -1))
            last = k
    return events


def _first_cross(x: np.ndarray, level: float, d: int) -> float:
    idx = np.nonzero(d * (x - level) >= 0)[0]
    return float(idx[0]) if idx.size else math.nan


def drive_figures(c: DriveCycle, t: np.ndarray, ideal: dict[str, np.ndarray], run: dict[str, np.ndarray],
                  rate_hz: float) -> dict[str, float]:
    """The figures of the module doc for one coupled run against the ideal run of the same cycle.

    ``ideal``/``run`` hold ``speed`` [m/s] and ``T_e`` [N·m] at the model rate ``rate_hz`` [Hz] on
    the times ``t`` [s].
    """
    v_i, v_c = np.asarray(ideal["speed"], float), np.asarray(run["speed"], float)
    T_i, T_c = np.asarray(ideal["T_e"], float), np.asarray(run["T_e"], float)
    if not (v_i.shape == v_c.shape == T_i.shape == T_c.shape == np.shape(t)):
        raise ValueError(f"drive_figures needs both runs on the same {np.shape(t)} samples, got speed "
                         f"{v_i.shape}/{v_c.shape} and torque {T_i.shape}/{T_c.shape}")
    dv = (v_c - v_i) * 3.6
    dT = T_c - T_i
    lo, hi = tolerance_band(c, t)

    def inside(v):
        return float(np.mean((v >= lo - 1e-9) & (v <= hi + 1e-9)))

    hold = max(int(round(TIP_HOLD_S * rate_hz)), 1)
    per = {1: ([], []), -1: ([], [])}
    for k, d in tip_events(T_i, rate_hz):
        T0, T1 = T_i[k], T_i[k + hold]
        half = 0.5 * (T0 + T1)
        seg_i, seg_c = T_i[k:k + hold + 1], T_c[k:k + hold + 1]
        delay = (_first_cross(seg_c, half, d) - _first_cross(seg_i, half, d)) / rate_hz
        per[d][0].append(1e3 * delay)
        per[d][1].append(max(float(np.max(d * (seg_c - seg_i))), 0.0))

    def mean(v):
        v = [x for x in v if math.isfinite(x)]
        return float(np.mean(v)) if v else math.nan

    return {
        "speed_rms_kmh": float(np.sqrt(np.mean(dv**2))),
        "speed_max_kmh": float(np.max(np.abs(dv))),
        "torque_rms_nm": float(np.sqrt(np.mean(dT**2))),
        "torque_max_nm": float(np.max(np.abs(dT))),
        "tipins": len(per[1][0]),
        "tipin_delay_ms": mean(per[1][0]),
        "tipin_overshoot_nm": mean(per[1][1]),
        "tipouts": len(per[-1][0]),
        "tipout_delay_ms": mean(per[-1][0]),
        "tipout_overshoot_nm": mean(per[-1][1]),
        "band_ideal": inside(v_i),
        "band_coupled": inside(v_c),
    }
