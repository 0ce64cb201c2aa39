"""The throttle MPC with its weights and observer noise as traced values: the QP solved in JAX.

The catalogue's MPC (:mod:`mpc_throttle.control.mpc`) is the condensed QP of
:func:`mpc_throttle.control.mpc.qp.build_qp`, built in NumPy (the terminal weight by SciPy's DARE,
the explicit table by the multi-parametric exploration, the observer gain by SciPy's DARE).  None
of that is differentiable in the weights.  This module rebuilds the same QP and observer in JAX
from the weights, and solves the QP in the loop with a differentiable solver:

* **The QP** (same H, F and preview map Π as ``build_qp``; tests/test_tune_mpc.py compares them
  to the NumPy form): the move-blocked horizon, the DARE terminal weight P of (Φ, Γ, Q, r_u), the
  reference preview.  Only the input bounds |w_j + c| ≤ 100 are kept: the soft angle limits of the
  full QP sit 0.5° inside the end stops, with a slack whose exact penalty makes it zero whenever
  they are not reached, and the shaped reference is clipped to them, so on the drive-cycle windows
  the two QPs have the same solution except when the predicted plate would pass an end stop (the
  validation runs the full QP; docs/tuning.md).
* **The DAREs** (control and observer) by the structured doubling algorithm (Chu, Fan, Lin &
  Wang 2004), a fixed number of doublings: quadratic convergence, plain matrix algebra, so
  ``jax.grad`` goes through it.
* **The box QP** min ½wᵀHw + qᵀw, lo ≤ w ≤ hi by a primal–dual active-set iteration (Hintermüller,
  Ito & Kunisch 2002, semismooth Newton on w = clip(w − D⁻¹(Hw + q))) with the gradient stopped,
  then one solve of the KKT system *with the active set fixed*: w_F = −H_FF⁻¹(q_F + H_FA·w_A),
  w_A at its bound.  Away from degenerate points (a bound exactly reached with a zero multiplier)
  this is the implicit-function derivative of the KKT conditions: the exact gradient of the QP's
  solution in H, q and the bounds.  The solution itself is checked against an independent solver
  (SciPy's bounded least squares) in the tests.

The observer is the MPC's steady-state Kalman filter on (θ, ω, d)
(:func:`mpc_throttle.control.mpc.observer.observe`), its gain from the noise settings
σ_θ (the sensor's, fixed), σ_ω and σ_d (tuned: the ratios σ_ω/σ_θ, σ_d/σ_θ set the gain).
``QPMPC(sample_age=τ)`` (a measurement, not the catalogue's MPC) gives it the reading's age: the
reading is θ(t − τ) ≈ θ − τ·ω, so C = (1, −τ, 0) in the gain's DARE and the innovation is
y − (θ̂⁻ − τ·ω̂⁻); τ = 0 (default) is the catalogue's observer (``benchmarks.bench_tune --where``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.base import U_MAX
from mpc_throttle.control.mpc import MPCSettings
from mpc_throttle.control.mpc.observer import observe
from mpc_throttle.control.mpc.preview import PreviewMap, step_parameter
from mpc_throttle.control.mpc.qp import N_BASE, P_C, P_E, P_OMEGA, P_PREVIEW, P_WPREV
from mpc_throttle.control.setpoint import TrendSettings, trend_init, trend_preview, trend_step
from mpc_throttle.model.params import ThrottleParams

__all__ = ["QPMPC", "QPMPCState", "dare", "box_qp", "qp_matrices", "observer_model", "WEIGHTS"]

#: the tuned settings of the MPC (MPCSettings fields)
WEIGHTS = ("q_theta", "q_omega", "r_u", "r_du", "sigma_omega", "sigma_d")


def dare(A: Any, B: Any, Q: Any, R: Any, doublings: int = 40) -> Any:
    """The stabilising solution P of P = AᵀPA − AᵀPB(R + BᵀPB)⁻¹BᵀPA + Q (structured doubling)."""
    n = A.shape[0]
    eye = jnp.eye(n)
    G = B @ jnp.linalg.solve(R, B.T)

    def body(_, c):
        Ak, Gk, Hk = c
        W = eye + Gk @ Hk
        WA = jnp.linalg.solve(W, Ak)
        WG = jnp.linalg.solve(W, Gk)
        return Ak @ WA, Gk + Ak @ WG @ Ak.T, Hk + Ak.T @ Hk @ WA

    _, _, P = jax.lax.fori_loop(0, doublings, body, (A, G, Q))
    return 0.5 * (P + P.T)


def _masked_solve(H: Any, q: Any, free: Any, fixed: Any) -> Any:
    """w with w_F = −H_FF⁻¹(q_F + H_FA·w_A) and w_A = fixed (free: 1/0 per entry)."""
    Hm = H * jnp.outer(free, free) + jnp.diag(1.0 - free)
    rhs = free * (-q - H @ ((1.0 - free) * fixed)) + (1.0 - free) * fixed
    return jnp.linalg.solve(Hm, rhs)


def box_qp(H: Any, q: Any, lo: Any, hi: Any, max_iter: int = 24) -> Any:
    """argmin ½wᵀHw + qᵀw over lo ≤ w ≤ hi (H positive definite); differentiable (module docstring).

    The active set is found by a primal active-set method (Nocedal & Wright, Algorithm 16.3, on
    bounds): from the clipped unconstrained solution, solve the equality-constrained problem on
    the working set, step to the first blocking bound (add it) or, at the subproblem's optimum,
    drop the bound with the most negative multiplier; it stops at the KKT point (finite for a
    strictly convex QP) or after ``max_iter`` changes.  Then the one solve with that set fixed
    carries the gradient."""
    Hs, qs, ls, hs = (jax.lax.stop_gradient(a) for a in (H, q, lo, hi))
    n = qs.shape[0]
    ones = jnp.ones_like(qs)
    scale = 1e-10 * (1.0 + jnp.max(jnp.abs(hs)) + jnp.max(jnp.abs(ls)))
    w0 = jnp.clip(_masked_solve(Hs, qs, ones, 0.0 * ones), ls, hs)
    at_lo0, at_hi0 = w0 <= ls, w0 >= hs

    def cond(c):
        return jnp.logical_not(c[4]) & (c[3] < max_iter)

    def body(c):
        w, at_lo, at_hi, it, _ = c
        act = at_lo | at_hi
        ws = _masked_solve(Hs, qs, jnp.where(act, 0.0, 1.0), jnp.where(at_lo, ls, jnp.where(at_hi, hs, 0.0)))
        d = ws - w
        still = jnp.max(jnp.abs(d)) <= scale
        g = Hs @ ws + qs
        lam = jnp.where(at_lo, g, jnp.where(at_hi, -g, jnp.inf))
        j = jnp.argmin(lam)
        optimal = still & (lam[j] >= -scale * 1e3)
        # a step: the first blocking bound among the free variables
        to_lo = jnp.where(~act & (d < 0), (ls - w) / jnp.where(d < 0, d, -1.0), jnp.inf)
        to_hi = jnp.where(~act & (d > 0), (hs - w) / jnp.where(d > 0, d, 1.0), jnp.inf)
        alpha_i = jnp.minimum(to_lo, to_hi)
        k = jnp.argmin(alpha_i)
        alpha = jnp.clip(alpha_i[k], 0.0, 1.0)
        blocked = alpha_i[k] < 1.0
        onehot = jnp.arange(n) == k
        w_step = jnp.clip(w + alpha * d, ls, hs)
        lo_step = at_lo | (onehot & blocked & (to_lo <= to_hi))
        hi_step = at_hi | (onehot & blocked & (to_hi < to_lo))
        drop = jnp.arange(n) == j
        w1 = jnp.where(still, ws, w_step)
        lo1 = jnp.where(still, at_lo & ~(drop & ~optimal), lo_step)
        hi1 = jnp.where(still, at_hi & ~(drop & ~optimal), hi_step)
        return w1, lo1, hi1, it + 1, optimal

    w, at_lo, at_hi, _, _ = jax.lax.while_loop(cond, body, (w0, at_lo0, at_hi0, jnp.asarray(0), jnp.asarray(False)))
    act = at_lo | at_hi
    return _masked_solve(H, q, jnp.where(act, 0.0, 1.0), jnp.where(at_lo, lo, jnp.where(at_hi, hi, 0.0)))


def _compensated(p: ThrottleParams, dt: float) -> tuple[Any, Any]:
    """(Φ, Γ) of :func:`mpc_throttle.control.mpc.qp.compensated_model` in JAX."""
    a = p.K_fv / p.J
    b = p.K / p.J
    ea = jnp.exp(-a * dt)
    phi = jnp.array([[1.0, 0.0], [0.0, 0.0]]) + jnp.array([[0.0, 1.0], [0.0, 0.0]]) * ((1.0 - ea) / a) \
        + jnp.array([[0.0, 0.0], [0.0, 1.0]]) * ea
    gamma = jnp.stack([b / a * (dt - (1.0 - ea) / a), b / a * (1.0 - ea)])
    return phi, gamma


def qp_matrices(p: ThrottleParams, s: MPCSettings, w: dict[str, Any]) -> tuple[Any, Any, Any]:
    """(H, F, Π) of the move-blocked QP's w-part for parameters p, the structure of ``s`` and the
    weights ``w`` (traced values allowed): the same as ``build_qp``'s H[:M, :M], F[:M], preview."""
    phi, gamma = _compensated(p, s.dt)
    n_h, n_b = s.horizon, len(s.blocks)
    Q = jnp.diag(jnp.stack([w["q_theta"], w["q_omega"]]))
    P = dare(phi, gamma[:, None], Q, jnp.reshape(w["r_u"], (1, 1)))
    powers = [jnp.eye(2)]
    for _ in range(n_h):
        powers.append(phi @ powers[-1])
    Sx = jnp.concatenate(powers[1:], axis=0)  # (2N, 2)
    cols = [powers[i] @ gamma for i in range(n_h)]  # Φ^i Γ
    Su = jnp.stack([jnp.concatenate([cols[k - 1 - j] if j < k else jnp.zeros(2) for k in range(1, n_h + 1)])
                    for j in range(n_h)], axis=1)  # (2N, N)
    T = np.zeros((n_h, n_b))
    start = 0
    for i, length in enumerate(s.blocks):
        T[start:start + length, i] = 1.0
        start += length
    Qbar = jax.scipy.linalg.block_diag(*([Q] * (n_h - 1) + [P]))
    npar = N_BASE + (n_b if s.preview else 0)
    Ex = np.zeros((2, npar))
    Ex[0, P_E] = Ex[1, P_OMEGA] = 1.0
    D = np.eye(n_h) - np.eye(n_h, k=-1)
    e1 = np.zeros(n_h)
    e1[0] = 1.0
    SuT = Su @ T
    H = 2.0 * (SuT.T @ Qbar @ SuT + w["r_u"] * T.T @ T + w["r_du"] * T.T @ D.T @ D @ T)
    F = 2.0 * SuT.T @ Qbar @ Sx @ Ex
    F = F.at[:, P_WPREV].add(-2.0 * w["r_du"] * T.T @ D.T @ e1)
    E_R = np.zeros((2 * n_h, n_h + 1))
    for k in range(n_h):
        E_R[2 * k, k] = 1.0
        E_R[2 * k + 1, k + 1] = 1.0 / s.dt
        E_R[2 * k + 1, k] = -1.0 / s.dt
    Pi = -2.0 * SuT.T @ Qbar @ E_R
    if s.preview:
        F = F.at[:, P_PREVIEW:P_PREVIEW + n_b].set(jnp.eye(n_b))
    return 0.5 * (H + H.T), F, Pi


