"""Independent references for the MPC tests: cvxpy (condensed and uncondensed), DAQP, seeded points.

* :func:`cvxpy_condensed` solves the QP of :func:`build_qp` exactly as given (Clarabel, tight):
  a reference for every back-end's *solution* of the one QP.
* :func:`cvxpy_uncondensed` writes the MPC problem again from the settings, with the states as
  variables, the dynamics as constraints and the shaped reference ahead as data: a reference for
  the *formulation* (condensing, move blocking, the preview forces, the soft limits).
* :func:`daqp_solve` is the tight active-set solve the explicit law is held to (1e-8).
* :func:`seeded_points` draws parameters a running loop produces: angles and speeds over the
  travel, and a target that is the reference itself half of the time (no ramp ahead) and
  anywhere inside the soft limits otherwise.
"""

from __future__ import annotations

import cvxpy as cp
import daqp
import numpy as np
import scipy.linalg

from mpc_throttle.control.compensation import PY
from mpc_throttle.control.mpc import (
    N_BASE,
    MPCSettings,
    QPForm,
    preview_forces,
    preview_map,
    preview_reference,
)

#: Clarabel tight enough for a 1e-4 % reference in u, loose enough never to stop "inaccurate"
CLARABEL = dict(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)


def seeded_points(params, settings: MPCSettings, form: QPForm, n: int, seed: int):
    """(P, targets): n QP parameters p (rows) and the targets α they were formed with [rad]."""
    rng = np.random.default_rng(seed)
    lo = params.theta_min + settings.angle_margin
    hi = params.theta_max - settings.angle_margin
    r = rng.uniform(lo, hi, n)
    theta = rng.uniform(params.theta_min, params.theta_max, n)
    target = np.where(rng.uniform(size=n) < 0.5, r, rng.uniform(lo, hi, n))
    base = np.column_stack([theta - r, rng.uniform(-30, 30, n), rng.uniform(-110, 110, n),
                            rng.uniform(-30, 30, n), r])
    parts = [base]
    if settings.preview:
        pm = preview_map(form.preview, settings, PY)
        parts.append(np.array([preview_forces(pm, float(t - rr), PY) for t, rr in zip(target, r, strict=True)]))
    if settings.no_overshoot:
        parts.append(np.array([hull_bounds(params, settings, e0, float(t - rr) if settings.preview else 0.0, rr)
                               for e0, t, rr in zip(theta - r, target, r, strict=True)]))
    if settings.kink_offsets:  # changes of the spring feed-forward: up to the limp-home step and more
        step = (params.m_lh_plus + params.m_lh_minus) / params.K
        parts.append(rng.uniform(-1.5 * step, 1.5 * step, (n, len(settings.blocks) - 1)))
    return np.hstack(parts), target


def hull_bounds(params, settings: MPCSettings, e0: float, delta: float, r: float) -> tuple[float, float]:
    """(a⁻, a⁺) [rad] written out from the docstring of MPCSettings.no_overshoot: between the plate
    (e₀) and the target (δ), widened by the band, inside the soft angle limits."""
    b = settings.overshoot_band
    lo = params.theta_min + settings.angle_margin - r
    hi = params.theta_max - settings.angle_margin - r
    return max(lo, min(e0, delta) - b), min(hi, max(e0, delta) + b)


def cvxpy_condensed(form: QPForm):
    """p -> z* of min ½z'Hz + (Fp + f)'z s.t. Gz ≤ W + Sp (Clarabel, gap 1e-10)."""
    z = cp.Variable(form.nz)
    par = cp.Parameter(form.n_par)
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(form.H)) + (form.F @ par + form.f) @ z),
                      [form.G @ z <= form.W + form.S @ par])

    def solve(p):
        par.value = np.asarray(p, dtype=float)
        prob.solve(**CLARABEL)
        assert prob.status == "optimal", prob.status
        return z.value

    return solve


