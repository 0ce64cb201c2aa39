"""Moving-horizon estimation (MHE) of state and parameters on the smooth JAX model.

Over a window of N samples (default 1 s) the decision variables are the window's initial state
(θ₀, ω₀) and the estimated normalised figures p_e (default J/K, K_fv/K, T_c/K; the spring from the
prior, e.g. the hysteresis method).  The cost (Rao, Rawlings & Mayne 2003) is

    Σ_k ((y_k − θ_k(z))/σ_θ)²  +  ‖L·(z − z̄)‖²

with θ_k(z) the model's angle by single shooting through the window and the arrival cost
‖L(z − z̄)‖²: z̄ is the previous window's solution (its parameters, and its state propagated to the
new window start), L the Cholesky factor of the Gauss–Newton information of the data *before* the
new window (the arrival rows and the first ``stride`` samples of the previous window — passing the
whole window's information would count each sample N/stride times), times ``arrival_forgetting``
per 50 ms so that old data fade (for the first window: the prior with ``prior_rel_std``).
Parameters are box-bounded (``bounds_rel`` × prior; estimated limp-home edges within
``edge_range_deg``) by projection.

Offline (:func:`fit_mhe`), three things make the result hold on real logs:

* the log is screened and cut at gaps (:mod:`.screen`), and windows never span a gap;
* the spring comes from the log, not the prior: batch LS on the same samples fixes the spring
  lines outside limp-home (and the edges when enough rows slide through the band), and what it
  cannot determine is reported as not identifiable — an MHE started from a spring unlike the
  throttle's biases J/K, K_fv/K and T_c/K by 3–50 % while reporting a std of a few percent;
* the reported std is the statistical one (inverse information) plus, in quadrature, how far the
  estimate moved within its own memory over the last windows (what the information does not see:
  few warm-started iterations, excitation that changes from step to step), plus the estimator's
  own bias, measured by replaying the log's duty on the exact plant with the estimated figures and
  the measured noise and estimating again (a parametric bootstrap).

Model: the smooth model's spring (:func:`mpc_throttle.model.smooth.smooth_spring_torque`, in
K-normalised form: K = 1, torques in %), with Coulomb friction by time stepping — the velocity
loses the friction impulse towards zero and stops there (see :mod:`.smooth_np`) — so the model
sticks like the plant; the tanh friction of the smooth model would creep through the stuck phases
of closed-loop data and bias T_c/K.  Heun substeps (``substeps``), whose predictor loses the
friction impulse as the corrector does (without it, a first-order splitting error biased T_c/K by
−2.6 % at 2 substeps, −1.3 % at 4).

Solver: Levenberg–Marquardt with the exact Jacobian of the residuals by forward-mode JAX
(``jax.jacfwd`` through the ``lax.scan`` of the window), a fixed number of iterations per window,
warm-started from the previous window: the whole window solve is one jitted function.  The cost
per window is printed by ``benchmarks/bench_ident.py`` (it must allow ≥ 20 Hz with a 1 s window).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import preset

from .logs import Log
from .online import prior_vector
from .regressors import NAMES
from .result import IdentResult, normalised_from
from .screen import usable_segments

__all__ = ["MHESettings", "MovingHorizonEstimator", "fit_mhe", "MHE_NAMES"]

#: What the MHE can estimate: the normalised figures and the limp-home edges [rad].
MHE_NAMES = NAMES + ("theta_lh_minus", "theta_lh_plus")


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
        arrival_forgetting: factor (≤ 1) on the information carried on, per 50 ms of data [-].
        bounds_rel: (low, high) factors on the prior values bounding each estimated figure [-].
        eps_theta: spring-kink smoothing [rad].
        sigma_theta: measurement std [rad]; None: from the log (floor 2e-5 rad).
        spring_from_log: take the spring figures (and the limp-home edges when the log determines
            them) from the log by batch LS instead of from the prior (:func:`fit_mhe`).
        edge_range_deg: bounds of estimated limp-home edges [°]: the published limp-home positions
            of DV-E5-class throttles (the fleet's constraint, :mod:`mpc_throttle.model.fleet`).
        edge_prior_std_deg: prior std of estimated limp-home edges [°] (unit-to-unit spread and wear
            of the limp-home position, :mod:`mpc_throttle.model.fleet`).
        estimate_edges: with ``spring_from_log``, estimate the edges when batch LS cannot place
            them, so that their uncertainty reaches the other figures' std.
        bias_check: measure the estimator's own bias by a replay on the exact plant and add it to
            the std (:func:`fit_mhe`); doubles the cost.
        identified_ratio: a figure is identified when its std is below this fraction of its prior std.
        seed: seed of the replay's noise.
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
    spring_from_log: bool = True
    edge_range_deg: tuple[float, float] = (5.0, 16.0)
    edge_prior_std_deg: float = 1.0
    estimate_edges: bool = False
    bias_check: bool = True
    identified_ratio: float = 0.3
    seed: int = 0

    def __post_init__(self) -> None:
        bad = [e for e in self.estimate if e not in MHE_NAMES]
        if bad or not self.estimate:
            raise MHEError(f"estimate must be a non-empty subset of {MHE_NAMES}, got {self.estimate!r}")
        if not (self.window_s > 0 and self.stride_s > 0 and self.substeps >= 1 and self.iterations >= 1):
            raise MHEError("window_s, stride_s must be > 0 s and substeps, iterations ≥ 1")
        if not (0 < self.arrival_forgetting <= 1 and 0 < self.bounds_rel[0] < 1 < self.bounds_rel[1]):
            raise MHEError("need 0 < arrival_forgetting ≤ 1 and bounds_rel = (low < 1 < high)")


def _build(s: MHESettings, dt: float, N: int):
    """The jitted window solver for one settings/window length (the prior is an argument, so
    throttles with different priors share one compilation; settings that do not shape the solver
    share it too)."""
    return _build_solver(tuple(s.estimate), int(s.substeps), int(s.iterations), float(s.eps_theta),
                         tuple(s.bounds_rel), float(dt), int(N))


@functools.lru_cache(maxsize=8)
def _build_solver(estimate, substeps, iterations, eps_theta, bounds_rel, dt, N):
    s = _SolverSettings(estimate, substeps, iterations, eps_theta, bounds_rel)
    from mpc_throttle._jax import jax, jnp
    from mpc_throttle.model.smooth import smooth_spring_torque

    idx = np.array([MHE_NAMES.index(e) for e in s.estimate])
    h = dt / s.substeps

    def params_of(q, c):
        full, scale_j, lh_m0, lh_p0, th_min, th_max, _, _ = c
        v = full.at[idx].set(q * scale_j)
        # The limp-home edges move along the spring lines outside the band: m_lh± are the lines'
        # values at the prior's edges (what the data outside the band fix), and the preload at an
        # edge θ is that line evaluated at θ.  The band keeps at least 0.2° (distinct kinks).
        lh_m = jnp.clip(v[7], th_min + 1e-3, th_max - 1e-2)
        lh_p = jnp.clip(v[8], lh_m + 3.5e-3, th_max - 1e-3)
        v = v.at[3].set(v[3] + v[5] * (lh_m0 - lh_m)).at[4].set(v[4] + v[6] * (lh_p - lh_p0))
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
            # The predictor loses the friction impulse too (as the corrector below does): without
            # it the viscous term at the predicted velocity misses K_fv·impulse every substep, a
            # splitting error first order in h (T_c/K −2.6 % at 2 substeps on closed-loop steps).
            om_p = om + h * a0
            om_p = jnp.sign(om_p) * jnp.maximum(jnp.abs(om_p) - fimp, 0.0)
            a1 = acc(th + h * om, om_p, uk)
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

    def solve(z0, u, y, zbar, L, sig, mu0, consts, first):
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
            zn = zn.at[2:].set(jnp.clip(zn[2:], consts[6], consts[7]))
            cn = cost(zn)
            better = cn < c
            return (jnp.where(better, zn, z), jnp.where(better, mu * 0.3, mu * 10.0), jnp.where(better, cn, c))

        z, mu, c = jax.lax.fori_loop(0, s.iterations, it, (z0, mu0, cost(z0)))
        Jm = jac(z, u, y, zbar, L, sig, consts)
        _, xs = simulate(z, u, consts)
        # information of the data before the next window's start: the arrival rows and the first
        # `stride` samples (``first`` = 1 there, 0 after); the rest is seen again by the next window
        n = u.shape[0]
        Js, Ja = Jm[:n], Jm[n:]
        A_pass = (Js * first[:, None]).T @ Js + Ja.T @ Ja
        return z, Jm.T @ Jm, A_pass, c, xs

    return jax.jit(solve)


@dataclass(frozen=True)
class _SolverSettings:
    estimate: tuple[str, ...]
    substeps: int
    iterations: int
    eps_theta: float
    bounds_rel: tuple[float, float]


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
        self._first = jnp.asarray((np.arange(self.N) < self.stride).astype(float))
        idx = np.array([MHE_NAMES.index(e) for e in s.estimate])
        full = np.concatenate([prior_vector(prior), [float(prior.theta_lh_minus), float(prior.theta_lh_plus)]])
        self._scale = np.abs(full[idx])  # the figures are solved as p/p_prior
        lo = np.full(len(idx), s.bounds_rel[0])
        hi = np.full(len(idx), s.bounds_rel[1])
        for j, name in enumerate(s.estimate):
            if name.startswith("theta"):  # the edges stay in the published limp-home range
                lo[j], hi[j] = (math.radians(a) / self._scale[j] for a in s.edge_range_deg)
        self._bounds = (lo, hi)
        self._consts = (jnp.asarray(full), jnp.asarray(self._scale), float(prior.theta_lh_minus),
                        float(prior.theta_lh_plus), float(prior.theta_min), float(prior.theta_max),
                        jnp.asarray(lo), jnp.asarray(hi))
        k = len(s.estimate)
        self.sig = float(sigma_theta)
        self.z = None
        info = np.zeros((k + 2, k + 2))
        info[0, 0] = 1.0 / s.state_std[0] ** 2
        info[1, 1] = 1.0 / s.state_std[1] ** 2
        rel = np.array([math.radians(s.edge_prior_std_deg) / sc if n.startswith("theta") else s.prior_rel_std
                        for n, sc in zip(s.estimate, self._scale)])
        info[2:, 2:] = np.diag(1.0 / rel**2)
        self.prior_rel = rel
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
            # a first window, or a restart after a gap: the state from the reading, the parameters
            # (and their information) from what the estimator has learnt so far
            th0, om0 = (float(y[0]), 0.0) if x0_guess is None else x0_guess
            params = self.zbar_params if self.z is None else self.z[2:]
            zbar = np.concatenate([[th0, om0], params])
        else:
            zbar = self.z
        L = np.linalg.cholesky(self.info + 1e-12 * np.eye(self.info.shape[0])).T
        z = jnp.asarray(zbar)
        for _ in range(max(int(passes), 1)):
            z, A, A_pass, c, xs = self._solve(z, jnp.asarray(u), jnp.asarray(y), jnp.asarray(zbar),
                                              jnp.asarray(L), self.sig, self.settings.lm_damping, self._consts,
                                              self._first)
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
        # Only the information of the samples the next window no longer sees is passed on (with
        # overlapping windows, passing the whole window's would count every sample N/stride times
        # and make the std too small by about √(N/stride)).  Forgetting is per 50 ms of data.
        lam = self.settings.arrival_forgetting ** (self.stride * self.dt / 0.05)
        info = lam * np.asarray(A_pass) * min(1.0, self.N / max(float(c), 1e-12))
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
        out = {n: float(q * sc) for n, q, sc in zip(self.settings.estimate, z[2:], self._scale)}
        # the edges as the model uses them (ordered, at least 0.2° apart)
        lm = out.get("theta_lh_minus", float(self.prior.theta_lh_minus))
        if "theta_lh_plus" in out:
            out["theta_lh_plus"] = max(out["theta_lh_plus"], lm + 3.5e-3)
        return out

    def std(self) -> dict[str, float]:
        """Statistical std of the estimate: inverse Gauss–Newton information (window and arrival),
        scaled by the residual variance when the fit is worse than the noise model says.  It does
        not contain the model's own bias; :func:`fit_mhe` adds that (``bias_check``)."""
        cov = np.linalg.inv(self.last_info + 1e-12 * np.eye(self.last_info.shape[0]))
        cov = cov * max(self.last_cost / self.N, 1.0)
        return {n: float(math.sqrt(max(cov[i + 2, i + 2], 0.0)) * sc)
                for i, (n, sc) in enumerate(zip(self.settings.estimate, self._scale))}


