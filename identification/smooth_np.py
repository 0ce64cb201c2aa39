"""The smooth throttle model in K-normalised form, vectorised NumPy (for the Kalman filters).

The same model as :mod:`mpc_throttle.model.smooth` (tanh friction of width ε_ω, softplus-blended
spring kinks of width ε_θ), divided by K so that only identifiable figures appear:

    dθ/dt = ω
    dω/dt = (u − T_s(θ)/K − (K_fv/K)·ω − (T_c/K)·tanh(ω/ε_ω)) / (J/K)

    T_s/K = −m- + k-(θ−θ_lh-) + (k_lh−k-)·ε_θ·sp((θ−θ_lh-)/ε_θ) + (k+−k_lh)·ε_θ·sp((θ−θ_lh+)/ε_θ)

(all torques over K, k_lh = (m+ + m-)/(θ_lh+ − θ_lh-), sp = softplus).

:func:`step_batch_stick` keeps the smooth spring but treats Coulomb friction by time stepping
(Moreau 1988; the implicit friction impulse of Stewart & Trinkle): per substep h the frictionless
velocity ω* (Heun) loses the friction impulse h·T_c/(J/K) towards zero and stops *at* zero,

    ω⁺ = sign(ω*)·max(|ω*| − h·(T_c/K)/(J/K), 0),      θ⁺ = θ + h·(ω + ω⁺)/2

so the plate sticks exactly while |u − T_s/K − (K_fv/K)·ω| ≤ T_c/K (Karnopp, spec eq. 7) and the
map is continuous in state and parameters (piecewise smooth, no stiffness).  The tanh model cannot
stick: on closed-loop data with long stuck phases its filters raise T_c/K to stop the creep
(+40…80 % on the random-steps logs, benchmarks/bench_ident.py), so the filters use this one.  Rows of ``X`` are states
(θ, ω) and ``P`` rows the matching normalised parameters, so a batch of sigma points or of
finite-difference perturbations is one call.  A test checks this against the JAX model.
"""

from __future__ import annotations

import numpy as np

__all__ = ["spring_over_K", "rhs", "step_batch", "step_batch_stick"]


def _softplus_w(x: np.ndarray, eps: float) -> np.ndarray:
    return eps * np.logaddexp(0.0, x / eps)


def spring_over_K(theta: np.ndarray, m_minus: np.ndarray, m_plus: np.ndarray, k_minus: np.ndarray,
                  k_plus: np.ndarray, th_minus: float, th_plus: float, eps_theta: float) -> np.ndarray:
    """Smoothed T_s(θ)/K [%] (spec eq. 6 as ε_θ → 0)."""
    k_lh = (m_plus + m_minus) / (th_plus - th_minus)
    return (-m_minus + k_minus * (theta - th_minus)
            + (k_lh - k_minus) * _softplus_w(theta - th_minus, eps_theta)
            + (k_plus - k_lh) * _softplus_w(theta - th_plus, eps_theta))


def rhs(X: np.ndarray, P: np.ndarray, u: float, th_lh: tuple[float, float], eps_omega: float,
        eps_theta: float) -> np.ndarray:
    """d(θ, ω)/dt for states X (n, 2) and parameters P (n, 7) in the order of ``NAMES``."""
    th, om = X[:, 0], X[:, 1]
    J_K = np.maximum(P[:, 0], 1e-5)
    ts = spring_over_K(th, P[:, 3], P[:, 4], P[:, 5], P[:, 6], th_lh[0], th_lh[1], eps_theta)
    acc = (u - ts - P[:, 1] * om - P[:, 2] * np.tanh(om / eps_omega)) / J_K
    return np.column_stack([om, acc])


def step_batch(X: np.ndarray, P: np.ndarray, u: float, dt: float, substeps: int,
               th_lh: tuple[float, float], eps_omega: float, eps_theta: float) -> np.ndarray:
    """One control period of classical RK4 substeps (u held), for a batch of states."""
    h = dt / substeps
    u = min(max(float(u), -100.0), 100.0)
    for _ in range(substeps):
        k1 = rhs(X, P, u, th_lh, eps_omega, eps_theta)
        k2 = rhs(X + 0.5 * h * k1, P, u, th_lh, eps_omega, eps_theta)
        k3 = rhs(X + 0.5 * h * k2, P, u, th_lh, eps_omega, eps_theta)
        k4 = rhs(X + h * k3, P, u, th_lh, eps_omega, eps_theta)
        X = X + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return X


def step_batch_stick(X: np.ndarray, P: np.ndarray, u: float, dt: float, substeps: int,
                     th_lh: tuple[float, float], eps_theta: float,
                     stops: tuple[float, float] | None = None) -> np.ndarray:
    """One control period with time-stepping Coulomb friction (see the module docstring).

    With ``stops`` = (θ_min, θ_max) the end stops are inelastic as in the plant (angle clamped,
    outward velocity zeroed).
    """
    h = dt / substeps
    u = min(max(float(u), -100.0), 100.0)
    th, om = X[:, 0], X[:, 1]
    J_K = np.maximum(P[:, 0], 1e-5)
    fimp = h * np.maximum(P[:, 2], 0.0) / J_K
    args = (P[:, 3], P[:, 4], P[:, 5], P[:, 6], th_lh[0], th_lh[1], eps_theta)
    for _ in range(substeps):
        a0 = (u - spring_over_K(th, *args) - P[:, 1] * om) / J_K
        th_p = th + h * om
        om_p = om + h * a0
        # the predictor loses the friction impulse as the corrector does (otherwise a first-order
        # splitting error: the viscous term misses K_fv·impulse each substep, T_c/K biased low)
        om_p = np.sign(om_p) * np.maximum(np.abs(om_p) - fimp, 0.0)
        a1 = (u - spring_over_K(th_p, *args) - P[:, 1] * om_p) / J_K
        om_star = om + 0.5 * h * (a0 + a1)
        om_new = np.sign(om_star) * np.maximum(np.abs(om_star) - fimp, 0.0)
        th = th + 0.5 * h * (om + om_new)
        om = om_new
        if stops is not None:
            om = np.where(((th >= stops[1]) & (om > 0)) | ((th <= stops[0]) & (om < 0)), 0.0, om)
            th = np.clip(th, stops[0], stops[1])
    return np.column_stack([th, om])
