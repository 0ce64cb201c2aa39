"""Moving-horizon estimation (MHE) of state and parameters on the smooth JAX model.

Over a window of N samples (default 1 s) the decision variables are the window's initial state
(θ₀, ω₀) and the estimated normalised figures p_e (default J/K, K_fv/K, T_c/K; the spring from the
prior, e.g. the hysteresis method).  The cost (Rao, Rawlings & Mayne 2003) is

    Σ_k ((y_k − θ_k(z))/σ_θ)²  +  ‖L·(z − z̄)‖²

with θ_k(z) the model's angle by single shooting through the window and the arrival cost
‖L(z − z̄)‖²: z̄ is the previous window's solution (its parameters, and its state propagated to the
new window start), L the Cholesky factor of the previous window's Gauss–Newton information JᵀJ,
inflated by ``arrival_forgetting`` so that old data fade (for the first window: the prior with
``prior_rel_std``).  Parameters are box-bounded (``bounds_rel`` × prior) by projection.

Model: the smooth model's spring (:func:`mpc_throttle.model.smooth.smooth_spring_torque`, in
K-normalised form: K = 1, torques in %), with Coulomb friction by time stepping — the velocity
loses the friction impulse towards zero and stops there (see :mod:`.smooth_np`) — so the model
sticks like the plant; the tanh friction of the smooth model would creep through the stuck phases
of closed-loop data and bias T_c/K.  Heun substeps (``substeps``).

Solver: Levenberg–Marquardt with the exact Jacobian of the residuals by forward-mode JAX
(``jax.jacfwd`` through the ``lax.scan`` of the window), a fixed number of iterations per window,
warm-started from the previous window: the whole window solve is one jitted function.  The cost
per window is printed by ``benchmarks/bench_ident.py`` (it must allow ≥ 20 Hz with a 1 s window).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import preset

from .logs import Log
from .online import prior_vector
from .regressors import NAMES, noise_sigma
from .result import IdentResult, normalised_from

__all__ = ["MHESettings", "MovingHorizonEstimator", "fit_mhe"]


class MHEError(ValueError):
    """Bad MHE settings or data."""


@dataclass(frozen=True)
class MHESettings:
    """Settings of the moving-horizon estimator.

    Attributes:
        window_s: window length [s].  stride_s: shift between windows [s] (1/stride = rate).
        estimate: estimated normalised figures (subset of ``NAMES``).
        substeps: Heun substeps per sample [-].
        iterations: LM iterations per window [-] (warm-started, so a few suffice).
        first_passes: repetitions of those iterations on the first window (no warm start) [-].
        lm_damping: initial Levenberg–Marquardt damping μ [-] (relative to diag JᵀJ).
        prior_rel_std: std of the first window's parameter prior, relative to the prior value [-].
        state_std: std of the arrival state (θ [rad], ω [rad/s]).
        arrival_forgetting: factor (≤ 1) on the information carried to the next window [-].
        bounds_rel: (low, high) factors on the prior values bounding each estimated figure [-].
        eps_theta: spring-kink smoothing [rad].
        sigma_theta: measurement std [rad]; None: from the log (floor 2e-5 rad).
    """

    window_s: float = 1.0
    stride_s: float = 0.05
    estimate: tuple[str, ...] = ("J_K", "K_fv_K", "T_c_K")
    substeps: int = 2
    iterations: int = 3
    first_passes: int = 8
    lm_damping: float = 1e-3
    prior_rel_std: float = 0.3
    state_std: tuple[float, float] = (math.radians(0.05), 0.5)
    arrival_forgetting: float = 0.9
    bounds_rel: tuple[float, float] = (0.2, 5.0)
    eps_theta: float = 2e-3
    sigma_theta: float | None = None

    def __post_init__(self) -> None:
        bad = [e for e in self.estimate if e not in NAMES]
        if bad or not self.estimate:
            raise MHEError(f"estimate must be a non-empty subset of {NAMES}, got {self.estimate!r}")
        if not (self.window_s > 0 and self.stride_s > 0 and self.substeps >= 1 and self.iterations >= 1):
            raise MHEError("window_s, stride_s must be > 0 s and substeps, iterations ≥ 1")
        if not (0 < self.arrival_forgetting <= 1 and 0 < self.bounds_rel[0] < 1 < self.bounds_rel[1]):
            raise MHEError("need 0 < arrival_forgetting ≤ 1 and bounds_rel = (low < 1 < high)")


@functools.lru_cache(maxsize=8)
def _build(s: MHESettings, dt: float, N: int):
    """The jitted window solver for one settings/window length (the prior is an argument, so
    throttles with different priors share one compilation)."""
    from mpc_throttle._jax import jax, jnp
    from mpc_throttle.model.smooth import smooth_spring_torque

    idx = np.array([NAMES.index(e) for e in s.estimate])
    h = dt / s.substeps
    lo = jnp.asarray(s.bounds_rel[0] * np.ones(len(idx)))
    hi = jnp.asarray(s.bounds_rel[1] * np.ones(len(idx)))

    def params_of(q, c):
        full, scale_j, lh_m, lh_p, th_min, th_max = c
        v = full.at[idx].set(q * scale_j)
        # K = 1: torques are the normalised ones [%] (ThrottleParams skips validation on tracers).
        return ThrottleParams(J=v[0], K=1.0, K_fv=v[1], T_c=v[2], theta_lh_minus=lh_m, theta_lh_plus=lh_p,
                              m_lh_minus=v[3], m_lh_plus=v[4], k_minus=v[5], k_plus=v[6],
                              theta_min=th_min, theta_max=th_max)

    def simulate(z, u, c):
        p = params_of(z[2:], c)
        stops = (c[4], c[5])
        fimp = h * p.T_c / p.J

        def acc(th, om, uk):
            return (uk - smooth_spring_torque(p, th, s.eps_theta) - p.K_fv * om) / p.J

        def sub(x, uk):
            th, om = x
            a0 = acc(th, om, uk)
            a1 = acc(th + h * om, om + h * a0, uk)
            om_star = om + 0.5 * h * (a0 + a1)
            om_new = jnp.sign(om_star) * jnp.maximum(jnp.abs(om_star) - fimp, 0.0)
            th_new = th + 0.5 * h * (om + om_new)
            out = ((th_new >= stops[1]) & (om_new > 0)) | ((th_new <= stops[0]) & (om_new < 0))
            return (jnp.clip(th_new, stops[0], stops[1]), jnp.where(out, 0.0, om_new))

        def body(x, uk):
            uk = jnp.clip(uk, -100.0, 100.0)
            th_k = x[0]
            for _ in range(s.substeps):
                x = sub(x, uk)
            return x, (th_k, x)

        _, (ths, xs) = jax.lax.scan(body, (z[0], z[1]), u)
        return ths, xs

    def residuals(z, u, y, zbar, L, sig, c):
        ths, _ = simulate(z, u, c)
        return jnp.concatenate([(y - ths) / sig, L @ (z - zbar)])

    jac = jax.jacfwd(residuals)

    def solve(z0, u, y, zbar, L, sig, mu0, consts):
        def cost(z):
            r = residuals(z, u, y, zbar, L, sig, consts)
            return r @ r

        def it(_, carry):
            z, mu, c = carry
            r = residuals(z, u, y, zbar, L, sig, consts)
            Jm = jac(z, u, y, zbar, L, sig, consts)
            A = Jm.T @ Jm
            g = Jm.T @ r
            dz = -jnp.linalg.solve(A + mu * jnp.diag(jnp.diag(A)) + 1e-12 * jnp.eye(A.shape[0]), g)
            zn = z + dz
            zn = zn.at[2:].set(jnp.clip(zn[2:], lo, hi))
            cn = cost(zn)
            better = cn < c
            return (jnp.where(better, zn, z), jnp.where(better, mu * 0.3, mu * 10.0), jnp.where(better, cn, c))

        z, mu, c = jax.lax.fori_loop(0, s.iterations, it, (z0, mu0, cost(z0)))
        Jm = jac(z, u, y, zbar, L, sig, consts)
        _, xs = simulate(z, u, consts)
        return z, Jm.T @ Jm, c, xs

    return jax.jit(solve)


class MovingHorizonEstimator:
    """Window-by-window MHE: ``est.solve_window(u, y)`` per window (stateful arrival cost).

    Args:
        prior: parameters to start from (spring, K, edges and stops kept).
        dt: sample period [s].
        settings: :class:`MHESettings`.
        sigma_theta: measurement std [rad].
    """

    def __init__(self, prior: ThrottleParams, dt: float, settings: MHESettings = MHESettings(),
                 sigma_theta: float = 5e-5):
        self.settings = s = settings
        self.prior = prior
        self.dt = float(dt)
        self.N = int(round(s.window_s / dt))
        self.stride = max(int(round(s.stride_s / dt)), 1)
        if self.N < 10:
            raise MHEError(f"the window ({s.window_s} s) holds only {self.N} samples at dt = {dt} s")
        from mpc_throttle._jax import jnp

        self._solve = _build(s, self.dt, self.N)
        idx = np.array([NAMES.index(e) for e in s.estimate])
        full = prior_vector(prior)
        self._scale = np.abs(full[idx])  # the figures are solved as p/p_prior
        self._consts = (jnp.asarray(full), jnp.asarray(self._scale), float(prior.theta_lh_minus),
                        float(prior.theta_lh_plus), float(prior.theta_min), float(prior.theta_max))
        k = len(s.estimate)
        self.sig = float(sigma_theta)
        self.z = None
        info = np.zeros((k + 2, k + 2))
        info[0, 0] = 1.0 / s.state_std[0] ** 2
        info[1, 1] = 1.0 / s.state_std[1] ** 2
        info[2:, 2:] = np.eye(k) / s.prior_rel_std**2
        self.info = info
        self.zbar_params = np.ones(k)
        self.windows = 0

    def solve_window(self, u: np.ndarray, y: np.ndarray, x0_guess: tuple[float, float] | None = None,
                     passes: int = 1) -> np.ndarray:
        """Solve one window of N samples; returns z = (θ₀, ω₀, p_e/p_prior).

        ``passes`` > 1 repeats the LM iterations from the last iterate (same arrival cost), e.g.
        for the first window, which starts from the prior rather than from a warm start.
        """
        from mpc_throttle._jax import jnp

        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        if u.shape != (self.N,) or y.shape != (self.N,):
            raise MHEError(f"a window needs {self.N} samples of u and y, got {u.shape} and {y.shape}")
        if self.z is None or x0_guess is not None:
            th0, om0 = (float(y[0]), 0.0) if x0_guess is None else x0_guess
            zbar = np.concatenate([[th0, om0], self.zbar_params])
        else:
            zbar = self.z
        L = np.linalg.cholesky(self.info + 1e-12 * np.eye(self.info.shape[0])).T
        z = jnp.asarray(zbar)
        for _ in range(max(int(passes), 1)):
            z, A, c, xs = self._solve(z, jnp.asarray(u), jnp.asarray(y), jnp.asarray(zbar),
                                      jnp.asarray(L), self.sig, self.settings.lm_damping, self._consts)
        z = np.asarray(z)
        A = np.asarray(A)
        self.last_cost = float(c)
        self.last_info = A
        # Arrival for the next window: the state at the stride, the parameters, forgotten information.
        th_s, om_s = (np.asarray(xs[0]), np.asarray(xs[1]))
        k = self.stride - 1
        self.z = np.concatenate([[float(th_s[k]), float(om_s[k])], z[2:]])
        # The information a window passes on is scaled by the residual variance it achieved
        # (σ̂²/σ² = cost/N when above 1): a window the model cannot fit yet (not converged, or a
        # disturbance) is not allowed to lock the estimate in through an overconfident arrival cost.
        info = self.settings.arrival_forgetting * A * min(1.0, self.N / max(float(c), 1e-12))
        sd = self.settings.state_std
        info[:2, :] = 0.0
        info[:, :2] = 0.0
        info[0, 0] = 1.0 / sd[0] ** 2
        info[1, 1] = 1.0 / sd[1] ** 2
        self.info = info
        self.windows += 1
        self.z_window = z
        return z

    def estimate(self) -> dict[str, float]:
        """Current estimate of the estimated figures (absolute normalised values)."""
        z = self.z_window
        return {n: float(q * sc) for n, q, sc in zip(self.settings.estimate, z[2:], self._scale)}

    def std(self) -> dict[str, float]:
        """Std of the estimate: inverse Gauss–Newton information, scaled by the residual variance
        when the fit is worse than the noise model says, and by the kernel-free correlation of
        residuals (model error is correlated over a transient: a factor 10 is assumed)."""
        cov = np.linalg.inv(self.last_info + 1e-12 * np.eye(self.last_info.shape[0]))
        cov = cov * max(self.last_cost / self.N, 1.0) * 10.0
        return {n: float(math.sqrt(max(cov[i + 2, i + 2], 0.0)) * sc)
                for i, (n, sc) in enumerate(zip(self.settings.estimate, self._scale))}


def fit_mhe(log: Log, prior: ThrottleParams | None = None, *, K: float | None = None,
            settings: MHESettings = MHESettings()) -> IdentResult:
    """Run the MHE over a log (windows every ``stride_s``); the result is the last window's."""
    pr = preset("new") if prior is None else prior
    s = settings
    dt = log.require_uniform()
    sig = s.sigma_theta if s.sigma_theta is not None else max(noise_sigma(log.theta_rad), 2e-5)
    est = MovingHorizonEstimator(pr, dt, s, sig)
    N, stride = est.N, est.stride
    if len(log) < N:
        raise MHEError(f"the log has {len(log)} samples, fewer than one {s.window_s} s window ({N})")
    trace = []
    for start in range(0, len(log) - N + 1, stride):
        est.solve_window(log.u_pct[start:start + N], log.theta_rad[start:start + N],
                         passes=s.first_passes if start == 0 else 1)
        trace.append([est.estimate()[n] for n in s.estimate])
    values = est.estimate()
    nrm = normalised_from(pr, **values)
    diag = {"windows": est.windows, "window_samples": N, "stride_samples": stride, "trace": np.asarray(trace),
            "last_cost": est.last_cost}
    return IdentResult("mhe", nrm, est.std(), tuple(s.estimate), float(pr.K if K is None else K), diag)
