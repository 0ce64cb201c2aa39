"""Online identification for the running loop: RLS with forgetting and an excitation monitor.

Plain Python + NumPy per sample (no JAX: it runs on the Pi).  Each sample (u_k, θ_k) goes into a
short ring buffer; M samples later the modulating-function regression row of
:mod:`.regressors` for that sample is formed (same kernel and same equation (R1) as batch LS):

    u_f = φᵀ·p,   p = (J/K, K_fv/K, T_c/K, m_lh-/K, m_lh+/K, k-/K, k+/K)

**Excitation monitor / data gate** (spec ch. 6: closed-loop data carry information only while the
plate moves; a stuck plate has friction anywhere in [−T_c, T_c] and satisfies no regression).  A
row updates the estimate only when the plate slides one way through the whole kernel window, away
from the end stops and outside the limp-home band (whose steep spring step is left to the
hysteresis method: a 0.5° error of θ_lh± there would be a 3 % torque error).  Otherwise nothing
changes — no forgetting either — so a constant reference for hours neither moves the estimate nor
winds up the covariance.

**RLS with regularised forgetting** (Gunnarsson 1996; the information form of Kulhavý's
"bounded" forgetting), in information form R = P⁻¹:

    R_k = λ·R_{k−1} + (1−λ)·R₀ + φφᵀ/σ²,      p_k = p_{k−1} + R_k⁻¹·φ·(y − φᵀp_{k−1})/σ²

R never falls below R₀ (P ≤ P₀: no wind-up in directions the data do not excite) and never grows
beyond R₀ + max|φ|²/((1−λ)σ²) (the estimator stays alert).  The recursion itself is left
unprojected (so it stays the exact regularised least-squares solution); what is read out and
published is projected onto the physical box (all figures ≥ 0, J/K and K_fv/K > 0).

**Gradual updates for controllers** (spec ch. 6: adapt gradually): every ``publish_every_s`` the
estimator offers new :class:`ThrottleParams`: figures whose variance has fallen below
``identified_ratio``·prior variance move a fraction ``blend`` of the way to the estimate, at most
``max_step`` (relative) per publication; the others keep their value.  The controllers then take
them through their bumpless ``set_params``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from mpc_throttle.model.params import NormalisedParams, ThrottleParams
from mpc_throttle.model.timing import CONTROL_PERIOD_S

from .regressors import NAMES, Kernel, spring_columns

__all__ = ["OnlineSettings", "RLSState", "rls_init", "rls_update", "OnlineEstimator", "prior_vector"]


class OnlineError(ValueError):
    """Bad settings or inputs for the online estimator."""


@dataclass(frozen=True)
class OnlineSettings:
    """Settings of the online estimator.

    Attributes:
        dt: sample period [s] of the loop feeding :meth:`OnlineEstimator.update`.
        M: kernel half-width [samples]; the estimate lags the data by M samples.
        forgetting: λ per accepted row [-]; memory ≈ 1/(1−λ) accepted rows.
        sigma_eq: equation-error scale σ [%] (sensor noise through the kernel, ≈ 0.05–0.2 %).
        prior_rel_std: prior standard deviation of each figure relative to its prior value [-];
            also the bound of P (no wind-up beyond it).
        omega_min: speed [rad/s] above which the plate counts as moving.
        band_margin: margin [rad] added on both sides of the prior limp-home band that is skipped.
        publish_every_s: time [s] between parameter offers.
        blend: fraction of the way to the estimate a published figure moves per offer [-].
        max_step: largest relative change of a published figure per offer [-].
        identified_ratio: a figure is published once its variance < ratio·prior variance [-].
        min_rows: accepted rows needed since the last offer before a new one is made.
    """

    dt: float = CONTROL_PERIOD_S
    M: int = 6
    forgetting: float = 0.999
    sigma_eq: float = 0.1
    prior_rel_std: float = 0.5
    omega_min: float = 0.03
    band_margin: float = math.radians(1.0)
    publish_every_s: float = 0.5
    blend: float = 0.3
    max_step: float = 0.1
    identified_ratio: float = 0.05
    min_rows: int = 20

    def __post_init__(self) -> None:
        checks = {
            "dt": self.dt > 0, "M": int(self.M) >= 3, "forgetting": 0.0 < self.forgetting <= 1.0,
            "sigma_eq": self.sigma_eq > 0, "prior_rel_std": self.prior_rel_std > 0,
            "omega_min": self.omega_min > 0, "band_margin": self.band_margin >= 0,
            "publish_every_s": self.publish_every_s > 0, "blend": 0.0 < self.blend <= 1.0,
            "max_step": self.max_step > 0, "identified_ratio": 0.0 < self.identified_ratio <= 1.0,
            "min_rows": self.min_rows >= 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise OnlineError(f"invalid online settings {bad}: see OnlineSettings' docstring for the ranges")


def prior_vector(p: ThrottleParams) -> np.ndarray:
    """The normalised parameter vector (order :data:`~identification.regressors.NAMES`) of ``p``."""
    n = p.normalised()
    return np.array([float(getattr(n, k)) for k in NAMES])


class RLSState(NamedTuple):
    """Pure RLS state: estimate p, information R = P⁻¹, regulariser R₀, accepted-row count."""

    p: np.ndarray
    R: np.ndarray
    R0: np.ndarray
    rows: int


_LOWER = np.array([1e-6, 1e-6, 0.0, 0.0, 0.0, 0.0, 0.0])


def rls_init(prior: np.ndarray, rel_std: float) -> RLSState:
    """State at the prior with covariance diag((rel_std·prior)²)."""
    prior = np.asarray(prior, dtype=float)
    scale = np.maximum(np.abs(prior), 1e-3) * rel_std
    R0 = np.diag(1.0 / scale**2)
    return RLSState(prior.copy(), R0.copy(), R0, 0)


def rls_update(s: RLSState, phi: np.ndarray, y: float, lam: float, sigma: float) -> RLSState:
    """One regularised-forgetting RLS step (see the module docstring); pure."""
    R = lam * s.R + (1.0 - lam) * s.R0 + np.outer(phi, phi) / sigma**2
    e = y - float(phi @ s.p)
    p = s.p + np.linalg.solve(R, phi) * (e / sigma**2)
    return RLSState(p, R, s.R0, s.rows + 1)


class OnlineEstimator:
    """Stateful wrapper for a loop: ``params = est.update(u, theta)`` once per sample.

    Args:
        prior: the parameters to start from; its K, limp-home edges and end stops are kept.
        settings: :class:`OnlineSettings`.

    ``update`` returns a new :class:`ThrottleParams` when one is offered (every
    ``publish_every_s`` at most, and only with enough informative data), otherwise ``None``.
    """

    def __init__(self, prior: ThrottleParams, settings: OnlineSettings = OnlineSettings()):
        self.settings = s = settings
        self.prior = prior
        self.kernel = Kernel.make(s.M, s.dt)
        self._span = max(2, s.M // 2)
        W = self.kernel.width
        self._nbuf = W + 2 * self._span
        self._th = np.zeros(self._nbuf)
        self._u = np.zeros(self._nbuf)
        self._count = 0
        self._state = rls_init(prior_vector(prior), s.prior_rel_std)
        self._P0diag = np.diag(np.linalg.inv(self._state.R0)).copy()
        self._published = prior_vector(prior)
        self._since_publish = 0
        self._rows_at_publish = 0
        self._publish_every = max(int(round(s.publish_every_s / s.dt)), 1)
        self._lh = (float(prior.theta_lh_minus), float(prior.theta_lh_plus))
        self._band = (self._lh[0] - s.band_margin, self._lh[1] + s.band_margin)
        stop_margin = math.radians(0.3)
        self._stops = (float(prior.theta_min) + stop_margin, float(prior.theta_max) - stop_margin)
        self.rejected = 0

    # ------------------------------------------------------------------ per sample
    def update(self, u: float, theta: float) -> ThrottleParams | None:
        """Take the duty u [%] applied from this sample on and the angle θ [rad] measured now."""
        if not (math.isfinite(u) and math.isfinite(theta)):
            raise OnlineError(f"u and theta must be finite, got u={u!r}, theta={theta!r}")
        th, uu = self._th, self._u
        th[:-1] = th[1:]
        uu[:-1] = uu[1:]
        th[-1] = theta
        uu[-1] = u
        self._count += 1
        if self._count >= self._nbuf:
            phi, y = self._row()
            if phi is not None:
                self._state = rls_update(self._state, phi, y, self.settings.forgetting, self.settings.sigma_eq)
            else:
                self.rejected += 1
        self._since_publish += 1
        if self._since_publish >= self._publish_every:
            self._since_publish = 0
            return self._offer()
        return None

    def _row(self) -> tuple[np.ndarray | None, float]:
        sp, k = self._span, self.kernel
        th = self._th
        # Direction over the kernel window (W samples, each by a ±span central difference).
        d = (th[2 * sp:] - th[: -2 * sp]) / (2 * sp * self.settings.dt)
        om_min = self.settings.omega_min
        if d.min() > om_min:
            sign = 1.0
        elif d.max() < -om_min:
            sign = -1.0
        else:
            return None, 0.0
        w = th[sp: sp + k.width]
        lo, hi = float(w.min()), float(w.max())
        if lo <= self._stops[0] or hi >= self._stops[1] or not (hi < self._band[0] or lo > self._band[1]):
            return None, 0.0
        cols = spring_columns(w, *self._lh)
        phi = np.empty(7)
        phi[0] = k.w2 @ w
        phi[1] = k.w1 @ w
        phi[2] = sign
        phi[3:] = k.w0 @ cols
        y = float(k.wu @ self._u[sp: sp + k.width])
        return phi, y

    # ------------------------------------------------------------------ results
    def _offer(self) -> ThrottleParams | None:
        s = self.settings
        st = self._state
        if st.rows - self._rows_at_publish < s.min_rows:
            return None
        self._rows_at_publish = st.rows
        var = np.diag(np.linalg.inv(st.R))
        ok = var < s.identified_ratio * self._P0diag
        if not ok.any():
            return None
        target = np.where(ok, np.maximum(st.p, _LOWER), self._published)
        step = s.blend * (target - self._published)
        limit = s.max_step * np.maximum(np.abs(self._published), 1e-6)
        new = self._published + np.clip(step, -limit, limit)
        if np.allclose(new, self._published, rtol=1e-9, atol=0.0):
            return None
        self._published = new
        return self._params(new)

    def _params(self, v: np.ndarray) -> ThrottleParams:
        pr = self.prior
        n = NormalisedParams(*[float(x) for x in v], theta_lh_minus=float(pr.theta_lh_minus),
                             theta_lh_plus=float(pr.theta_lh_plus), theta_min=float(pr.theta_min),
                             theta_max=float(pr.theta_max))
        return ThrottleParams.from_normalised(n, float(pr.K))

    @property
    def estimate(self) -> dict[str, float]:
        """The current (unblended) estimate of the normalised figures."""
        return dict(zip(NAMES, (float(x) for x in np.maximum(self._state.p, _LOWER))))

    @property
    def std(self) -> dict[str, float]:
        """Standard deviations of the estimate (from P = R⁻¹, scaled by σ² in the update)."""
        var = np.diag(np.linalg.inv(self._state.R))
        return dict(zip(NAMES, (float(math.sqrt(v)) for v in var)))

    @property
    def excitation(self) -> dict[str, float]:
        """How much the data have informed each figure: prior variance / current variance [-].

        1 means nothing learnt (the direction was never excited); a figure is published once this
        exceeds 1/identified_ratio (20 by default).  A closed loop that only ever moves the plate
        one way above limp-home, for instance, leaves T_c/K and the spring intercept confounded and
        their ratios low: the monitor of spec ch. 6's closed-loop identifiability.
        """
        var = np.diag(np.linalg.inv(self._state.R))
        return dict(zip(NAMES, (float(v) for v in self._P0diag / var)))

    @property
    def published(self) -> ThrottleParams:
        """The parameters last offered (the prior before the first offer)."""
        return self._params(self._published)

    @property
    def rows(self) -> int:
        """Accepted regression rows so far."""
        return self._state.rows

    @property
    def state(self) -> RLSState:
        return self._state
