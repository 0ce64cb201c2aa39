"""Batch least squares on the throttle equation (spec eq. 5–7), from open- or closed-loop logs.

The regression (R1) of :mod:`.regressors` is linear in the seven normalised figures
p = (J/K, K_fv/K, T_c/K, m_lh-/K, m_lh+/K, k-/K, k+/K) once the limp-home edges θ_lh± and the
friction direction are known.  The friction direction is the measured direction of motion (rows
where the plate is not sliding one way through the kernel window are not used: there Coulomb
friction is not ±T_c).  The derivatives are never formed: modulating functions move them onto the
kernel (see :mod:`.regressors`).

* **Robust LS**: iteratively reweighted least squares with Huber weights (threshold 2.5 σ̂, σ̂ by
  the MAD of the residuals), so that a few corrupted samples do not pull the fit.
* **Weak prior** (ridge towards the prior, prior std = ``prior_rel_std`` × value): figures the data
  do not excite (e.g. k- when the plate never goes below limp-home) stay at the prior and are
  reported as *not identified* (posterior std > ``identified_ratio`` × prior std).
* **Limp-home edges** by variable projection (Golub & Pereyra 1973): the inner problem is linear,
  the outer minimises the robust residual over (θ_lh-, θ_lh+) with Nelder–Mead; done when the
  data cross the limp-home band (``fit_limp_home=None`` decides from the data).
* **Uncertainty**: σ̂²(ΦᵀWΦ)⁻¹ inflated by the kernel's correlation length 1/Σw₀² (neighbouring
  rows share samples, so they are not independent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import preset

from .logs import Log
from .online import prior_vector
from .regressors import NAMES, Regression, RegressionError, build_regression_pieces
from .result import IdentResult, normalised_from
from .screen import pieces, usable_segments

__all__ = ["BatchSettings", "fit_batch_ls", "solve_regression"]


@dataclass(frozen=True)
class BatchSettings:
    """Settings of batch LS.

    Attributes:
        M: kernel half-width [samples] (window 2M+1; 6 ↔ ±12 ms at 500 Hz).
        huber: Huber threshold in units of the residual scale [-]; ``None`` for plain LS.
        iterations: IRLS iterations [-].
        fit_limp_home: fit θ_lh± (True), keep the prior's (False), or decide from the data (None).
        min_band_rows: rows inside the limp-home band needed to fit θ_lh± when deciding [-].
        prior_rel_std: std of the weak prior relative to each prior value [-].
        identified_ratio: a figure is identified when its std < ratio × prior std [-].
        omega_min: moving threshold [rad/s]; None: from the noise of the data.
        band_margin: when θ_lh± are not fitted, rows within this margin [rad] of the prior
            limp-home band are left out (a wrong edge there would bias m_lh±: the step is steep).
    """

    M: int = 6
    huber: float | None = 2.5
    iterations: int = 6
    fit_limp_home: bool | None = None
    min_band_rows: int = 100
    prior_rel_std: float = 1.0
    identified_ratio: float = 0.1
    omega_min: float | None = None
    band_margin: float = math.radians(1.0)


def solve_regression(reg: Regression, p0: np.ndarray, s0: np.ndarray, huber: float | None,
                     iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Robust ridge LS of one regression: (p, covariance, weights, residual scale [%])."""
    Phi, y = reg.Phi, reg.y
    if len(y) < Phi.shape[1] + 3:
        raise RegressionError(
            f"only {len(y)} usable rows (samples where the plate slides one way through the kernel "
            "window); the log needs more motion: use random steps or a sweep (throttle-ident experiment)"
        )
    w = np.ones(len(y))
    D = np.diag(1.0 / s0**2)
    # Start from plain LS scale.
    p = np.linalg.lstsq(Phi, y, rcond=None)[0]
    sigma = max(float(np.std(y - Phi @ p)), 1e-9)
    for _ in range(max(int(iterations), 1)):
        A = Phi.T @ (Phi * w[:, None]) / sigma**2 + D
        b = Phi.T @ (w * y) / sigma**2 + D @ p0
        p = np.linalg.solve(A, b)
        r = y - Phi @ p
        sigma = max(1.4826 * float(np.median(np.abs(r))), 1e-9)
        if huber is None:
            w = np.ones(len(y))
        else:
            a = np.abs(r) / (huber * sigma)
            w = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
    r = y - Phi @ p
    dof = max(len(y) - Phi.shape[1], 1)
    s2 = float(np.sum(w * r**2) / dof)
    corr = 1.0 / float(np.sum(reg.kernel.w0**2))
    cov = np.linalg.inv(Phi.T @ (Phi * w[:, None]) / s2 + D) * corr
    return p, cov, w, math.sqrt(s2)


def _regression(segs: list[Log], prior: ThrottleParams, lh: tuple[float, float], s: BatchSettings,
                exclude_band: bool = False) -> Regression:
    band = (lh[0] - s.band_margin, lh[1] + s.band_margin) if exclude_band else None
    return build_regression_pieces(pieces(segs), segs[0].dt, lh[0], lh[1], M=s.M, omega_min=s.omega_min,
                                   theta_limits=(float(prior.theta_min), float(prior.theta_max)),
                                   exclude_band=band)