def cvxpy_uncondensed(params, settings: MPCSettings, phi: np.ndarray, gamma: np.ndarray):
    """(e₀, ω₀, w₋₁, c, r, target[, κ]) -> (w₀*, s*) of the MPC problem written out with states.

    The tracked state of step k is (r + R_k, (R_{k+1} − R_k)/dt) with R the shaped reference
    ahead (:func:`preview_reference`; R = 0 without the preview); cost, limits and move blocks
    as documented in :mod:`mpc_throttle.control.mpc.qp`, the terminal weight the DARE of (Φ, Γ);
    with ``no_overshoot`` the angle rows bound θ_k − r by the hull (:func:`hull_bounds`); with
    ``kink_offsets`` the duty of block j ≥ 1 is w_j + c + κ_j (κ: the change of the compensation
    over the plan, given).
    """
    s = settings
    n = s.horizon
    Q = np.diag([s.q_theta, s.q_omega])
    P = scipy.linalg.solve_discrete_are(phi, gamma[:, None], Q, np.array([[s.r_u]]))
    x = cp.Variable((n + 1, 2))
    w = cp.Variable(len(s.blocks))
    sl = cp.Variable()
    x0 = cp.Parameter(2)
    wprev, c, r = cp.Parameter(), cp.Parameter(), cp.Parameter()
    ref = cp.Parameter((n + 1, 2))  # tracked (θ − r, ω) at steps 0…N
    wk = cp.hstack([w[i] for i, b in enumerate(s.blocks) for _ in range(b)])
    cons = [x[0] == x0, sl >= 0]
    for k in range(n):
        cons.append(x[k + 1] == phi @ x[k] + gamma * wk[k])
    hi = float(params.theta_max) - s.angle_margin
    lo = float(params.theta_min) + s.angle_margin
    a_lo, a_hi = cp.Parameter(), cp.Parameter()  # the hull (no_overshoot) relative to r
    for k in s.constrained_steps:
        if s.no_overshoot:
            cons += [x[k, 0] <= a_hi + sl, x[k, 0] >= a_lo - sl]
        else:
            cons += [x[k, 0] + r <= hi + sl, x[k, 0] + r >= lo - sl]
    kap = cp.Parameter(len(s.blocks))  # κ_0 = 0: the first block is applied at the angle of now
    for i in range(len(s.blocks)):
        cons += [w[i] + c + kap[i] <= 100.0, w[i] + c + kap[i] >= -100.0]
    err = x - ref
    # ‖L e‖² with LᵀL = Q (and the terminal P): the same cost as quad_form, written so that the
    # problem is DPP and cvxpy compiles it once for all the points
    Lq, Lp = np.sqrt(Q), scipy.linalg.cholesky(P)
    cost = sum(cp.sum_squares(Lq @ err[k]) for k in range(1, n)) + cp.sum_squares(Lp @ err[n])
    cost += s.r_u * cp.sum_squares(wk) + s.r_du * cp.sum_squares(cp.hstack([wk[0] - wprev, cp.diff(wk)]))
    cost += s.rho_quadratic * cp.square(sl) + s.rho_linear * sl
    prob = cp.Problem(cp.Minimize(cost), cons)
    step = s.preview_rate * s.dt

    def solve(e0, om0, w_prev, c_val, r_val, target, kappa=()):
        kap.value = np.concatenate(([0.0], np.asarray(kappa, dtype=float),
                                    np.zeros(len(s.blocks) - 1 - len(kappa))))
        R = np.zeros(n + 2)
        if s.preview:
            R[1:] = preview_reference(step, target - r_val, n + 1)
        a_lo.value, a_hi.value = hull_bounds(params, s, e0, target - r_val if s.preview else 0.0, r_val)
        x0.value = np.array([e0, om0])
        wprev.value, c.value, r.value = w_prev, c_val, r_val
        ref.value = np.column_stack([R[:n + 1], (R[1:n + 2] - R[:n + 1]) / s.dt])
        prob.solve(**CLARABEL)
        assert prob.status == "optimal", prob.status
        return float(w.value[0]), float(sl.value)

    return solve


def daqp_solve(form: QPForm, p) -> np.ndarray:
    """z* by DAQP (a dual active-set solver: exact up to rounding once the active set is found)."""
    p = np.asarray(p, dtype=float)
    bu = form.W + form.S @ p
    x, _f, flag, _info = daqp.solve(form.H, form.F @ p + form.f, form.G, bu, np.full(len(bu), -1e30),
                                    np.zeros(len(bu), dtype=np.intc))
    assert flag >= 1, flag
    return np.asarray(x)


__all__ = ["seeded_points", "hull_bounds", "cvxpy_condensed", "cvxpy_uncondensed", "daqp_solve", "N_BASE"]
