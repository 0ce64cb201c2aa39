"""Screening a log for samples no throttle can produce: glitches, spikes and held (frozen) readings.

Every estimator screens its log first and treats what it rejects as gaps (:meth:`.logs.Log.segments`),
so a corrupted stretch costs its samples and no more.  The thresholds come from the log's own noise
(:func:`.regressors.noise_sigma`) and from the physics of the prior, never from a fixed number:

* **Outside the travel**: an angle beyond the end stops by more than ``k_sigma``·σ plus
  ``stop_margin`` (the spread of stop positions between units and of their calibration) cannot be
  a plate angle — e.g. a +1e6° glitch of a broken ADC read.
* **Spikes**: the deviation of a sample from the median of its ±``half`` neighbours.  On a plate
  moving one way the median *is* the centre sample (a monotone sequence), so only a reversal
  separates them, by at most a_max·(half·dt)², a_max = ``accel_margin``·(100 % + the largest spring
  and friction torque over K)/(J/K), the largest acceleration the motor and springs can give the
  prior's throttle (the margin covers a J/K lower than the prior's).  A sample further than that
  plus ``k_sigma`` noise deviations from its neighbours is a spike.
* **Held readings**: a run of identical angle readings.  With noise, consecutive readings agree by
  chance with a probability p that the log itself shows (the share of equal neighbours outside
  long runs); a run of L equal readings then occurs about N·p^(L−1) times in N samples.  Runs
  longer than the length whose expected chance count is ``held_false_alarm`` are a frozen reading
  (an ADC that stopped converting, a dropped link that repeats the last value).  A noise-free
  sensor (p → 1) cannot be screened this way, and then nothing is rejected.

Smaller in-travel glitches are left to the estimators' robust losses (Huber IRLS, innovation
gating), whose thresholds come from the same measured noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpc_throttle.model.params import ThrottleParams

from .logs import Log, LogError, describe_samples
from .regressors import noise_sigma

__all__ = ["ScreenSettings", "Screening", "screen_log", "max_acceleration", "usable_segments", "pieces"]


@dataclass(frozen=True)
class ScreenSettings:
    """Thresholds of the screen (see the module docstring).

    Attributes:
        k_sigma: noise deviations a sample must be off to be rejected [-].
        stop_margin: allowance beyond the prior's end stops [rad].
        accel_margin: factor on the prior's largest acceleration [-].
        half: half-width of the spike detector's median [samples].
        held_false_alarm: expected number of chance runs of equal readings rejected per log [-].
        held_min: shortest run of equal readings that can be rejected [samples].
    """

    k_sigma: float = 6.0
    stop_margin: float = math.radians(1.0)
    accel_margin: float = 2.0
    half: int = 2
    held_false_alarm: float = 1e-3
    held_min: int = 5


@dataclass(frozen=True)
class Screening:
    """What :func:`screen_log` found.

    Attributes:
        log: the log with every rejected sample marked as a gap.
        outside, spikes, held: sample numbers rejected by each rule.
        sigma: the angle noise measured from the log [rad].
        held_run: the shortest run of equal readings treated as held [samples] (0: none can be).
    """

    log: Log
    outside: np.ndarray
    spikes: np.ndarray
    held: np.ndarray
    sigma: float
    held_run: int

    @property
    def rejected(self) -> np.ndarray:
        return np.unique(np.concatenate([self.outside, self.spikes, self.held])).astype(int)

    def describe(self) -> str:
        """One line per rule that rejected samples ('' when the log is clean)."""
        t = self.log.time_s
        out = []
        if self.outside.size:
            out.append(f"rejected as outside the travel: {describe_samples(self.outside, t)}")
        if self.spikes.size:
            out.append(f"rejected as spikes: {describe_samples(self.spikes, t)}")
        if self.held.size:
            out.append(f"rejected as a held (frozen) reading, runs of ≥ {self.held_run} equal angles: "
                       f"{describe_samples(self.held, t)}")
        return "\n".join(out)

    def summary(self) -> dict:
        return {"rejected_outside": int(self.outside.size), "rejected_spikes": int(self.spikes.size),
                "rejected_held": int(self.held.size), "screen_sigma_deg": math.degrees(self.sigma),
                "screen": self.describe()}


def max_acceleration(p: ThrottleParams) -> float:
    """The largest |θ''| [rad/s²] full duty, the springs and friction can give the plate."""
    n = p.normalised()
    spring = max(n.m_lh_plus_K + n.k_plus_K * max(float(p.theta_max - p.theta_lh_plus), 0.0),
                 n.m_lh_minus_K + n.k_minus_K * max(float(p.theta_lh_minus - p.theta_min), 0.0))
    return float((100.0 + spring + n.T_c_K) / max(n.J_K, 1e-9))


def _runs_of_equal(theta: np.ndarray) -> list[tuple[int, int]]:
    """(start, length) of every run of ≥ 2 identical finite consecutive readings."""
    eq = np.zeros(theta.size, dtype=bool)
    eq[1:] = (theta[1:] == theta[:-1]) & np.isfinite(theta[1:])
    runs = []
    i = 1
    n = theta.size
    while i < n:
        if eq[i]:
            j = i
            while j + 1 < n and eq[j + 1]:
                j += 1
            runs.append((i - 1, j - i + 2))
            i = j + 1
        else:
            i += 1
    return runs


def _held(theta: np.ndarray, s: ScreenSettings) -> tuple[np.ndarray, int]:
    finite_pairs = int(np.sum(np.isfinite(theta[1:]) & np.isfinite(theta[:-1])))
    runs = _runs_of_equal(theta)
    if finite_pairs < 10 or not runs:
        return np.zeros(0, dtype=int), 0
    limit = math.inf
    for _ in range(4):  # p from the pairs outside the runs already judged held
        short = [L for _, L in runs if L < limit]
        long_pairs = sum(L - 1 for _, L in runs if L >= limit)
        p = sum(L - 1 for L in short) / max(finite_pairs - long_pairs, 1)
        if not 0.0 < p < 1.0:
            return np.zeros(0, dtype=int), 0
        new = max(s.held_min, 1 + math.ceil(math.log(s.held_false_alarm / finite_pairs) / math.log(p)))
        if new == limit:
            break
        limit = new
    idx = [np.arange(a, a + L) for a, L in runs if L >= limit]
    return (np.concatenate(idx) if idx else np.zeros(0, dtype=int)), int(limit)


def screen_log(log: Log, prior: ThrottleParams, settings: ScreenSettings = ScreenSettings()) -> Screening:
    """Reject glitches, spikes and held readings (see the module docstring); returns a :class:`Screening`."""
    s = settings
    th = log.theta_rad.copy()
    dt = log.dt
    # 1. outside the travel (σ from the raw log: the MAD of third differences ignores a few glitches)
    sig0 = noise_sigma(th[np.isfinite(th)])
    lo = float(prior.theta_min) - s.stop_margin - s.k_sigma * sig0
    hi = float(prior.theta_max) + s.stop_margin + s.k_sigma * sig0
    outside = np.flatnonzero(np.isfinite(th) & ((th < lo) | (th > hi)))
    th[outside] = np.nan
    # 2. held readings
    held, run = _held(th, s)
    th[held] = np.nan
    # 3. spikes against the median of the neighbours, with the noise of what is left
    fin = np.isfinite(th)
    sig = noise_sigma(_finite_runs_concat(th))
    h = int(s.half)
    spikes = np.zeros(0, dtype=int)
    if th.size > 2 * h + 1:
        win = np.lib.stride_tricks.sliding_window_view(th, 2 * h + 1)
        full = np.all(np.isfinite(win), axis=1)
        med = np.full(th.size, np.nan)
        med[h: th.size - h] = np.where(full, np.median(np.where(full[:, None], win, 0.0), axis=1), np.nan)
        # white noise: a sample minus the median of 2h+1 has std ≈ σ·√(1 + π/(2(2h+1)))
        noise = s.k_sigma * sig * math.sqrt(1.0 + math.pi / (2 * (2 * h + 1)))
        bound = noise + s.accel_margin * max_acceleration(prior) * (h * dt) ** 2
        dev = np.abs(th - med)
        spikes = np.flatnonzero(fin & np.isfinite(med) & (dev > bound))
    mask = np.zeros(len(log), dtype=bool)
    mask[outside] = True
    mask[held] = True
    mask[spikes] = True
    out = log.with_gaps(mask) if mask.any() else log
    if (~out.gaps).sum() < 3:
        raise LogError(f"after screening, fewer than 3 usable samples are left of {len(log)}: "
                       + Screening(out, outside, spikes, held, sig, run).describe().replace("\n", "; "))
    return Screening(out, outside.astype(int), spikes.astype(int), held.astype(int), sig, run)


def _finite_runs_concat(th: np.ndarray) -> np.ndarray:
    """The finite samples, with NaN between runs so that differences never span a gap."""
    fin = np.isfinite(th)
    if fin.all():
        return th
    d3 = []
    for seg in np.split(th, np.flatnonzero(np.diff(fin.astype(int)) != 0) + 1):
        if seg.size and np.isfinite(seg[0]):
            d3.append(seg)
    # noise_sigma works on third differences; stitch the pieces with offsets removed so that a
    # jump across a gap is one outlier among many (the MAD ignores it)
    return np.concatenate([seg - seg[0] for seg in d3]) if d3 else np.zeros(0)


def usable_segments(log: Log, prior: ThrottleParams, min_samples: int, what: str,
                    settings: ScreenSettings = ScreenSettings()) -> tuple[list[Log], Screening]:
    """Screen the log, then cut it into its gap-free, uniformly sampled pieces of ≥ ``min_samples``.

    Raises :class:`.logs.LogError` naming the gaps and the rejected samples when no piece is left.
    """
    sc = screen_log(log, prior, settings)
    segs = sc.log.segments(min_samples)
    if not segs:
        why = sc.describe().replace("\n", "; ")
        try:
            sc.log.require_segments(min_samples, what)
        except LogError as exc:
            raise LogError(f"{exc}" + (f" ({why})" if why else "")) from None
    return segs, sc


def pieces(segs: list[Log]) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """(θ [rad], u [%], first sample number) of each piece, for :func:`.regressors.build_regression_pieces`."""
    return [(s.theta_rad, s.u_pct, int(s.extra["sample"][0])) for s in segs]