_SPRING = ("m_lh_minus_K", "m_lh_plus_K", "k_minus_K", "k_plus_K")


def _run(segs: list[Log], prior: ThrottleParams, s: MHESettings, sig: float):
    """The MHE over the pieces of a log: windows every stride inside each piece, the state
    restarted from the reading after a gap, the parameters carried over."""
    est = MovingHorizonEstimator(prior, segs[0].dt, s, sig)
    trace = []
    for seg in segs:
        N, stride = est.N, est.stride
        for start in range(0, len(seg) - N + 1, stride):
            first = start == 0
            est.solve_window(seg.u_pct[start:start + N], seg.theta_rad[start:start + N],
                             x0_guess=(float(seg.theta_rad[start]), 0.0) if first else None,
                             passes=s.first_passes if first else 1)
            trace.append([est.estimate()[n] for n in s.estimate])
    return est, np.asarray(trace)


def _preloads_at_edges(base: ThrottleParams, values: dict[str, float]) -> dict[str, float]:
    """``values`` with m_lh±/K moved along the spring lines from ``base``'s edges to the edges in
    ``values`` (as the MHE's model does), ready for :func:`.result.normalised_from`."""
    n = base.normalised()
    out = dict(values)
    lm = values.get("theta_lh_minus", float(base.theta_lh_minus))
    lp = values.get("theta_lh_plus", float(base.theta_lh_plus))
    m_m = values.get("m_lh_minus_K", n.m_lh_minus_K)
    m_p = values.get("m_lh_plus_K", n.m_lh_plus_K)
    out["m_lh_minus_K"] = m_m + values.get("k_minus_K", n.k_minus_K) * (float(base.theta_lh_minus) - lm)
    out["m_lh_plus_K"] = m_p + values.get("k_plus_K", n.k_plus_K) * (lp - float(base.theta_lh_plus))
    return out


