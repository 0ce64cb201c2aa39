"""The throttle equation as a linear regression, with modulating-function derivatives.

Divided by the motor gain K, the dynamic equation (spec eq. 5–7, DESIGN.md) of a *moving* plate is

    u = (J/K)·θ'' + (K_fv/K)·θ' + (T_c/K)·sign(θ') + T_s(θ)/K                         (R1)

and with the limp-home edges θ_lh± known, T_s/K (spec eq. 6) is linear in the four spring figures:

    T_s/K = (m_lh-/K)·c₁(θ) + (m_lh+/K)·c₂(θ) + (k-/K)·c₃(θ) + (k+/K)·c₄(θ)
    θ > θ_lh+:  c = (0, 1, 0, θ−θ_lh+)        θ < θ_lh-:  c = (−1, 0, θ−θ_lh-, 0)
    between:    c = (−1 + s, s, 0, 0),  s = (θ−θ_lh-)/(θ_lh+ − θ_lh-)

so (R1) is y = φᵀ·p with p = (J/K, K_fv/K, T_c/K, m_lh-/K, m_lh+/K, k-/K, k+/K) (:data:`NAMES`).

**Derivatives without differentiating noise** (modulating functions, Shinbrot 1957; Preisig &
Rippin 1993).  Multiply (R1) by a smooth kernel g(s) that vanishes with its derivatives at the
ends of [−T, T] and integrate: by parts, ∫g(s)·θ''(t−s)ds = ∫g''(s)·θ(t−s)ds and likewise for θ',
so the filtered equation needs only the measured angle, and holds *exactly* whenever it holds
pointwise over the window — that is, while the plate slides in one direction for the whole window
(Coulomb friction is ±T_c only then; a stuck plate has any friction in [−T_c, T_c]).  Samples are
kept only when the plate moves with one sign through the window (the "moving" gate).  The input is
integrated exactly as held between samples (ZOH), the other columns by the rectangle rule, which is
spectrally accurate for a kernel that is flat at its ends.  Kernel: g(s) = (1 − (s/T)²)⁴ with
T = (M+1)·dt, normalised to unit area, so filtered quantities are local weighted averages.

NumPy only (no JAX): the online estimator runs this on the Pi.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["NAMES", "Kernel", "spring_columns", "noise_sigma", "Regression", "build_regression",
           "moving_direction", "slope_noise", "stack_regressions", "build_regression_pieces"]

#: Order of the normalised parameter vector p of (R1) [units: %·s²/rad, %·s/rad, %, %, %, %/rad, %/rad].
NAMES = ("J_K", "K_fv_K", "T_c_K", "m_lh_minus_K", "m_lh_plus_K", "k_minus_K", "k_plus_K")


class RegressionError(ValueError):
    """Data that cannot support the regression (too short, never moving...)."""


@dataclass(frozen=True)
class Kernel:
    """Modulating-kernel weights over 2M+1 samples (index j ↔ offset s = (j−M)·dt).

    ``w0·x`` is the local average of a sampled signal, ``w1·θ`` of θ', ``w2·θ`` of θ'', and ``wu·u``
    of a ZOH input (u_i held over [t_i, t_i+dt)).  Apply as ``np.dot(w, x[k−M : k+M+1])``.
    """

    M: int
    dt: float
    w0: np.ndarray
    w1: np.ndarray
    w2: np.ndarray
    wu: np.ndarray

    @classmethod
    def make(cls, M: int, dt: float) -> Kernel:
        if int(M) < 3:
            # 2M+1 weights must satisfy the six moment conditions below.
            raise RegressionError(f"the kernel half-width M must be ≥ 3 samples, got {M!r}")
        if not dt > 0:
            raise RegressionError(f"the sample period must be > 0 s, got {dt!r}")
        M = int(M)
        T = (M + 1) * dt
        s = (np.arange(-M, M + 1)) * dt  # offset s: sample k−M+j is at t_k + s_j … reversed below

        def g(x):
            z = 1.0 - (x / T) ** 2
            return np.where(np.abs(x) < T, z**4, 0.0)

        def g1(x):  # dg/ds
            z = 1.0 - (x / T) ** 2
            return np.where(np.abs(x) < T, 4 * z**3 * (-2 * x / T**2), 0.0)

        def g2(x):  # d²g/ds²
            z = 1.0 - (x / T) ** 2
            return np.where(np.abs(x) < T, 12 * z**2 * (2 * x / T**2) ** 2 + 4 * z**3 * (-2 / T**2), 0.0)

        area = float(np.sum(g(s)) * dt)
        # The sample at index j of the window x[k−M : k+M+1] is at time t_k + (j−M)·dt, i.e. at lag
        # s = t_k − τ = −(j−M)·dt of the convolution ∫g(s)x(t_k − s)ds.
        lag = -s
        w0 = g(lag) * dt / area
        w0 = w0 / w0.sum()
        # ∫g(s)θ'(t−s)ds = ∫g'(s)θ(t−s)ds and ∫g(s)θ''(t−s)ds = ∫g''(s)θ(t−s)ds (by parts).
        # The rectangle rule is not accurate for g'' on a short window, so the derivative weights are
        # corrected (least-norm change) to be exact on polynomials up to degree 5: w1·θ = w0·θ' and
        # w2·θ = w0·θ'' whenever θ is such a polynomial over the window.
        w1 = _moment_corrected(g1(lag) * dt / area, w0, s / T, 1) / T
        w2 = _moment_corrected(g2(lag) * dt / area * T**2, w0, s / T, 2) / T**2
        # ZOH input: u_i acts over τ ∈ [t_i, t_i + dt), lag ∈ (s_i − dt, s_i]; integrate g exactly
        # there with 8-point Gauss–Legendre (g is a polynomial of degree 8 on its support).
        xg, wg = np.polynomial.legendre.leggauss(8)
        wu = np.empty(2 * M + 1)
        for j, l0 in enumerate(lag):
            a, b = l0 - dt, l0
            x = 0.5 * (b - a) * xg + 0.5 * (a + b)
            wu[j] = 0.5 * (b - a) * float(np.dot(wg, g(x))) / area
        wu = wu / wu.sum()
        return cls(M, float(dt), w0, w1, w2, wu)

    @property
    def width(self) -> int:
        return 2 * self.M + 1


def _moment_corrected(w: np.ndarray, w0: np.ndarray, x: np.ndarray, order: int, degree: int = 5) -> np.ndarray:
    """Least-norm change of ``w`` so that Σ w·x^m = Σ w0·d^order/dx^order(x^m) for m ≤ degree."""
    A = np.vstack([x**m for m in range(degree + 1)])
    target = np.zeros(degree + 1)
    for m in range(order, degree + 1):
        coef = math.factorial(m) / math.factorial(m - order)
        target[m] = coef * float(np.dot(w0, x ** (m - order)))
    corr = A.T @ np.linalg.solve(A @ A.T, target - A @ w)
    return w + corr


def spring_columns(theta: np.ndarray, theta_lh_minus: float, theta_lh_plus: float) -> np.ndarray:
    """The four spring regressors c(θ) of (R1), shape (len(θ), 4): T_s/K = c·(m-, m+, k-, k+)/K."""
    th = np.asarray(theta, dtype=float)
    w = theta_lh_plus - theta_lh_minus
    c = np.zeros(th.shape + (4,))
    up = th > theta_lh_plus
    lo = th < theta_lh_minus
    mid = ~(up | lo)
    sfrac = (th - theta_lh_minus) / w
    c[..., 0] = np.where(mid, -1.0 + sfrac, np.where(lo, -1.0, 0.0))
    c[..., 1] = np.where(mid, sfrac, np.where(up, 1.0, 0.0))
    c[..., 2] = np.where(lo, th - theta_lh_minus, 0.0)
    c[..., 3] = np.where(up, th - theta_lh_plus, 0.0)
    return c


def noise_sigma(theta: np.ndarray) -> float:
    """Robust estimate of the white measurement noise of θ [rad] from third differences (MAD)."""
    d3 = np.diff(np.asarray(theta, dtype=float), 3)
    d3 = d3[np.isfinite(d3)]  # differences that touch a gap (NaN) are left out
    if d3.size < 10:
        return 0.0
    # var(Δ³v) = 20·σ² for white noise v; the smooth part of θ is negligible in Δ³ at 500 Hz.
    return float(1.4826 * np.median(np.abs(d3 - np.median(d3))) / math.sqrt(20.0))


def slope_noise(sigma: float, span: int, dt: float) -> float:
    """Std [rad/s] of the least-squares slope of 2·span+1 samples of white noise of std ``sigma`` [rad].

    slope = Σ j·θ_{k+j} / (dt·Σ j²), j = −span…span, so std = σ/(dt·√Σj²), Σj² = span(span+1)(2span+1)/3.
    """
    s2 = span * (span + 1) * (2 * span + 1) / 3.0
    return float(sigma / (dt * math.sqrt(s2)))


def moving_direction(theta: np.ndarray, dt: float, span: int, omega_min: float,
                     method: str = "difference") -> np.ndarray:
    """Direction of motion per sample: +1, −1 or 0 (at rest / unsure).

    ``method="difference"``: central difference over ±``span`` samples; ``"slope"``: the
    least-squares slope over the same ±``span`` samples (≈ √(span/3) times less noisy than the
    difference: what a slow sweep through a noisy sensor needs, see :func:`slope_noise`).  |ω̂| must
    exceed ``omega_min`` [rad/s].
    """
    th = np.asarray(theta, dtype=float)
    n = th.size
    out = np.zeros(n)
    if n <= 2 * span:
        return out
    if method == "difference":
        om = (th[2 * span:] - th[: n - 2 * span]) / (2 * span * dt)
    elif method == "slope":
        j = np.arange(-span, span + 1, dtype=float)
        # np.convolve flips its second argument: correlate with j by convolving with j reversed.
        om = np.convolve(th, j[::-1], mode="valid") / (dt * float(j @ j))
    else:
        raise RegressionError(f"motion detector must be 'difference' or 'slope', got {method!r}")
    d = np.where(om > omega_min, 1.0, np.where(om < -omega_min, -1.0, 0.0))
    out[span: n - span] = d
    return out


@dataclass(frozen=True)
class Regression:
    """Rows of the filtered (R1) at the kept samples.

    Attributes:
        Phi: regressors (n_kept, 7) in the order of :data:`NAMES`.
        y: filtered input [%] (n_kept,).
        index: sample index of each row (the window centre).
        direction: ±1 motion direction of each row.
        theta: filtered angle [rad] of each row; omega, accel: filtered θ', θ'' [rad/s, rad/s²].
        theta_lo, theta_hi: smallest and largest measured angle in each row's window [rad].
        kernel: the kernel used.
        sigma_theta: estimated measurement noise [rad].
    """

    Phi: np.ndarray
    y: np.ndarray
    index: np.ndarray
    direction: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    accel: np.ndarray
    theta_lo: np.ndarray
    theta_hi: np.ndarray
    kernel: Kernel
    sigma_theta: float


def _windows(x: np.ndarray, width: int) -> np.ndarray:
    return np.lib.stride_tricks.sliding_window_view(x, width)


def build_regression(
    theta: np.ndarray,
    u: np.ndarray,
    dt: float,
    theta_lh_minus: float,
    theta_lh_plus: float,
    *,
    M: int = 8,
    omega_min: float | None = None,
    theta_limits: tuple[float, float] | None = None,
    exclude_band: tuple[float, float] | None = None,
    span: int | None = None,
    detector: str = "difference",
    settle: int = 0,
) -> Regression:
    """The filtered rows of (R1) for every sample whose window the plate slides through one way.

    Args:
        theta, u: measured angle [rad] and applied duty [%], uniformly sampled at dt [s].
        theta_lh_minus, theta_lh_plus: limp-home edges [rad] used for the spring columns.
        M: kernel half-width [samples] (window 2M+1).
        omega_min: speed [rad/s] above which the plate counts as moving; default 6× the noise of
            the detector (at least 0.002 rad/s).
        theta_limits: (θ_min, θ_max) [rad]; windows reaching within 0.3° of a stop are dropped.
        exclude_band: (lo, hi) [rad]; windows touching this band are dropped (e.g. limp-home).
        span: half-width [samples] of the central difference that detects motion; default
            max(2, M//2).  A longer span sees slower motion above the noise (slow sweeps).
        detector: ``"difference"`` or ``"slope"`` (see :func:`moving_direction`; with "slope" the
            default omega_min is 6× :func:`slope_noise`).
        settle: a row also needs the detector to agree for ``settle`` samples before and after its
            kernel window [samples] — with a long detector span, the span itself, so that a window
            that is partly stuck (the detector sees motion up to a span early) is not taken.
    """
    th = np.asarray(theta, dtype=float)
    uu = np.asarray(u, dtype=float)
    if th.shape != uu.shape or th.ndim != 1:
        raise RegressionError(f"theta and u must be 1-D of one length, got {th.shape} and {uu.shape}")
    ker = Kernel.make(M, dt)
    if th.size < ker.width + 4:
        raise RegressionError(f"{th.size} samples are too few for a {ker.width}-sample kernel")
    sig = noise_sigma(th)
    span = max(2, M // 2) if span is None else int(span)
    if span < 1:
        raise RegressionError(f"span must be ≥ 1 sample, got {span!r}")
    if omega_min is None:
        noise = slope_noise(sig, span, dt) if detector == "slope" else sig * math.sqrt(2.0) / (2 * span * dt)
        omega_min = max(0.002, 6.0 * noise)
    direc = moving_direction(th, dt, span, omega_min, detector)
    W = ker.width
    settle = max(int(settle), 0)
    dwin = _windows(direc, W + 2 * settle)
    same = np.zeros(th.size - W + 1, dtype=bool)
    agree = (np.all(dwin > 0, axis=1) | np.all(dwin < 0, axis=1))
    same[settle: settle + agree.size] = agree
    thw = _windows(th, W)
    keep = same.copy()
    if theta_limits is not None:
        margin = math.radians(0.3)
        keep &= (thw.min(axis=1) > theta_limits[0] + margin) & (thw.max(axis=1) < theta_limits[1] - margin)
    if exclude_band is not None:
        keep &= (thw.max(axis=1) < exclude_band[0]) | (thw.min(axis=1) > exclude_band[1])
    rows = np.flatnonzero(keep)
    centre = rows + ker.M
    tw = thw[rows]
    uw = _windows(uu, W)[rows]
    cols = spring_columns(tw, theta_lh_minus, theta_lh_plus)  # (n, W, 4)
    a = tw @ ker.w2
    om = tw @ ker.w1
    Phi = np.column_stack([a, om, direc[centre], np.einsum("nwc,w->nc", cols, ker.w0)])
    y = uw @ ker.wu
    return Regression(Phi, y, centre, direc[centre], tw @ ker.w0, om, a, tw.min(axis=1), tw.max(axis=1), ker, sig)


def stack_regressions(regs: list[Regression], offsets: list[int]) -> Regression:
    """One regression from the rows of several log pieces (``offsets``: each piece's first sample
    number, so that ``index`` names samples of the whole log).  σ_θ is the pieces' RMS, by rows."""
    if not regs:
        raise RegressionError("no log piece was long enough for the regression kernel")
    if len(regs) == 1 and offsets[0] == 0:
        return regs[0]
    n = np.array([len(r.y) for r in regs], dtype=float)
    sig = float(np.sqrt(np.sum(n * np.array([r.sigma_theta for r in regs]) ** 2) / max(n.sum(), 1.0)))
    cat = np.concatenate
    return Regression(cat([r.Phi for r in regs]), cat([r.y for r in regs]),
                      cat([r.index + o for r, o in zip(regs, offsets)]), cat([r.direction for r in regs]),
                      cat([r.theta for r in regs]), cat([r.omega for r in regs]), cat([r.accel for r in regs]),
                      cat([r.theta_lo for r in regs]), cat([r.theta_hi for r in regs]), regs[0].kernel, sig)


def build_regression_pieces(pieces: list[tuple[np.ndarray, np.ndarray, int]], dt: float,
                            theta_lh_minus: float, theta_lh_plus: float, **kwargs) -> Regression:
    """:func:`build_regression` on each gap-free piece (θ [rad], u [%], first sample number), stacked.

    Pieces too short for the kernel are skipped; the rows never span a gap.
    """
    regs, offs = [], []
    width = 2 * int(kwargs.get("M", 8)) + 1
    need = width + 4 + 2 * max(int(kwargs.get("settle", 0)), 0)  # a row needs its settle margins too
    for th, u, off in pieces:
        if np.asarray(th).size < need:
            continue
        regs.append(build_regression(th, u, dt, theta_lh_minus, theta_lh_plus, **kwargs))
        offs.append(int(off))
    if not regs:
        longest = max((np.asarray(p[0]).size for p in pieces), default=0)
        raise RegressionError(f"no gap-free stretch of the log is long enough for the {width}-sample kernel "
                              f"(longest: {longest} samples)")
    return stack_regressions(regs, offs)
