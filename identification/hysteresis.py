"""The hysteresis method of spec ch. 4 (Figure 11, eq. 8–10), robust to a sweep that is not slow.

From a slow triangular sweep of u (open loop), each sample where the plate moves is put into one
of six regions — ramp up / ramp down × below / during / over limp-home — and a straight line
u = α + β·θ is fitted to each region.  Then (spec ch. 4):

* k+ and k- are the slopes of the "over" and "below" lines (up and down averaged);
* A3, B3 are the up and down "over" lines extrapolated to θ_lh+, A2, B2 the "below" lines at θ_lh-:
  m_lh+/K = (A3 + B3)/2 (eq. 8) and m_lh-/K = −(A2 + B2)/2 (eq. 9, with our sign convention that
  the spring torque at θ_lh- is −m_lh-);
* T_c/K is half the gap between the up and down lines, (A3 − B3)/2 and (A2 − B2)/2 averaged;
* θ_lh+ and θ_lh- are where the "during" lines meet the "over" and "below" lines (up and down
  averaged), and θ_lh = (θ_lh+ + θ_lh-)/2 (eq. 10).

**Why the velocity and acceleration terms are in the line fits.**  The quasi-static picture
assumes that a moving sample sits on the static branch u = (T_s(θ) ± T_c)/K.  For real throttles
it does not above and below limp-home: the spring there is soft (k+/K ≈ 2.8 %/rad for the ``new``
preset), so the plate's time constant K_fv/k ≈ 1.2 s is longer than the time a ±40 %/20 s sweep
needs to cross the whole upper region (≈ 0.45 s), and the samples lag the branch by K_fv·ω/K of
several percent.  Each region's line is therefore fitted jointly with the dynamic terms of the
equation of motion, common to all six regions:

    u = α_r + β_r·θ + (K_fv/K)·θ' + (J/K)·θ''          (r = region of the sample)

with θ' and θ'' moved onto a modulating kernel (:mod:`.regressors`: no numerical differentiation
of noise).  This is still the spec's method — six lines, their intersections and A2/B2/A3/B3 —
on dynamics-corrected samples; as by-products it gives K_fv/K and J/K.  ``dynamic=False`` gives
the plain quasi-static variant (only samples slower than ``omega_static``), for slow sweeps.

Noise: motion is told from rest by a least-squares slope over a window sized from the angle noise
measured in the log and the slowest slide of the sweep (through the steep limp-home band), so a
noisy sensor widens the window instead of hiding the band; the θ' column is bias-compensated for
that noise (errors in variables).  When the noise is too high for the sweep, the error says so with
the measured noise, the band speed and the window it would need.

**The reported figures come from a joint fit** (:func:`_joint_fit`, ``HysteresisSettings.joint``):
eq. 5–7 with the continuous piecewise-linear spring of eq. 6 on every sliding sample, the edges as
parameters, started from the six lines' edges.  The six lines leave k-/K biased by 2–3 % even
without noise (below limp-home a ±40 % sweep gives only short transients, whose lines take up the
error of J/K); continuity at the edges ties k-/K to the band instead, which makes it sensitive to
the edge positions, so the angle noise is treated as errors in variables there (effective-variance
weights, the noise Gram subtracted, noise-corrected hinges).  ``diagnostics["six_line"]`` keeps the
six lines' figures.

Robustness: stuck samples are never used (the plate must slide one way through the kernel
window), samples within ``kink_margin`` of an edge are left out of the line fits (they belong to
neither line), Huber IRLS downweights outliers, and the classification is iterated with the edges
it produces, starting from a grid search of a continuous piecewise-linear spring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import preset

from .logs import Log
from .regressors import (
    NAMES,
    Regression,
    RegressionError,
    build_regression_pieces,
    noise_sigma,
    slope_noise,
    spring_columns,
)
from .result import IdentResult, normalised_from
from .screen import pieces, usable_segments

__all__ = ["HysteresisSettings", "HysteresisFit", "fit_hysteresis", "REGIONS", "plot_hysteresis"]

#: The six regions of spec Figure 11 (direction, place).
REGIONS = ("up_below", "up_during", "up_over", "down_below", "down_during", "down_over")
_DEG = math.pi / 180.0


@dataclass(frozen=True)
class HysteresisSettings:
    """Settings of the hysteresis method.

    Attributes:
        M: kernel half-width [samples] (25 ↔ ±50 ms at 500 Hz: a sweep is slow, so a wide kernel).
        dynamic: include K_fv/K·θ' and J/K·θ'' in the line fits (see the module docstring).
        omega_static: with ``dynamic=False``, only samples slower than this are used [rad/s].
        kink_margin: samples closer than this to θ_lh± are left out of the line fits [rad].
        huber: Huber threshold in residual scales [-].
        iterations: classification passes [-].
        min_rows: rows a region needs for its line [-].
        joint: report the joint fit of the continuous spring (eq. 6) with the edges as parameters
            on every sliding sample (the six lines give its start); ``False``: the six lines' figures.
        joint_M: kernel half-width of the joint fit [samples] (40 ↔ ±80 ms: its windows may cross
            an edge, so it can be wider than ``M``, and the θ'' noise falls as M^-2.5; 25 and 40
            were compared on fleet throttles, docs/identification.md).
    """

    M: int = 25
    dynamic: bool = True
    omega_static: float = 0.05
    kink_margin: float = 0.3 * _DEG
    huber: float = 2.5
    iterations: int = 8
    min_rows: int = 15
    joint: bool = True
    joint_M: int = 40


@dataclass(frozen=True)
class HysteresisFit:
    """The fitted lines u = α + β·θ [%, %/rad] per region, and the points of spec Figure 11."""

    lines: dict[str, tuple[float, float]]
    theta_lh_minus: float
    theta_lh_plus: float
    A2: float
    B2: float
    A3: float
    B3: float
    K_fv_K: float
    J_K: float
    rows: dict[str, int]


@dataclass(frozen=True)
class _DetectorPlan:
    """How motion is told from rest in this log (all derived from the log and the prior).

    The slowest slide of a sweep is through the limp-home band, where the spring is steep: the
    plate follows the ramp at ω_band = u̇·(θ_lh+ − θ_lh-)/((m_lh+ + m_lh-)/K).  The least-squares
    slope over ±span samples has std σ/(dt·√Σj²) for white angle noise σ (measured from the log);
    the span is the shortest (≥ M) whose 6σ threshold is a third of ω_band, so that the band's
    samples clear it with margin even if the true band is half as wide as the prior's.
    """

    sigma: float          # measured angle noise [rad]
    span: int             # detector half-width [samples]
    omega_min: float      # motion threshold [rad/s]
    omega_band: float     # expected slide speed through the band [rad/s]
    band_s: float         # time the plate spends in the band per crossing [s]
    width: float          # the prior's band width the speed was computed for [rad]
    noise_limited: bool   # the span the noise asks for does not fit in the band crossing
    prior_upper: float = math.inf  # the prior's upper limp-home edge [rad]


def _detector_plan(log: Log, pr: ThrottleParams, s: HysteresisSettings, dt: float) -> _DetectorPlan:
    sig = noise_sigma(log.theta_rad)
    du = np.abs(np.diff(log.u_pct))
    du = du[du > 0]
    rate = float(np.median(du)) / dt if du.size else 0.0  # sweep rate [%/s]
    width = max(float(pr.theta_lh_plus - pr.theta_lh_minus), 1e-3)
    step = max(float((pr.m_lh_plus + pr.m_lh_minus) / pr.K), 1e-6)
    omega_band = max(rate * width / step, 1e-6)
    band_s = width / omega_band
    target = omega_band / 3.0
    span = int(s.M)
    # smallest span with 6·slope_noise ≤ target (closed form from Σj² ≈ 2span³/3, then refined)
    if sig > 0:
        span = max(span, int((1.5 * (6.0 * sig / (target * dt)) ** 2) ** (1.0 / 3.0)) - 2)
        while 6.0 * slope_noise(sig, span, dt) > target:
            span += 1
    # the kernel window plus the settle margins must fit well inside one band crossing
    cap = max(int(0.25 * band_s / dt) - s.M, s.M)
    limited = span > cap
    span = min(span, cap)
    omega_min = max(0.002, 6.0 * slope_noise(sig, span, dt))
    return _DetectorPlan(sig, span, omega_min, omega_band, band_s, width, limited, float(pr.theta_lh_plus))


def _initial_kinks(reg: Regression, lo: float) -> tuple[float, float]:
    """Grid search of (θ_lh-, θ_lh+) for a continuous piecewise-linear spring + dynamics."""
    th = reg.theta
    base = np.column_stack([reg.accel, reg.omega, reg.direction])

    BtB = base.T @ base
    Bty = base.T @ reg.y

    def rss(a, b):
        # Normal equations with column scaling (cheap: the grid has ~500 candidates).
        C = spring_columns(th, a, b)
        G = np.block([[BtB, base.T @ C], [C.T @ base, C.T @ C]])
        g = np.concatenate([Bty, C.T @ reg.y])
        d = np.sqrt(np.maximum(np.diag(G), 1e-300))
        try:
            q = np.linalg.solve(G / np.outer(d, d) + 1e-12 * np.eye(7), g / d) / d
        except np.linalg.LinAlgError:
            return math.inf
        r = reg.y - base @ q[:3] - C @ q[3:]
        return float(r @ r)

    best = (math.inf, 0.0, 0.0)
    for a in np.arange(max(lo, 0.0) + 1.0, 30.0, 1.0) * _DEG:
        for wdt in np.arange(1.0, 12.0, 1.0) * _DEG:
            v = rss(a, a + wdt)
            if v < best[0]:
                best = (v, a, a + wdt)
    _, a0, b0 = best
    for step in (0.25, 0.05):
        grid = np.arange(-4, 5) * step * _DEG
        cand = [(rss(a0 + da, b0 + db), a0 + da, b0 + db) for da in grid for db in grid if b0 + db > a0 + da]
        _, a0, b0 = min(cand)
    return a0, b0


def _not_enough_rows(need: str, rows: int, lh: tuple[float, float], reg: Regression,
                     plan: _DetectorPlan) -> RegressionError:
    """The error for a region without rows, naming the real cause."""
    where = f"region {need!r} has {rows} usable sliding samples (limp-home edges at " \
            f"{math.degrees(lh[0]):.2f}° and {math.degrees(lh[1]):.2f}°)"
    # the edges found so far may be wrong exactly when the sweep did not reach: take the higher of
    # them and the prior's upper edge
    upper = max(lh[1], plan.prior_upper) if math.isfinite(plan.prior_upper) else lh[1]
    reached = reg.theta.size and float(np.max(reg.theta_hi)) > upper + math.radians(2.0)
    if not reached:
        return RegressionError(
            f"the hysteresis method cannot fit the spring: {where}, and the plate never slid above "
            f"{math.degrees(upper) + 2.0:.1f}°; it needs a triangular sweep that drives the plate through and "
            "above limp-home in both directions: a larger amplitude for a weak motor or strong friction "
            "(throttle-ident experiment sweep)")
    return RegressionError(
        f"the hysteresis method cannot resolve the plate's slide through limp-home: {where}. The angle noise "
        f"measured from the log is {math.degrees(plan.sigma):.3f}° RMS; this sweep moves the plate through the "
        f"{math.degrees(plan.width):.1f}° band of the prior at ≈{math.degrees(plan.omega_band):.2f}°/s for "
        f"≈{plan.band_s:.1f} s per crossing, and telling that slide from rest through this noise takes a "
        f"±{plan.span * reg.kernel.dt:.2f} s slope window (threshold {math.degrees(plan.omega_min):.3f}°/s)"
        + (", longer than the crossing allows" if plan.noise_limited else "")
        + ". Lower the angle noise (shielding, filtering, both potentiometers) or sweep slower (a longer "
        "--period: the time in the band grows faster than the window the noise needs)")


def _corr_len(reg: Regression) -> float:
    """Rows per independent residual: neighbouring rows share the kernel window (1/Σw0²)."""
    return 1.0 / float(np.sum(reg.kernel.w0**2))


def _line_fit(reg: Regression, lh: tuple[float, float], s: HysteresisSettings, mask: np.ndarray,
              plan: _DetectorPlan):
    th = reg.theta
    m = s.kink_margin
    lo, hi = reg.theta_lo, reg.theta_hi  # the whole kernel window must lie in one region
    place = np.where(hi < lh[0] - m, 0, np.where((lo > lh[0] + m) & (hi < lh[1] - m), 1,
                                                   np.where(lo > lh[1] + m, 2, -1)))
    region = np.where(place < 0, -1, np.where(reg.direction > 0, place, place + 3))
    region = np.where(mask, region, -1)
    rows = {name: int(np.sum(region == i)) for i, name in enumerate(REGIONS)}
    used = [i for i, name in enumerate(REGIONS) if rows[name] >= s.min_rows]
    for need in ("up_during", "up_over", "down_during", "down_over"):
        if REGIONS.index(need) not in used:
            raise _not_enough_rows(need, rows[need], lh, reg, plan)
    sel = region >= 0
    sel &= np.isin(region, used)
    cols = []
    for i in used:
        ind = (region == i).astype(float)
        cols += [ind, ind * th]
    ndyn = 2 if s.dynamic else 0
    if s.dynamic:
        cols += [reg.omega, reg.accel]
    X = np.column_stack(cols)[sel]
    y = reg.y[sel]
    # Bias compensation (errors in variables).  θ' = w1·θ carries the angle noise through the
    # kernel's derivative weights.  Its share of the θ' column's total spread is small, but K_fv/K
    # is set by the part of θ' that the region lines do not explain (the lag of the fast crossings
    # above and below limp-home), and there the noise is a large share: plain LS attenuates K_fv/K
    # (−8 % at 0.1° RMS on a ±40 %/20 s sweep) and k+/K takes up the lag (+11 %).  With white
    # angle noise of std σ (measured from the log), E[Σ w·θ'²] = Σ w·θ'₀² + σ²‖w1‖²·Σ w, and the
    # second term is subtracted from the normal equations (bias-compensated least squares,
    # Söderström, Errors-in-Variables Methods in System Identification, 2018, ch. 6).  The θ̄ and θ''
    # columns are left alone: the noise share of θ̄ is negligible, and J/K is hardly determined by a
    # sweep, so correcting θ'' only adds variance.
    ncol = X.shape[1]

    def noise_gram(wts):
        C = np.zeros((ncol, ncol))
        if s.dynamic:
            C[-2, -2] = plan.sigma**2 * float(reg.kernel.w1 @ reg.kernel.w1) * float(np.sum(wts))
        return C

    scale = np.maximum(np.sqrt(np.mean(X**2, axis=0)), 1e-12)
    Xs = X / scale
    w = np.ones(len(y))
    for _ in range(6):
        A = Xs.T @ (Xs * w[:, None]) - noise_gram(w) / np.outer(scale, scale)
        coef = np.linalg.solve(A, Xs.T @ (w * y)) / scale
        r = y - X @ coef
        sigma = max(1.4826 * float(np.median(np.abs(r))), 1e-12)
        a = np.abs(r) / (s.huber * sigma)
        w = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
    s2 = float(np.sum(w * r**2) / max(len(y) - X.shape[1], 1))
    cov = s2 * _corr_len(reg) * np.linalg.inv(X.T @ (X * w[:, None]) - noise_gram(w))
    return used, coef, cov, rows, ndyn, math.sqrt(s2)


def _derive(used, coef, ndyn, lh_old):
    """Spec Figure 11 points and the figures from the line coefficients."""
    lines = {REGIONS[i]: (coef[2 * j], coef[2 * j + 1]) for j, i in enumerate(used)}

    def meet(l1, l2):
        (a1, b1), (a2, b2) = lines[l1], lines[l2]
        return (a2 - a1) / (b1 - b2)

    th_p = 0.5 * (meet("up_during", "up_over") + meet("down_during", "down_over"))
    have_below = "up_below" in lines and "down_below" in lines
    th_m = 0.5 * (meet("up_during", "up_below") + meet("down_during", "down_below")) if have_below else lh_old[0]

    def at(name, th):
        a, b = lines[name]
        return a + b * th

    A3, B3 = at("up_over", th_p), at("down_over", th_p)
    out = {
        "theta_lh_plus": th_p,
        "m_lh_plus_K": 0.5 * (A3 + B3),                     # eq. 8
        "k_plus_K": 0.5 * (lines["up_over"][1] + lines["down_over"][1]),
    }
    gaps = [0.5 * (A3 - B3)]
    A2 = B2 = math.nan
    if have_below:
        A2, B2 = at("up_below", th_m), at("down_below", th_m)
        out["theta_lh_minus"] = th_m
        out["m_lh_minus_K"] = -0.5 * (A2 + B2)              # eq. 9 (T_s(θ_lh-) = −m_lh-)
        out["k_minus_K"] = 0.5 * (lines["up_below"][1] + lines["down_below"][1])
        gaps.append(0.5 * (A2 - B2))
    out["T_c_K"] = float(np.mean(gaps))
    if ndyn:
        out["K_fv_K"], out["J_K"] = coef[-2], coef[-1]
    return out, lines, (A2, B2, A3, B3), th_m


# ------------------------------------------------------------------ the joint fit (final stage)

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def _hinge(x: np.ndarray, sigma: float) -> np.ndarray:
    """max(x, 0) with its angle-noise bias removed to second order (corrected score).

    A hinge of a noisy angle is biased near its kink: E[max(x + v, 0)] = h_σ(x) = x·Φ(x/σ) + σ·φ(x/σ)
    for v ~ N(0, σ²).  2·max(x, 0) − h_σ(x) has the expectation 2h_σ − h_{σ√2}, whose difference
    from max(x, 0) integrates to zero in its first two moments, so the kinks fitted on noisy angles
    are not pulled apart (the band does not look wider than it is).
    """
    r = np.maximum(x, 0.0)
    if sigma <= 0:
        return r
    z = x / sigma
    return 2.0 * r - (x * ndtr(z) + sigma * _INV_SQRT_2PI * np.exp(-0.5 * z * z))


def _spring_cols(th: np.ndarray, a: float, b: float, sigma: float) -> np.ndarray:
    """The four spring regressors of eq. 6 (as :func:`.regressors.spring_columns`) on noisy angles."""
    ra, rb = _hinge(th - a, sigma), _hinge(th - b, sigma)
    w = b - a
    c = np.empty(np.shape(th) + (4,))
    c[..., 0] = -1.0 + (ra - rb) / w
    c[..., 1] = (ra - rb) / w
    c[..., 2] = (th - a) - ra
    c[..., 3] = rb
    return c


def _spring_slopes(th: np.ndarray, a: float, b: float) -> np.ndarray:
    """d c/dθ of the four spring regressors (how angle noise enters them)."""
    d = np.zeros(np.shape(th) + (4,))
    up, lo = th > b, th < a
    mid = ~(up | lo)
    d[..., 0] = np.where(mid, 1.0 / (b - a), 0.0)
    d[..., 1] = d[..., 0]
    d[..., 2] = np.where(lo, 1.0, 0.0)
    d[..., 3] = np.where(up, 1.0, 0.0)
    return d


@dataclass(frozen=True)
class _Joint:
    values: dict[str, float]
    cov: np.ndarray            # (9, 9) over NAMES + (θ_lh-, θ_lh+)
    rows: int
    residual_rms: float
    M: int


def _joint_fit(segs: list[Log], pr: ThrottleParams, s: HysteresisSettings, plan: _DetectorPlan, dt: float,
               lh0: tuple[float, float], n_log: int) -> _Joint:
    """Eq. 5–7 with the continuous piecewise-linear spring of eq. 6 on every sliding sample, the
    limp-home edges as parameters (variable projection), errors in variables from the measured noise.

    * rows: the six-line method's motion detector (a row needs the plate sliding one way over its
      kernel window and a detector span either side); a window may cross an edge, because the
      spring columns are filtered sample by sample (exact for the piecewise-linear spring);
    * weights: each row's residual variance from the angle noise, σ²‖(J/K)·w2 + (K_fv/K)·w1 +
      T_s'(θ)/K·w0‖² (the effective-variance method; rows in the steep band are noisier), times Huber;
    * bias compensation: the noise Gram of the θ'', θ' and spring columns (their cross terms
      included: the same angle noise enters all three) is subtracted from the normal equations, and
      the edges minimise the compensated cost (the plain residual prefers a band that the noise has
      widened);
    * std: Gauss–Newton over the seven figures and both edges, with the row correlation of the kernel.
    """
    from scipy.optimize import minimize

    M = int(s.joint_M)
    limits = (float(pr.theta_min), float(pr.theta_max))
    reg = build_regression_pieces(pieces(segs), dt, lh0[0], lh0[1], M=M, theta_limits=limits, span=plan.span,
                                  detector="slope", omega_min=plan.omega_min, settle=plan.span)
    if len(reg.y) < 6 * s.min_rows:
        raise RegressionError(f"only {len(reg.y)} sliding samples for the joint spring fit")
    full = np.full(n_log, np.nan)
    for seg in segs:
        full[np.asarray(seg.extra["sample"], dtype=int)] = seg.theta_rad
    TW = full[reg.index[:, None] + np.arange(-M, M + 1)[None, :]]
    ker = reg.kernel
    w0, w1, w2 = ker.w0, ker.w1, ker.w2
    base, y = reg.Phi[:, :3], reg.y
    sig = float(plan.sigma)
    s2 = sig**2
    reach = 4.0 * sig  # a window this close to an edge is filtered sample by sample

    def build(a, b):
        C = _spring_cols(reg.theta, a, b, 0.0)
        mixed = (((reg.theta_lo <= a + reach) & (reg.theta_hi >= a - reach))
                 | ((reg.theta_lo <= b + reach) & (reg.theta_hi >= b - reach)))
        if mixed.any():
            C[mixed] = np.tensordot(_spring_cols(TW[mixed], a, b, sig), w0, axes=(1, 0))
        return np.column_stack([base, C]), _spring_slopes(reg.theta, a, b), mixed

    def gram(w, D, mixed, a, b):
        G = np.zeros((7, 7))
        G[0, 0] = s2 * float(w2 @ w2) * w.sum()
        G[1, 1] = s2 * float(w1 @ w1) * w.sum()
        Dm = _spring_slopes(TW[mixed], a, b)
        one = ~mixed
        L = w[one] @ D[one]
        S = np.tensordot(w[mixed], Dm, axes=(0, 0))  # (W, 4)
        G[0, 3:] = s2 * (float(w2 @ w0) * L + (w2 * w0) @ S)
        G[1, 3:] = s2 * (float(w1 @ w0) * L + (w1 * w0) @ S)
        G[3:, 0], G[3:, 1] = G[0, 3:], G[1, 3:]
        Z = (Dm * (np.sqrt(w[mixed])[:, None, None] * w0[None, :, None])).reshape(-1, 4)
        Do = D[one] * np.sqrt(w[one])[:, None]
        G[3:, 3:] = s2 * (float(w0 @ w0) * (Do.T @ Do) + Z.T @ Z)
        return G

    def row_variance(p, D, mixed, a, b):
        lin = p[0] * w2 + p[1] * w1
        slope = D @ p[3:]
        v = s2 * (float(lin @ lin) + 2.0 * slope * float(lin @ w0) + slope**2 * float(w0 @ w0))
        if mixed.any():
            Lm = lin[None, :] + (_spring_slopes(TW[mixed], a, b) @ p[3:]) * w0[None, :]
            v[mixed] = s2 * np.sum(Lm * Lm, axis=1)
        return np.maximum(v, 1e-30)

    def solve(a, b, iterations, w=None):
        X, D, mixed = build(a, b)
        sc = np.maximum(np.sqrt(np.mean(X**2, axis=0)), 1e-12)
        Xs = X / sc
        w = np.ones(len(y)) if w is None else w
        for it in range(iterations):
            A = Xs.T @ (Xs * w[:, None]) - gram(w, D, mixed, a, b) / np.outer(sc, sc)
            p = np.linalg.solve(A, Xs.T @ (w * y)) / sc
            r = y - X @ p
            if it == iterations - 1 and iterations == 1:
                break
            ww = 1.0 / row_variance(p, D, mixed, a, b) if s2 > 0 else np.ones(len(y))
            z = r * np.sqrt(ww)
            scale = max(1.4826 * float(np.median(np.abs(z))), 1e-30)
            q = np.abs(z) / (s.huber * scale)
            w = ww * np.where(q <= 1.0, 1.0, 1.0 / np.maximum(q, 1e-12))
            w = w / np.mean(w)
        cost = float(np.sum(w * r**2)) - float(p @ gram(w, D, mixed, a, b) @ p)
        return p, cost, w, X, D, mixed

    _, cost0, w, *_ = solve(*lh0, 8)
    step = math.radians(0.01)
    # the edges are settled when the cost moves by less than 0.01 of one row's residual variance
    # (a change of 0.005 in the log-likelihood) or they move by less than 0.0005°
    opt = minimize(lambda z: solve(lh0[0] + z[0] * step, lh0[1] + z[1] * step, 1, w)[1], np.zeros(2),
                   method="Nelder-Mead",
                   options={"xatol": 0.05, "fatol": 0.01 * abs(cost0) / len(y),
                            "initial_simplex": [[0, 0], [1, 0], [0, 1]]})
    a, b = lh0[0] + opt.x[0] * step, lh0[1] + opt.x[1] * step
    p, _, w, X, D, mixed = solve(a, b, 8)
    h = math.radians(1e-4)
    Xa = (build(a + h, b)[0] - build(a - h, b)[0]) @ p / (2 * h)
    Xb = (build(a, b + h)[0] - build(a, b - h)[0]) @ p / (2 * h)
    Jm = np.column_stack([X, Xa, Xb])
    G = np.zeros((9, 9))
    G[:7, :7] = gram(w, D, mixed, a, b)
    r = y - X @ p
    s2r = float(np.sum(w * r**2)) / max(len(y) - 9, 1)
    cov = s2r * _corr_len(reg) * np.linalg.inv(Jm.T @ (Jm * w[:, None]) - G)
    values = dict(zip(NAMES, map(float, p)))
    values["theta_lh_minus"], values["theta_lh_plus"] = float(a), float(b)
    return _Joint(values, cov, int(len(y)), float(np.sqrt(np.mean(r**2))), M)


def fit_hysteresis(log: Log, prior: ThrottleParams | None = None, *, K: float | None = None,
                   settings: HysteresisSettings = HysteresisSettings()) -> IdentResult:
    """The spec's six-region hysteresis method on a (slow) open-loop triangular sweep log.

    Returns an :class:`IdentResult` whose ``diagnostics["fit"]`` is the :class:`HysteresisFit`.
    """
    pr = preset("new") if prior is None else prior
    s = settings
    segs, screening = usable_segments(log, pr, 2 * s.M + 5, "the hysteresis method")
    dt = segs[0].dt
    limits = (float(pr.theta_min), float(pr.theta_max))
    plan = _detector_plan(screening.log, pr, s, dt)
    reg = build_regression_pieces(pieces(segs), dt, float(pr.theta_lh_minus), float(pr.theta_lh_plus),
                                  M=s.M, theta_limits=limits, span=plan.span, detector="slope",
                                  omega_min=plan.omega_min, settle=plan.span)
    if len(reg.y) < 6 * s.min_rows:
        raise RegressionError(
            f"only {len(reg.y)} moving samples in the log; the hysteresis method needs a sweep that moves "
            "the plate through its travel (throttle-ident experiment sweep)"
        )
    mask = np.ones(len(reg.y), dtype=bool)
    if not s.dynamic:
        mask = np.abs(reg.omega) < s.omega_static
    lh = _initial_kinks(reg, float(np.min(reg.theta)) / _DEG)
    for _ in range(s.iterations):
        used, coef, cov, rows, ndyn, sigma = _line_fit(reg, lh, s, mask, plan)
        fig, lines, pts, th_m = _derive(used, coef, ndyn, lh)
        new = (th_m, fig["theta_lh_plus"])
        done = max(abs(new[0] - lh[0]), abs(new[1] - lh[1])) < 1e-4 * _DEG
        lh = new
        if done:
            break
    # Delta-method standard deviations of the derived figures.
    names = list(fig)
    base = np.array([fig[n] for n in names])
    J = np.empty((len(names), len(coef)))
    for j in range(len(coef)):
        h = 1e-6 * max(abs(coef[j]), 1e-3)
        c = coef.copy()
        c[j] += h
        f2 = _derive(used, c, ndyn, lh)[0]
        J[:, j] = (np.array([f2[n] for n in names]) - base) / h
    std = np.sqrt(np.maximum(np.diag(J @ cov @ J.T), 0.0))
    values = {n: float(v) for n, v in zip(names, base)}
    stds = {k: float(v) for k, v in zip(names, std)}
    six_line = dict(values)
    joint = None
    if s.joint and s.dynamic and "k_minus_K" in values:
        joint = _joint_fit(segs, pr, s, plan, dt, (float(lh[0]), float(lh[1])), len(screening.log))
        jn = list(NAMES) + ["theta_lh_minus", "theta_lh_plus"]
        jsd = np.sqrt(np.maximum(np.diag(joint.cov), 0.0))
        values = dict(joint.values)
        stds = {k: float(v) for k, v in zip(jn, jsd)}
    # a spring or friction figure the log leaves within 3σ of zero is not determined by it
    weak = [k for k in values if not k.startswith("theta") and k not in ("J_K", "K_fv_K")
            and not abs(values[k]) > 3.0 * stds.get(k, math.inf)]
    for k in weak:
        del values[k], stds[k]
    # The dynamic terms are by-products: a sweep carries little acceleration, so J/K (and K_fv/K
    # for very slow sweeps) may be poorly determined; report them only when their std is < 5 %.
    for k in ("J_K", "K_fv_K"):
        if k in values and not (values[k] > 0 and stds[k] < 0.05 * values[k]):
            del values[k], stds[k]
    names = list(values)
    n = normalised_from(pr, **values)
    A2, B2, A3, B3 = pts
    hfit = HysteresisFit(lines, n.theta_lh_minus, n.theta_lh_plus, A2, B2, A3, B3,
                         values.get("K_fv_K", math.nan), values.get("J_K", math.nan), rows)
    estimated = ("theta_lh_minus", "theta_lh_plus", "m_lh_minus_K", "m_lh_plus_K", "k_minus_K", "k_plus_K",
                 "T_c_K", "K_fv_K", "J_K")
    missing = [k for k in estimated if k not in values]
    note = ""
    if missing:
        why = []
        if "k_minus_K" not in six_line:
            why.append("the plate did not slide below limp-home in both directions (θ_lh-, m_lh-/K, k-/K)")
        if "J_K" in missing or "K_fv_K" in missing:
            why.append("a slow sweep carries too little acceleration/speed for J/K or K_fv/K (std ≥ 5 %)")
        if weak:
            why.append(f"{', '.join(weak)}: the sweep leaves them within 3σ of zero (e.g. the plate slid only "
                       "briefly above or below limp-home: a larger sweep amplitude reaches further)")
        note = f"{', '.join(missing)}: not identifiable from this log: " + "; ".join(why)
    diag = {"fit": hfit, "residual_rms_pct": sigma, "rows": int(sum(rows.values())), "kernel_M": s.M,
            "dynamic": s.dynamic, "angle_noise_deg": math.degrees(plan.sigma),
            "detector_window_s": 2 * plan.span * dt, "segments": len(segs), **screening.summary(),
            "estimated": estimated, "not_identified": note, "six_line": six_line,
            "joint_rows": joint.rows if joint else 0, "joint_kernel_M": joint.M if joint else 0,
            "theta_lh_deg": math.degrees(0.5 * (n.theta_lh_minus + n.theta_lh_plus))}
    return IdentResult("hysteresis", n, stds, tuple(names),
                       float(pr.K if K is None else K), diag)


def plot_hysteresis(log: Log, result: IdentResult, path: str) -> None:
    """PNG of the sweep (u vs θ), the six fitted lines and the identified static band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mpc_throttle.model.static_map import static_map

    p = result.params
    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=110)
    ax.plot(log.u_pct, log.theta_deg, color="0.7", lw=0.6, label="log")
    grid = np.linspace(float(p.theta_min), float(p.theta_max), 600)
    up, down = static_map(p, grid)
    ax.plot(up, np.degrees(grid), color="C3", lw=1.4, label="identified: ramp up (T_s+T_c)/K")
    ax.plot(down, np.degrees(grid), color="C0", lw=1.4, label="identified: ramp down (T_s−T_c)/K")
    hf = result.diagnostics.get("fit")
    if isinstance(hf, HysteresisFit):
        spans = {"below": (p.theta_min, hf.theta_lh_minus), "during": (hf.theta_lh_minus, hf.theta_lh_plus),
                 "over": (hf.theta_lh_plus, p.theta_max)}
        for name, (a, b) in hf.lines.items():
            lo, hi = spans[name.split("_")[1]]
            th = np.linspace(float(lo), float(hi), 50)
            ax.plot(a + b * th, np.degrees(th), "k--", lw=0.8)
        for th in (hf.theta_lh_minus, hf.theta_lh_plus):
            ax.axhline(np.degrees(th), color="k", ls=":", lw=0.7)
    ax.set_xlabel("duty u [%]")
    ax.set_ylabel("plate angle θ [°]")
    ax.set_title(f"{result.method}: T_c/K = {result.figure('T_c_K'):.2f} %, limp-home "
                 f"{np.degrees(p.theta_lh_minus):.2f}–{np.degrees(p.theta_lh_plus):.2f}° (dashed: region lines)",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