def _replay(segs: list[Log], p: ThrottleParams, sig: float, seed: int) -> list[Log]:
    """The exact plant with parameters ``p`` driven by each piece's duty, read with white noise σ:
    data like the log's, from a throttle whose figures are known."""
    from mpc_throttle.model.plant import simulate_jit

    rng = np.random.default_rng(seed)
    out = []
    for seg in segs:
        th0 = float(seg.theta_rad[0])
        xs = simulate_jit(p, (th0, 0.0), np.clip(seg.u_pct, -100.0, 100.0), dt=seg.dt, substeps=10)
        th = np.concatenate([[th0], np.asarray(xs.theta)[:-1]]) + sig * rng.standard_normal(len(seg))
        out.append(Log(seg.time_s, seg.u_pct, th))
    return out


def fit_mhe(log: Log, prior: ThrottleParams | None = None, *, K: float | None = None,
            settings: MHESettings = MHESettings()) -> IdentResult:
    """Run the MHE over a log (windows every ``stride_s``); the result is the last window's.

    * The log is screened (:mod:`.screen`) and cut at gaps; windows never span one.
    * ``spring_from_log``: the spring figures and, when the log crosses the band enough, the
      limp-home edges come from the log itself (batch LS on the same samples) rather than from the
      prior; the ones the log does not determine are reported as not identifiable and kept from
      the prior.
    * ``bias_check``: the estimator's own bias at this estimate — the MHE's model (smoothed
      kinks, substeps) against the exact plant — is measured by replaying the log's duty on the
      exact plant with the estimated figures and the measured noise, and estimating again
      (parametric bootstrap); the difference is added to the reported std in quadrature.
    """
    pr = preset("new") if prior is None else prior
    s = settings
    N = int(round(s.window_s / log.dt))
    segs, screening = usable_segments(log, pr, N, "MHE")
    sig = s.sigma_theta if s.sigma_theta is not None else max(screening.sigma, 2e-5)
    base, from_log, spring_std, notes, pre = pr, {}, {}, [], None
    edges = ("theta_lh_minus", "theta_lh_plus")
    if s.spring_from_log:
        from .batch_ls import fit_batch_ls

        pre = fit_batch_ls(screening.log, pr)
        from_log = {k: pre.figure(k) for k in _SPRING + edges if k in pre.identified and k not in s.estimate}
        spring_std = {k: pre.std[k] for k in from_log}
        base = ThrottleParams.from_normalised(normalised_from(pr, **from_log), float(pr.K))
        lost = [k for k in _SPRING if k not in from_log and k not in s.estimate]
        if lost:
            notes.append(f"{', '.join(lost)}: not identifiable from this log (the plate does not slide far enough "
                         "on that side of limp-home); the prior's value is kept")
    if s.spring_from_log and s.estimate_edges and "theta_lh_minus" not in from_log:
        # batch LS cannot place the kinks (too few rows slide through the band): the MHE
        # estimates them along the spring lines the data fixed, from their prior spread, so that
        # what the log leaves unknown about them shows in every figure's std
        s = replace(s, estimate=tuple(s.estimate) + tuple(e for e in edges if e not in s.estimate))
    est, trace = _run(segs, base, s, sig)
    values = est.estimate()
    stat = est.std()
    bias = {k: 0.0 for k in values}
    if s.bias_check:
        truth = ThrottleParams.from_normalised(normalised_from(base, **_preloads_at_edges(base, values)),
                                               float(pr.K))
        again, _ = _run(_replay(segs, truth, sig, s.seed), base, s, sig)
        bias = {k: again.estimate()[k] - values[k] for k in values}
    # How far the estimate moved within its own memory (the last window plus the arrival cost's
    # 1/(1 − λ) strides): noise that the Gauss–Newton information does not show (a few
    # warm-started iterations per window, excitation that changes from step to step), and an
    # estimate that has not settled yet.
    lam = s.arrival_forgetting ** (est.stride * est.dt / 0.05)
    memory = int(math.ceil(est.N / est.stride + 1.0 / max(1.0 - lam, 1e-3)))
    recent = trace[-max(min(memory, len(trace)), 2):]
    final = np.array([values[k] for k in s.estimate])
    wander = {k: float(np.sqrt(np.mean((recent[:, j] - final[j]) ** 2))) for j, k in enumerate(s.estimate)}
    # Cross-check against batch LS on the same samples (equation error on sliding rows, no
    # simulation, the band left out when its edges are unknown): a disagreement is model error the
    # MHE alone cannot see — typically a limp-home band unlike the prior's in which the plate rests
    # — and it goes into the std.
    cross = {k: values[k] - pre.figure(k) for k in values if s.spring_from_log and k in pre.identified}
    std = {k: float(math.sqrt(stat[k] ** 2 + wander[k] ** 2 + bias[k] ** 2 + cross.get(k, 0.0) ** 2))
           for k in values}
    big = [k for k, d in cross.items()
           if abs(d) > 2.0 * math.sqrt(stat[k] ** 2 + wander[k] ** 2 + bias[k] ** 2 + pre.std.get(k, 0.0) ** 2)]
    if big:
        notes.append("MHE and batch LS disagree on " + ", ".join(f"{k} by {100 * cross[k] / pre.figure(k):+.1f} %"
                                                               for k in big)
                     + " (beyond their std, which now includes the difference): the MHE's model does not fit "
                     "part of this log — e.g. the plate rests in a limp-home band unlike the prior's")
    # identified: the log cut the std below identified_ratio × the prior's
    prior_std = {n: r * sc for n, r, sc in zip(s.estimate, est.prior_rel, est._scale)}
    ident = [k for k in s.estimate if std[k] < s.identified_ratio * prior_std[k]]
    not_ident = [k for k in s.estimate if k not in ident]
    # a figure the MHE cannot settle but batch LS determined on the same samples: batch LS's value,
    # with the disagreement in its std
    fallback = [k for k in not_ident if pre is not None and k in pre.identified and k in cross]
    for k in fallback:
        spring_std[k] = float(math.hypot(pre.std[k], cross[k]))
        from_log[k] = pre.figure(k)
    if fallback:
        notes.append(f"{', '.join(fallback)}: the MHE could not settle them on this log; batch LS's values on the "
                     "same samples are given, their std including the disagreement")
    not_ident = [k for k in not_ident if k not in fallback]
    if not_ident:
        notes.append(f"{', '.join(not_ident)}: not identifiable from this log (std ≥ {s.identified_ratio:g} × the "
                     "prior's); the prior's value is kept")
    kept = {k: values[k] for k in ident}
    if any(e in kept for e in edges):
        # the preloads follow the spring lines to the identified edges (and their std takes the
        # edge's uncertainty times the line's slope)
        moved = _preloads_at_edges(base, {**from_log, **kept})
        for m, k_name, e in (("m_lh_minus_K", "k_minus_K", "theta_lh_minus"),
                             ("m_lh_plus_K", "k_plus_K", "theta_lh_plus")):
            if e in kept and m not in s.estimate:
                kept[m] = moved[m]
                sd_m = spring_std.get(m, 0.0)
                spring_std[m] = float(math.hypot(sd_m, float(getattr(base.normalised(), k_name)) * std[e]))
                from_log.setdefault(m, kept[m])
    elif s.spring_from_log and "theta_lh_minus" not in from_log:
        notes.append("theta_lh_minus, theta_lh_plus: the limp-home edges are not identifiable from this log; the "
                     "prior's edges are used, so m_lh±/K are the spring lines at those edges — run the hysteresis "
                     "method on a sweep for them")
    keep = {**from_log, **kept}
    nrm = normalised_from(pr, **keep)
    stds = {**{k: v for k, v in spring_std.items() if k in keep}, **{k: std[k] for k in kept}}
    diag = {"windows": est.windows, "window_samples": est.N, "stride_samples": est.stride, "trace": trace,
            "last_cost": est.last_cost, "segments": len(segs), **screening.summary(),
            "estimated": tuple(dict.fromkeys(tuple(s.estimate) + ((_SPRING + edges) if s.spring_from_log else ()))),
            "not_identified": "\n".join(notes), "std_statistical": stat, "model_bias": bias, "std_wander": wander,
            "cross_check": cross,
            "spring_from_log": sorted(from_log)}
    return IdentResult("mhe", nrm, stds, tuple(keep), float(pr.K if K is None else K), diag)
