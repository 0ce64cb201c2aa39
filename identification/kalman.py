"""Joint state and parameter estimation with an EKF or a UKF (filterpy) on the smooth model.

Augmented state z = (θ, ω, p_e) with p_e a chosen subset of the normalised figures (default
J/K, K_fv/K, T_c/K; the spring figures come from the prior — in practice from the hysteresis
method — unless added to ``estimate``).  Spec §6.1 (nonlinear Kalman filter for friction updating).

    process:      (θ, ω)_{k+1} = F_smooth((θ, ω)_k, u_k; p),   p_{e,k+1} = p_{e,k} + w_p   (random walk)
    measurement:  y_k = θ_k + v_k,   v ~ N(0, σ_θ²)   (σ_θ from the log's noise, see regressors.noise_sigma)

F_smooth is one control period of the smooth model (:mod:`.smooth_np`): the softplus-smoothed
spring with, by default, time-stepping Coulomb friction that sticks exactly (``friction="stick"``).
The smooth model's tanh(ω/ε_ω) friction cannot stick: while the real plate sticks the model
creeps, and on closed-loop data (long stuck phases between steps) the filters then raise T_c/K to
slow the creep — measured +40…80 % — so it is kept only as an option (``friction="tanh"``).

* **EKF** (filterpy ``ExtendedKalmanFilter``): ``predict_x`` is overridden with the nonlinear
  step and F is the Jacobian of the *discrete* step by central differences (one vectorised call),
  which stays accurate where the continuous Jacobian times dt would not (stiff friction).
* **UKF** (filterpy ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints``): the sigma points
  are propagated in one vectorised call (``compute_process_sigmas`` overridden).

Both run over a log sample by sample (row k: update with θ_k, then predict with u_k) and return an
:class:`IdentResult` with the final estimate and its posterior std; the trajectory of the estimate
is in ``diagnostics["trace"]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import preset

from .logs import Log, describe_samples
from .online import prior_vector
from .regressors import NAMES
from .result import IdentResult, normalised_from
from .screen import usable_segments
from .smooth_np import step_batch, step_batch_stick

__all__ = ["KalmanSettings", "fit_ekf", "fit_ukf"]


class KalmanError(ValueError):
    """Bad filter settings."""


@dataclass(frozen=True)
class KalmanSettings:
    """Settings of the EKF/UKF.

    Attributes:
        estimate: names of the normalised figures in the state (subset of ``NAMES``).
        friction: ``"stick"`` (time-stepping Coulomb friction, sticks exactly; default) or
            ``"tanh"`` (the smooth model's tanh friction; needs ~8 substeps, biased by stuck phases).
        eps_omega: friction smoothing ε_ω [rad/s].  eps_theta: spring-kink smoothing ε_θ [rad].
        substeps: RK4 substeps per sample [-].
        prior_rel_std: initial std of each estimated figure relative to its prior value [-].
        q_omega: process-noise std of ω per sample [rad/s].
        q_theta: process-noise std of θ per sample [rad].
        q_param_rel: random-walk std of each figure per sample, relative to its prior value [-].
        sigma_theta: measurement-noise std [rad]; None: estimated from the log (floor 2e-5 rad).
        alpha, beta, kappa: Merwe sigma-point spread (UKF only).
        gate: innovation gate [innovation std √S]: a reading further than this from the prediction
            is not used (χ² with one degree of freedom: 6 ↔ a chance of 2·10⁻⁹ per sample).
        lost_after: after this many gated readings in a row the filter takes the reading as the
            new state (the plate was not where the model put it) instead of rejecting more [-].
        identified_ratio: a figure is identified when its posterior std is below this fraction of
            its prior std [-]; otherwise the result reports it as not identifiable from the log.
    """

    estimate: tuple[str, ...] = ("J_K", "K_fv_K", "T_c_K")
    friction: str = "stick"
    eps_omega: float = 0.02
    eps_theta: float = 2e-3
    substeps: int = 4
    prior_rel_std: float = 0.3
    q_omega: float = 0.05
    q_theta: float = 1e-5
    q_param_rel: float = 2e-5
    sigma_theta: float | None = None
    alpha: float = 0.01
    beta: float = 2.0
    kappa: float = 0.0
    gate: float = 6.0
    lost_after: int = 5
    identified_ratio: float = 0.3

    def __post_init__(self) -> None:
        bad = [e for e in self.estimate if e not in NAMES]
        if bad or not self.estimate:
            raise KalmanError(f"estimate must be a non-empty subset of {NAMES}, got {self.estimate!r}")
        if not (self.eps_omega > 0 and self.eps_theta > 0 and int(self.substeps) >= 1):
            raise KalmanError("eps_omega, eps_theta must be > 0 and substeps ≥ 1")
        if self.friction not in ("stick", "tanh"):
            raise KalmanError(f"friction must be 'stick' or 'tanh', got {self.friction!r}")


class _Model:
    """The augmented process model for a batch of augmented states."""

    def __init__(self, prior: ThrottleParams, s: KalmanSettings, dt: float):
        self.p_full = prior_vector(prior)
        self.idx = np.array([NAMES.index(e) for e in s.estimate])
        self.lh = (float(prior.theta_lh_minus), float(prior.theta_lh_plus))
        self.stops = (float(prior.theta_min), float(prior.theta_max))
        self.s = s
        self.dt = dt

    def f(self, Z: np.ndarray, u: float) -> np.ndarray:
        Z = np.atleast_2d(Z)
        P = np.tile(self.p_full, (Z.shape[0], 1))
        P[:, self.idx] = Z[:, 2:]
        if self.s.friction == "stick":
            X = step_batch_stick(Z[:, :2], P, u, self.dt, self.s.substeps, self.lh, self.s.eps_theta, self.stops)
        else:
            X = step_batch(Z[:, :2], P, u, self.dt, self.s.substeps, self.lh, self.s.eps_omega, self.s.eps_theta)
        return np.column_stack([X, Z[:, 2:]])

    def f_and_jacobian(self, z: np.ndarray, u: float) -> tuple[np.ndarray, np.ndarray]:
        """f(z) and its Jacobian by central differences, in one vectorised model call."""
        d = z.size
        h = np.maximum(np.abs(z), 1e-3) * 1e-6
        h[0] = 1e-7
        h[1] = 1e-5
        out = self.f(np.vstack([z[None, :], z + np.diag(h), z - np.diag(h)]), u)
        F = (out[1:d + 1] - out[d + 1:]).T / (2 * h)
        F[2:, :] = 0.0
        F[2:, 2:] = np.eye(d - 2)
        return out[0], F


def _setup(log: Log, prior: ThrottleParams, s: KalmanSettings):
    segs, screening = usable_segments(log, prior, 3, "the Kalman filters")
    dt = segs[0].dt
    model = _Model(prior, s, dt)
    p0 = model.p_full[model.idx]
    x0 = np.concatenate([[segs[0].theta_rad[0], 0.0], p0])
    P0 = np.diag(np.concatenate([[1e-6, 1e-2], (s.prior_rel_std * np.abs(p0)) ** 2]))
    Q = np.diag(np.concatenate([[s.q_theta**2, s.q_omega**2], (s.q_param_rel * np.abs(p0)) ** 2]))
    sig = s.sigma_theta if s.sigma_theta is not None else max(screening.sigma, 2e-5)
    R = np.array([[sig**2]])
    lower = np.concatenate([[-np.inf, -np.inf], 1e-3 * np.abs(p0)])  # angles free, figures ≥ 1e-3·prior
    return segs, screening, dt, model, x0, P0, Q, R, lower


class _Gate:
    """Innovation gating and re-initialisation of the state part (θ, ω) — the parameters and their
    covariance are kept across gaps and lost tracks."""

    def __init__(self, s: KalmanSettings, P0: np.ndarray):
        self.s = s
        self.P0 = P0
        self.gated: list[int] = []
        self.resets = 0
        self.run = 0

    def restart(self, flt, y: float) -> None:
        """(θ, ω) ← (y, 0) with the initial state uncertainty, uncorrelated with the parameters."""
        flt.x[0], flt.x[1] = y, 0.0
        flt.P[:2, :] = 0.0
        flt.P[:, :2] = 0.0
        flt.P[:2, :2] = self.P0[:2, :2]
        hook = getattr(flt, "after_restart", None)
        if hook is not None:
            hook()

    def accept(self, flt, y: float, sample: int) -> bool:
        S = float(flt.P[0, 0] + flt.R[0, 0])
        if abs(y - float(flt.x[0])) <= self.s.gate * np.sqrt(S):
            self.run = 0
            return True
        self.run += 1
        if self.run >= self.s.lost_after:
            self.restart(flt, y)
            self.resets += 1
            self.run = 0
            return True
        self.gated.append(sample)
        return False


def _run(flt, segs, gate: _Gate, predict, lower, trace_every):
    trace = []
    k_all = 0
    for j, seg in enumerate(segs):
        if j > 0:
            gate.restart(flt, float(seg.theta_rad[0]))
        samples = seg.extra["sample"].astype(int)
        for k in range(len(seg)):
            y = float(seg.theta_rad[k])
            if gate.accept(flt, y, int(samples[k])):
                flt.update(np.array([y]))
                flt.x = np.maximum(flt.x, lower)
            if k_all % trace_every == 0:
                trace.append(flt.x[2:].copy())
            k_all += 1
            predict(float(seg.u_pct[k]))
    return np.asarray(trace), k_all


def _result(method, prior, s, x, P, P0, K, trace, n, dt, screening, gate, segs):
    k = len(s.estimate)
    est = x[2:2 + k]
    std = np.sqrt(np.diag(P)[2:2 + k])
    std0 = np.sqrt(np.diag(P0)[2:2 + k])
    ident = [nm for nm, sd, sd0 in zip(s.estimate, std, std0) if sd < s.identified_ratio * sd0]
    values = {name: float(v) for name, v in zip(s.estimate, est) if name in ident}
    nrm = normalised_from(prior, **values)
    not_ident = [nm for nm in s.estimate if nm not in ident]
    diag = {"samples": n, "trace": trace, "trace_dt_s": dt, "segments": len(segs), "gated": len(gate.gated),
            "track_resets": gate.resets, **screening.summary(), "estimated": tuple(s.estimate)}
    if not_ident:
        diag["not_identified"] = (
            f"{', '.join(not_ident)}: not identifiable from this log (posterior std ≥ "
            f"{s.identified_ratio:g} × prior std); the prior's value is kept")
    if gate.gated:
        diag["screen"] = "\n".join(x for x in (diag.get("screen", ""),
                                              f"gated (innovation > {s.gate:g}·√S): "
                                              f"{describe_samples(np.asarray(gate.gated))}") if x)
    return IdentResult(method, nrm, {nm: float(v) for nm, v in zip(s.estimate, std) if nm in ident},
                       tuple(ident), float(prior.K if K is None else K), diag)


def fit_ekf(log: Log, prior: ThrottleParams | None = None, *, K: float | None = None,
            settings: KalmanSettings = KalmanSettings(), trace_every: int = 50) -> IdentResult:
    """Joint state/parameter EKF over a log (see the module docstring)."""
    from filterpy.kalman import ExtendedKalmanFilter

    pr, s = (preset("new") if prior is None else prior), settings
    segs, screening, dt, model, x0, P0, Q, R, lower = _setup(log, pr, s)
    d = x0.size

    class _EKF(ExtendedKalmanFilter):
        x_next = None

        def predict_x(self, u=0):
            self.x = self.x_next  # the nonlinear step, computed with F below

        def update(self, z):  # the measurement is θ: linear, H = [1, 0, …]
            super().update(z, lambda x: H, lambda x: x[:1])

    ekf = _EKF(dim_x=d, dim_z=1)
    ekf.x = x0.copy()
    ekf.P = P0.copy()
    ekf.Q = Q
    ekf.R = R
    H = np.zeros((1, d))
    H[0, 0] = 1.0

    def predict(u):
        ekf.x_next, ekf.F = model.f_and_jacobian(ekf.x, u)
        ekf.predict()

    gate = _Gate(s, P0)
    trace, n = _run(ekf, segs, gate, predict, lower, trace_every)
    return _result("ekf", pr, s, ekf.x, ekf.P, P0, K, trace, n, dt * trace_every, screening, gate, segs)


def fit_ukf(log: Log, prior: ThrottleParams | None = None, *, K: float | None = None,
            settings: KalmanSettings = KalmanSettings(), trace_every: int = 50) -> IdentResult:
    """Joint state/parameter UKF over a log (see the module docstring)."""
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    pr, s = (preset("new") if prior is None else prior), settings
    segs, screening, dt, model, x0, P0, Q, R, lower = _setup(log, pr, s)
    d = x0.size

    class _UKF(UnscentedKalmanFilter):
        def compute_process_sigmas(self, dt, fx=None, **fx_args):
            sigmas = self.points_fn.sigma_points(self.x, self.P)
            sigmas[:, 2:] = np.maximum(sigmas[:, 2:], lower[2:])
            self.sigmas_f = model.f(sigmas, fx_args["u"])

        def after_restart(self):  # the next update must see the restarted state's sigma points
            self.sigmas_f = self.points_fn.sigma_points(self.x, self.P)

    points = MerweScaledSigmaPoints(d, alpha=s.alpha, beta=s.beta, kappa=s.kappa)
    ukf = _UKF(dim_x=d, dim_z=1, dt=dt, hx=lambda x: x[:1], fx=lambda x, dt, u: model.f(x, u)[0], points=points)
    ukf.x = x0.copy()
    ukf.P = P0.copy()
    ukf.Q = Q
    ukf.R = R
    gate = _Gate(s, P0)
    trace, n = _run(ukf, segs, gate, lambda u: ukf.predict(u=u), lower, trace_every)
    if not np.all(np.isfinite(ukf.x)):
        raise KalmanError("the UKF diverged (non-finite state); lower q_param_rel or check the log")
    return _result("ukf", pr, s, ukf.x, ukf.P, P0, K, trace, n, dt * trace_every, screening, gate, segs)