def _preview_tables(Pi: Any, s: MPCSettings) -> PreviewMap:
    """:func:`mpc_throttle.control.mpc.preview.preview_map` on a traced Π."""
    m, n1 = Pi.shape
    k = jnp.arange(1, n1 + 1, dtype=float)
    ramp = jnp.stack([Pi[:, :j] @ k[:j] if j else jnp.zeros(m) for j in range(n1 + 1)])
    hold = jnp.stack([Pi[:, j:].sum(axis=1) if j < n1 else jnp.zeros(m) for j in range(n1 + 1)])
    return PreviewMap(float(s.preview_rate * s.dt), ramp, hold, Pi)


class _Obs(NamedTuple):
    phi: Any
    gamma: Any
    L: Any


def observer_model(p: ThrottleParams, s: MPCSettings, w: dict[str, Any], age: float = 0.0) -> _Obs:
    """:func:`mpc_throttle.control.mpc.observer.build_observer` in JAX (traced σ_ω, σ_d); ``age``
    [s]: the reading's age (C = (1, −age, 0); 0: the catalogue's observer)."""
    phi, gamma = _compensated(p, s.dt)
    Pa = jnp.zeros((3, 3)).at[:2, :2].set(phi).at[:2, 2].set(gamma).at[2, 2].set(1.0)
    Ga = jnp.stack([gamma[0], gamma[1], 0.0])
    C = jnp.array([[1.0, -float(age), 0.0]])
    Qn = jnp.diag(jnp.stack([jnp.asarray(1e-14), w["sigma_omega"] ** 2, w["sigma_d"] ** 2]))
    Rn = jnp.reshape(jnp.asarray(s.sigma_theta ** 2), (1, 1))
    Pp = dare(Pa.T, C.T, Qn, Rn, doublings=60)
    L = (Pp @ C.T / (C @ Pp @ C.T + Rn)).ravel()
    return _Obs(Pa, Ga, L)


