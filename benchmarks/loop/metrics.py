"""Tracking and actuator figures of one closed-loop run over a reference trace.

All angle figures in degrees, duty in percent.  Definitions:

* ``rms_deg``, ``max_deg``, ``p99_deg``: of the tracking error e = θ − r over the run (r: the
  reference the throttle task tracks, i.e. the ECU's α_ref after the setpoint gradient limit of
  :func:`mpc_throttle.control.setpoint.shape_reference`); ``rms_ecu_deg`` (set by the runner): the RMS of
  θ − α_ref against the raw ECU reference.
* ``outside_0p5_s``: time with |e| > 0.5° [s]; ``outside_0p5_pct`` the same as a share of the run.
* ``effort_rms_pct``: RMS of u; ``reversals_per_s``: sign changes of Δu larger than 1 % of duty
  per second (actuator and gear wear: a chattering law reverses hundreds of times a second).
* ``rms_settled_deg``, ``p99_settled_deg``: the same over the *settled* samples only — those
  where the reference moved less than 1° over the preceding 150 ms: the precision that friction and
  limp-home compensation, and adaptation, are about (the plain RMS is dominated by how the ramps
  of the shaped reference are followed; against the raw ECU reference, which jumps by tens of
  degrees in one 10 ms period, by physics alone).
* ``lh_crossings``: reference crossings of the limp-home region, and ``lh_crossings_ok``: those
  after which the plate was within 0.5° of the reference within ``lh_window_s`` (a crossing means
  working against the steep limp-home step of spec eq. 6).
"""

from __future__ import annotations

import math

import numpy as np

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["tracking_metrics", "settled_mask", "busiest_window", "METRIC_UNITS"]

METRIC_UNITS = {
    "rms_deg": "°",
    "rms_ecu_deg": "°",
    "max_deg": "°",
    "p99_deg": "°",
    "rms_settled_deg": "°",
    "p99_settled_deg": "°",
    "settled_pct": "%",
    "outside_0p5_s": "s",
    "outside_0p5_pct": "%",
    "effort_rms_pct": "%",
    "reversals_per_s": "1/s",
    "lh_crossings": "",
    "lh_crossings_ok": "",
}


def _reversals(u: np.ndarray, threshold: float = 1.0) -> int:
    du = np.diff(u)
    du = du[np.abs(du) > threshold]
    return int(np.count_nonzero(np.diff(np.sign(du)) != 0))


def settled_mask(r: np.ndarray, dt: float, window_s: float = 0.15, tol: float = math.radians(1.0)) -> np.ndarray:
    """True where the reference spanned less than ``tol`` over the preceding ``window_s``."""
    from numpy.lib.stride_tricks import sliding_window_view

    w = max(int(round(window_s / dt)), 1)
    padded = np.concatenate([np.full(w - 1, r[0]), r])
    win = sliding_window_view(padded, w)
    return (win.max(axis=1) - win.min(axis=1)) < tol


def busiest_window(r: np.ndarray, seconds: float, dt: float) -> slice:
    """The stretch of ``seconds`` in which the reference moves most (sum of |Δr|)."""
    win = min(max(int(round(seconds / dt)), 1), len(r))
    act = np.abs(np.diff(r, prepend=r[0]))
    k = int(np.argmax(np.convolve(act, np.ones(win), mode="valid"))) if len(r) > win else 0
    return slice(k, k + win)


def _limp_home_crossings(p: ThrottleParams, r: np.ndarray, theta: np.ndarray, dt: float,
                         window_s: float) -> tuple[int, int]:
    lo, hi = float(p.theta_lh_minus), float(p.theta_lh_plus)
    side = np.where(r < lo, -1, np.where(r > hi, 1, 0))
    idx = np.nonzero(side != 0)[0]
    if idx.size < 2:
        return 0, 0
    s = side[idx]
    changes = idx[1:][s[1:] != s[:-1]]  # first sample on the other side
    win = max(int(round(window_s / dt)), 1)
    ok = 0
    for k in changes:
        seg = np.abs(theta[k:k + win] - r[k:k + win])
        if seg.size and np.any(seg < math.radians(0.5)):
            ok += 1
    return int(changes.size), ok


def tracking_metrics(r: np.ndarray, theta: np.ndarray, u: np.ndarray, p: ThrottleParams,
                     dt: float = CONTROL_PERIOD_S, lh_window_s: float = 0.3, skip_s: float = 0.0) -> dict[str, float]:
    """The figures above for one run (r, θ in rad, u in %); ``skip_s`` leaves out a start-up."""
    k0 = int(round(skip_s / dt))
    r, theta, u = (np.asarray(a, dtype=float)[k0:] for a in (r, theta, u))
    e = np.degrees(theta - r)
    ae = np.abs(e)
    T = len(e) * dt
    outside = float(np.count_nonzero(ae > 0.5) * dt)
    crossings, ok = _limp_home_crossings(p, r, theta, dt, lh_window_s)
    settled = settled_mask(r, dt)
    es = e[settled] if settled.any() else np.zeros(1)
    return {
        "rms_deg": float(np.sqrt(np.mean(e**2))),
        "rms_settled_deg": float(np.sqrt(np.mean(es**2))),
        "p99_settled_deg": float(np.percentile(np.abs(es), 99)),
        "settled_pct": 100.0 * float(np.mean(settled)),
        "max_deg": float(ae.max()),
        "p99_deg": float(np.percentile(ae, 99)),
        "outside_0p5_s": outside,
        "outside_0p5_pct": 100.0 * outside / T,
        "effort_rms_pct": float(np.sqrt(np.mean(u**2))),
        "reversals_per_s": _reversals(u) / T,
        "lh_crossings": crossings,
        "lh_crossings_ok": ok,
    }