def fit_batch_ls(log: Log, prior: ThrottleParams | None = None, *, K: float | None = None,
                 settings: BatchSettings = BatchSettings()) -> IdentResult:
    """Identify the normalised figures from a log by (robust, weakly regularised) least squares.

    Args:
        log: a uniformly sampled log (open or closed loop).
        prior: starting/regularising parameters (default the ``new`` preset); its end stops are kept.
        K: motor gain [N·m/%] for the absolute parameters (default the prior's).
    """
    pr = preset("new") if prior is None else prior
    s = settings
    p0 = prior_vector(pr)
    s0 = np.maximum(np.abs(p0), 1e-3) * s.prior_rel_std
    lh0 = (float(pr.theta_lh_minus), float(pr.theta_lh_plus))
    segs, screening = usable_segments(log, pr, 2 * s.M + 5, "batch least squares")
    reg = _regression(segs, pr, lh0, s)
    fit_lh = s.fit_limp_home
    if fit_lh is None:
        in_band = np.sum((reg.theta > lh0[0]) & (reg.theta < lh0[1]))
        fit_lh = bool(in_band >= s.min_band_rows)
    lh = lh0
    if fit_lh:
        lh = _fit_limp_home(segs, pr, lh0, p0, s0, s)
        reg = _regression(segs, pr, lh, s)
    else:
        reg = _regression(segs, pr, lh, s, exclude_band=True)
    p, cov, w, sigma = solve_regression(reg, p0, s0, s.huber, s.iterations)
    std = np.sqrt(np.diag(cov))
    identified = [n for n, sd, s0i in zip(NAMES, std, s0) if sd < s.identified_ratio * s0i]
    values = dict(zip(NAMES, p))
    stds = {n: float(sd) for n, sd in zip(NAMES, std) if n in identified}
    if fit_lh:
        values["theta_lh_minus"], values["theta_lh_plus"] = lh
        sd_lh = _limp_home_std(segs, pr, lh, p0, s0, s, sigma)
        stds["theta_lh_minus"], stds["theta_lh_plus"] = sd_lh
        identified += ["theta_lh_minus", "theta_lh_plus"]
    keep = {k: v for k, v in values.items() if k in identified}
    n = normalised_from(pr, **keep)
    diag = {"rows": int(len(reg.y)), "residual_rms_pct": sigma, "sigma_theta_deg": math.degrees(reg.sigma_theta),
            "downweighted_rows": int(np.sum(w < 1.0)), "fit_limp_home": bool(fit_lh), "kernel_M": s.M,
            "segments": len(segs), **screening.summary(),
            "estimated": tuple(NAMES) + (("theta_lh_minus", "theta_lh_plus") if fit_lh else ())}
    missing = [k for k in NAMES if k not in identified]
    if missing:
        diag["not_identified"] = (
            f"{', '.join(missing)}: not identifiable from this log (the data leave their std above "
            f"{s.identified_ratio:g} × the prior's; e.g. k-/K needs sliding below limp-home); "
            "the prior's value is kept")
    return IdentResult("batch-ls", n, stds, tuple(identified), float(pr.K if K is None else K), diag)


def _robust_cost(segs, pr, lh, p0, s0, s) -> float:
    if not lh[1] - lh[0] > math.radians(0.2):
        return math.inf
    reg = _regression(segs, pr, lh, s)
    p, _, w, sigma = solve_regression(reg, p0, s0, s.huber, 2)
    r = (reg.y - reg.Phi @ p) / sigma
    c = s.huber or 1e9
    return float(np.sum(np.where(np.abs(r) <= c, 0.5 * r**2, c * np.abs(r) - 0.5 * c**2))) * sigma**2


def _fit_limp_home(segs, pr, lh0, p0, s0, s) -> tuple[float, float]:
    from scipy.optimize import minimize

    scale = math.radians(1.0)

    def f(z):
        return _robust_cost(segs, pr, (lh0[0] + z[0] * scale, lh0[1] + z[1] * scale), p0, s0, s)

    res = minimize(f, np.zeros(2), method="Nelder-Mead",
                   options={"xatol": 1e-3, "fatol": 1e-9, "initial_simplex": [[0, 0], [0.5, 0], [0, 0.5]]})
    return lh0[0] + res.x[0] * scale, lh0[1] + res.x[1] * scale


def _limp_home_std(segs, pr, lh, p0, s0, s, sigma) -> tuple[float, float]:
    """Std of θ_lh± from the curvature of the cost (Gauss–Newton: var ≈ σ²·2/∂²C)."""
    h = math.radians(0.02)
    out = []
    c0 = _robust_cost(segs, pr, lh, p0, s0, s)
    for i in range(2):
        e = [0.0, 0.0]
        e[i] = h
        cp = _robust_cost(segs, pr, (lh[0] + e[0], lh[1] + e[1]), p0, s0, s)
        cm = _robust_cost(segs, pr, (lh[0] - e[0], lh[1] - e[1]), p0, s0, s)
        curv = (cp - 2 * c0 + cm) / h**2
        corr = 1.0 / float(np.sum(_regression(segs, pr, lh, s).kernel.w0**2))
        out.append(math.sqrt(2.0 * sigma**2 * corr / curv) if curv > 0 else math.inf)
    return out[0], out[1]