class QPMPCState(NamedTuple):
    params: ThrottleParams
    H: Any
    F: Any
    pv_ramp: Any
    pv_hold: Any
    pv_matrix: Any
    obs_phi: Any
    obs_gamma: Any
    obs_L: Any
    xhat: Any
    v_prev: Any
    trend: Any = None


@dataclass(frozen=True, eq=False)
class QPMPC:
    """The MPC law (``init/step/set_params``) with ``weights`` (the :data:`WEIGHTS`, traced values
    allowed) over the structure of ``settings`` (horizon, blocks, compensation, preview, σ_θ).
    The QP and the observer are built in :meth:`init` from the calibration's linear part."""

    weights: dict[str, Any] = field(default_factory=dict)
    settings: MPCSettings = field(default_factory=MPCSettings)
    qp_max_iter: int = 24
    sample_age: float = 0.0
    trend: TrendSettings | None = None
    name: str = "MPC-qp-jax"

    def _w(self) -> dict[str, Any]:
        return {k: jnp.asarray(self.weights.get(k, getattr(self.settings, k)), dtype=float) for k in WEIGHTS}

    def init(self, params: ThrottleParams, y0: Any, r0: Any) -> QPMPCState:
        w = self._w()
        H, F, Pi = qp_matrices(params, self.settings, w)
        pm = _preview_tables(Pi, self.settings)
        obs = observer_model(params, self.settings, w, self.sample_age)
        y0 = jnp.asarray(y0, dtype=float)
        tr = None if self.trend is None else trend_init(r0, jnp)
        return QPMPCState(params, H, F, pm.ramp, pm.hold, pm.matrix, obs.phi, obs.gamma, obs.L,
                          jnp.stack([y0, 0.0 * y0, 0.0 * y0]), 0.0 * y0, tr)

    def step(self, state: QPMPCState, r: Any, y: Any, target: Any = None) -> tuple[QPMPCState, Any]:
        s = self.settings
        obs = _Obs(state.obs_phi, state.obs_gamma, state.obs_L)
        if self.sample_age == 0.0:
            xhat = observe(obs, (state.xhat[0], state.xhat[1], state.xhat[2]), state.v_prev, y)
        else:  # the reading is θ(t − τ) ≈ θ − τ·ω
            P, G, L = obs.phi, obs.gamma, obs.L
            th, om, d = state.xhat[0], state.xhat[1], state.xhat[2]
            th_p = P[0, 0] * th + P[0, 1] * om + P[0, 2] * d + G[0] * state.v_prev
            om_p = P[1, 1] * om + P[1, 2] * d + G[1] * state.v_prev
            innov = y - (th_p - self.sample_age * om_p)
            xhat = (th_p + L[0] * innov, om_p + L[1] * innov, d + L[2] * innov)
        pm = PreviewMap(float(s.preview_rate * s.dt), state.pv_ramp, state.pv_hold, state.pv_matrix)
        tr = state.trend
        if self.trend is None or target is None or not s.preview:
            p, u_c, _ = step_parameter(state.params, s, pm, xhat, state.v_prev, r, target, jnp)
        else:  # the preview of the predicted reference, π = Π·(r̂ − r) (the QP is affine in π)
            prm, step = state.params, pm.step
            tr = trend_step(tr, target, self.trend, step, jnp)
            ahead = trend_preview(tr, r, state.pv_matrix.shape[1], self.trend, step, prm.theta_min, prm.theta_max, jnp)
            p, u_c, _ = step_parameter(prm, s, pm, xhat, state.v_prev, r, target, jnp, ahead=ahead)
        pv = jnp.stack([jnp.asarray(v, dtype=float) for v in p])
        c = pv[P_C]
        n_b = state.H.shape[0]
        wopt = box_qp(state.H, state.F @ pv, jnp.full(n_b, -U_MAX) - c, jnp.full(n_b, U_MAX) - c, self.qp_max_iter)
        u = jnp.clip(wopt[0] + c, -U_MAX, U_MAX)
        return state._replace(xhat=jnp.stack(xhat), v_prev=u - u_c, trend=tr), u

    def set_params(self, state: QPMPCState, params: ThrottleParams) -> QPMPCState:
        """New parameters: compensation at once; the QP and observer stay those of the calibration
        (as the explicit law's do until its table is rebuilt)."""
        return state._replace(params=params)
