"""The throttle QP: settings, the compensated linear model, the condensed QP and its parameter map.

**Compensation, then a linear model.**  The static nonlinearities are cancelled from the current
parameters (:mod:`mpc_throttle.control.compensation`: spring/limp-home feed-forward T_s(θ̂)/K, spec eq. 6, at the
estimated angle, and the eq. 11 friction compensator), so the plant seen by the MPC is the linear
part of the smooth model (spec eq. 5) with the spring removed, discretised by ZOH at dt = 2 ms
(:func:`mpc_throttle.model.smooth.linearise` on the spring-free parameters):

    x⁺ = Φ·x + Γ·(v + d),     x = (θ, ω),     u = u_c + v,     u_c = u_s(θ̂) + u_f(r − θ̂)  [%]

with d [%] an input disturbance (compensation error, residual friction) estimated by a
steady-state Kalman filter on the augmented state (θ, ω, d): this gives offset-free tracking.

**The QP** (condensed; decision z = (w_1..w_M, s)).  With w = v + d̂ the net input, held over M
move blocks covering the horizon of N periods, and e = θ − r:

    min  Σ_{k=1}^{N−1} x̃_k'Q x̃_k + x̃_N'P x̃_N + Σ_{j=0}^{N−1} r_u·w_j² + r_Δ·(w_j − w_{j−1})²
         + ρ₂·s² + ρ₁·s
    s.t. −100 ≤ w_j + c ≤ 100                       (|u| ≤ 100, c = u_c − d̂)
         θ_min + m − s ≤ e_k + r ≤ θ_max − m + s    (soft angle limits at selected steps)
         s ≥ 0

x̃ = (e, ω); P is the DARE solution of (Φ, Γ, Q, r_u) (the unconstrained infinite-horizon tail).
Everything is affine in the parameter vector p = (e₀, ω₀, w₋₁, c, r):

    min ½ z'Hz + (F·p + f)'z    s.t.   G·z ≤ W + S·p

the one form that the online OSQP law (:mod:`.online`), the explicit law (:mod:`.mpqp`,
:mod:`.explicit`), the JAX form (:mod:`.jax_form`), the generated C (:mod:`mpc_throttle.codegen`)
and the cvxpy reference of the tests all solve.  The applied input is u = w₀* + c.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

from mpc_throttle.model.timing import CONTROL_PERIOD_S

from ...model.params import ThrottleParams
from ...model.spring import spring_torque_scalar
from ..base import U_MAX
from ..compensation import PY, Compensation, compensation
from ..setpoint import DEFAULT_REF_RATE_DEG_S

__all__ = [
    "MPCError",
    "MPCSettings",
    "QPForm",
    "build_qp",
    "compensated_model",
    "qp_parameter",
    "clip_reference",
    "check_inputs",
    "N_BASE",
    "P_PREVIEW",
    "n_parameters",
    "P_E",
    "P_OMEGA",
    "P_WPREV",
    "P_C",
    "P_R",
    "hull_index",
    "kink_index",
    "kink_offsets",
    "SETTLE_BAND_DEG",
]

#: The settle band of the step suite [°] (issue 4): |θ − θ_ref| ≤ 0.1° counts as settled.
SETTLE_BAND_DEG = 0.1


#: Indices of the QP parameter vector p = (e₀ [rad], ω₀ [rad/s], w₋₁ [%], c [%], r [rad], π₁…π_M);
#: π (the preview forces, one per move block, :mod:`.preview`) is present when ``settings.preview``.
P_E, P_OMEGA, P_WPREV, P_C, P_R = range(5)
#: Number of parameters without the preview; the preview forces start at this index.
N_BASE = 5
P_PREVIEW = N_BASE


class MPCError(ValueError):
    """MPC settings or inputs that cannot work (the message says what was expected and the fix)."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise MPCError(msg)


@dataclass(frozen=True)
class MPCSettings:
    """Settings of the throttle MPC (defaults tuned on the ``new`` and ``aged_350k`` presets).

    Attributes:
        blocks: move-blocking pattern, periods per block; the horizon N = sum(blocks) periods.
            The default (1, 1, 2, 4, 4, 8) is N = 20 periods = 40 ms with M = 6 moves: long enough
            to see the plate brake from full speed (≈ 10 ms), short enough for few regions.
        dt: control period [s].
        q_theta: weight on the angle error e [1/rad²].
        q_omega: weight on the angular velocity [s²/rad²].
        r_u: weight on the net input w [1/%²] (also the R of the terminal DARE, must be > 0).
        r_du: weight on the input move w_j − w_{j−1} [1/%²].
        rho_quadratic, rho_linear: quadratic [1/rad²] and exact-penalty linear [1/rad] weights of
            the angle-limit slack s.
        angle_margin: soft angle limits sit this far inside the end stops [rad].
        angle_steps: prediction steps (1…N) at which the angle limits are imposed; the default
            () means the ends of the move blocks.
        hard_angle_limits: forbid the slack (s ≤ 0).  The QP can then be infeasible (a plate
            moving fast at a stop cannot be held inside the limit); the law falls back and counts.
        sigma_theta: measurement noise of θ for the observer [rad] (ADS1115 noise ≈ 0.004°).
        sigma_omega: process noise on ω per period [rad/s].
        sigma_d: random-walk step of the input disturbance per period [%].
        compensation: the static compensation (spring at the *estimated* angle, eq. 11 friction).
        preview: let the QP see the shaped reference over the horizon (:mod:`.preview`): the ramp
            the throttle task's setpoint limit produces toward the current target α_ref, reaching
            and holding it.  Adds one parameter per move block (the preview forces π).  Off: the
            reference is held constant over the horizon (p = (e₀, ω₀, w₋₁, c, r)).
        preview_rate: the setpoint limit the preview assumes [rad/s]; must be the throttle task's
            (:mod:`mpc_throttle.control.setpoint`, 400 °/s by default).
        no_overshoot: the no-overshoot hull.  The soft angle-limit rows (``angle_steps``) bound
            the predicted angle by the hull instead of the end stops alone:
            a⁻ ≤ θ_k − r ≤ a⁺ with a⁺ = min(θ_max − m − r, max(e₀, δ) + b) and
            a⁻ = max(θ_min + m − r, min(e₀, δ) − b) (δ = α − r, the distance to the target, 0
            without a target): the plan stays between where the plate is and where the reference
            goes, on the angle limits' slack.  No row or variable more, two parameters (a⁻, a⁺),
            formed outside the QP like π.  Without it the quadratic cost trades an overshoot for
            an earlier arrival wherever the braking authority is low (a weak motor, a hot
            winding).  The explicit law solves the slice without it (:class:`~.mpqp.ExplicitSettings`).
        overshoot_band: b [rad]: half the ±0.1° settle band of the step suite, the other half
            left to the prediction's error (residual friction, the observer).
        kink_offsets: the spring kink in the input limits.  The plan's net input w_j is applied
            as u = w_j + c_j with the compensation c_j of the angle the plate will have then, so
            |u| ≤ 100 % bounds w_j by 100 − c_j, not by the 100 − c of the angle it has now:
            across the limp-home kinks (θ_lh±) the spring feed-forward steps by up to
            (m_lh+ + m_lh−)/K.  With it the input rows of block j ≥ 1 read
            −100 ≤ w_j + c + κ_j ≤ 100, κ_j the mean change of the spring feed-forward from
            now to the angles the previous plan (shifted by a period) predicts over block j
            (:func:`kink_offsets`): M − 1 parameters, no row.  κ = 0 is the QP without it.
        eps_abs, eps_rel: OSQP tolerances; polish: OSQP solution polishing.
        max_iter: OSQP iteration cap per solve (a solve that hits it falls back, and is counted).
    """

    blocks: tuple[int, ...] = (1, 1, 2, 4, 4, 8)
    dt: float = CONTROL_PERIOD_S
    q_theta: float = 2.0e4
    q_omega: float = 0.3
    r_u: float = 1.0e-4
    r_du: float = 2.0e-4
    rho_quadratic: float = 1.0e6
    rho_linear: float = 1.0e4
    angle_margin: float = math.radians(0.5)
    angle_steps: tuple[int, ...] = ()
    hard_angle_limits: bool = False
    sigma_theta: float = math.radians(0.004)
    sigma_omega: float = 0.01
    sigma_d: float = 0.2
    compensation: Compensation = field(default_factory=Compensation)
    preview: bool = True
    preview_rate: float = math.radians(DEFAULT_REF_RATE_DEG_S)
    no_overshoot: bool = False
    overshoot_band: float = math.radians(0.5 * SETTLE_BAND_DEG)
    kink_offsets: bool = False
    eps_abs: float = 1e-7
    eps_rel: float = 1e-7
    polish: bool = True
    max_iter: int = 4000

    def __post_init__(self) -> None:
        _check(
            len(self.blocks) >= 1 and all(isinstance(b, int) and b >= 1 for b in self.blocks),
            f"blocks must be a tuple of positive integers (periods per move), got {self.blocks!r}",
        )
        for name in ("dt", "q_theta", "r_u", "sigma_theta", "preview_rate", "sigma_omega", "sigma_d",
                     "eps_abs", "eps_rel", "rho_quadratic"):
            v = getattr(self, name)
            _check(math.isfinite(v) and v > 0, f"{name} must be a finite number > 0, got {v!r}")
        for name in ("q_omega", "r_du", "rho_linear", "angle_margin", "overshoot_band"):
            v = getattr(self, name)
            _check(math.isfinite(v) and v >= 0, f"{name} must be a finite number ≥ 0, got {v!r}")
        _check(self.dt <= 0.1, f"dt is in seconds (0.002 for 500 Hz), got {self.dt!r}")
        n = self.horizon
        _check(all(isinstance(k, int) and 1 <= k <= n for k in self.angle_steps),
               f"angle_steps must be prediction steps in 1…{n}, got {self.angle_steps!r}")
        _check(isinstance(self.max_iter, int) and self.max_iter >= 1,
               f"max_iter must be a positive integer, got {self.max_iter!r}")
        _check(isinstance(self.no_overshoot, bool), f"no_overshoot must be True or False, got {self.no_overshoot!r}")
        _check(isinstance(self.kink_offsets, bool), f"kink_offsets must be True or False, got {self.kink_offsets!r}")
        _check(isinstance(self.compensation, Compensation),
               f"compensation must be a Compensation, got {type(self.compensation).__name__}")

    @property
    def horizon(self) -> int:
        """N, the prediction horizon in periods."""
        return int(sum(self.blocks))

    @property
    def n_parameters(self) -> int:
        """Length of the QP parameter vector p (N_BASE, plus one preview force per move block)."""
        return n_parameters(self)

    @property
    def constrained_steps(self) -> tuple[int, ...]:
        """Steps at which the soft angle limits are imposed: ``angle_steps``, else every step with
        the no-overshoot hull (the plan's peak between two block ends would escape the hull:
        measured, docs/mpc.md) and the block ends without it."""
        if self.angle_steps:
            return tuple(sorted(set(self.angle_steps)))
        if self.no_overshoot:
            return tuple(range(1, self.horizon + 1))
        return tuple(int(k) for k in np.cumsum(self.blocks))

    def with_target(self) -> MPCSettings:
        """The settings of the law when the loop gives it the target α_ref (:class:`~.online.MPC`
        solves this QP then, the QP of ``self`` without a target).

        With the target the plan can be bounded by where the reference goes: the no-overshoot hull
        (at every step) and the kink offsets.  The hull, not the weights, then keeps the arrival
        from overshooting, and the weights that held the moves back fall to the scales of the
        settle band b_s (±0.1°) and the period, so that no move is slowed by them:

        * q_ω = q_θ·dt²: a speed error of one period's travel weighs as that angle error;
        * r_u = q_θ·(b_s/100 %)²: a period at full duty weighs as a period at the band's edge;
        * r_Δ = q_θ·(b_s/200 %)²: a full reversal of the duty weighs as that, too.

        (Each only ever lowered: settings with smaller weights keep theirs.)  The settings that
        already have the hull are returned as they are.
        """
        if self.no_overshoot:
            return self
        from dataclasses import replace

        band = math.radians(SETTLE_BAND_DEG)
        return replace(self, no_overshoot=True, kink_offsets=True,
                       q_omega=min(self.q_omega, self.q_theta * self.dt ** 2),
                       r_u=min(self.r_u, self.q_theta * (band / U_MAX) ** 2),
                       r_du=min(self.r_du, self.q_theta * (band / (2.0 * U_MAX)) ** 2))


def n_parameters(settings: MPCSettings) -> int:
    """Length of the QP parameter vector p for these settings: (e₀, ω₀, w₋₁, c, r), [π₁…π_M],
    [a⁻, a⁺], [κ₁…κ_{M−1}]."""
    return kink_index(settings) + (len(settings.blocks) - 1 if settings.kink_offsets else 0)


def kink_index(settings: MPCSettings) -> int:
    """Index of κ₁ in p (the kink offsets of blocks 1…M−1 follow); with ``settings.kink_offsets``."""
    return hull_index(settings) + (2 if settings.no_overshoot else 0)


def hull_index(settings: MPCSettings) -> int:
    """Index of a⁻ in p (a⁺ follows); meaningful with ``settings.no_overshoot``."""
    return N_BASE + (len(settings.blocks) if settings.preview else 0)


# --------------------------------------------------------------------------- the linear model
def compensated_model(params: ThrottleParams, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Φ, Γ) of the spring- and friction-compensated plate at dt [s] (ZOH of spec eq. 5).

    This is :func:`~mpc_throttle.model.smooth.linearise` on the parameters with the spring
    removed (the feed-forward cancels it), i.e. A = [[0, 1], [0, −K_fv/J]], B = [[0], [K/J]].
    Computed in closed form here (the same ZOH; tests/test_mpc.py checks against ``linearise``)
    so that building a law needs no JAX.
    """
    a = float(params.K_fv) / float(params.J)
    b = float(params.K) / float(params.J)
    ea = math.exp(-a * dt)
    phi = np.array([[1.0, (1.0 - ea) / a], [0.0, ea]])
    gamma = np.array([b / a * (dt - (1.0 - ea) / a), b / a * (1.0 - ea)])
    return phi, gamma


class QPForm(NamedTuple):
    """min ½ z'Hz + (F p + f)'z  s.t.  G z ≤ W + S p   (z = (w_1..w_M, s); p as ``P_*``)."""

    H: np.ndarray
    F: np.ndarray
    f: np.ndarray
    G: np.ndarray
    W: np.ndarray
    S: np.ndarray
    K_lqr: np.ndarray  #: LQR gain of the tail (w = −K_lqr·x̃), the fallback law's feedback
    phi: np.ndarray
    gamma: np.ndarray
    #: (M, N+1): the preview forces π = preview·R of a reference preview R_k = r_{t+k} − r_t,
    #: k = 1…N+1 [rad] (the linear term the moving reference adds to the cost, per move block).
    preview: np.ndarray
    #: (N, 2 + M): the angles θ_k − r [rad] at the input instants k = 0…N−1 that the previous
    #: plan predicts, from (e₀, ω₀, its net inputs w₁…w_M) (:func:`kink_offsets`).
    plan_angles: Any = None

    @property
    def n_par(self) -> int:
        """Length of the parameter vector p."""
        return self.F.shape[1]

    @property
    def nz(self) -> int:
        return self.H.shape[0]

    @property
    def m(self) -> int:
        return self.G.shape[0]

    def q(self, p: np.ndarray) -> np.ndarray:
        return self.F @ p + self.f

    def b(self, p: np.ndarray) -> np.ndarray:
        return self.W + self.S @ p


def build_qp(params: ThrottleParams, settings: MPCSettings = MPCSettings()) -> QPForm:
    """The condensed QP of the module docstring for these parameters and settings."""
    s = settings
    phi, gamma = compensated_model(params, s.dt)
    n_h = s.horizon
    n_b = len(s.blocks)
    nz = n_b + 1
    Q = np.diag([s.q_theta, s.q_omega])
    P = scipy.linalg.solve_discrete_are(phi, gamma[:, None], Q, np.array([[s.r_u]]))
    K_lqr = (gamma @ P @ phi) / (s.r_u + gamma @ P @ gamma)

    # Prediction X = Sx x0 + Su wfull, x_k for k = 1..N stacked; wfull = T zw (move blocking).
    Sx = np.zeros((2 * n_h, 2))
    Su = np.zeros((2 * n_h, n_h))
    powers = [np.eye(2)]
    for _ in range(n_h):
        powers.append(phi @ powers[-1])
    for k in range(1, n_h + 1):
        Sx[2 * (k - 1):2 * k] = powers[k]
        for j in range(k):
            Su[2 * (k - 1):2 * k, j] = powers[k - 1 - j] @ gamma
    T = np.zeros((n_h, n_b))
    start = 0
    for i, length in enumerate(s.blocks):
        T[start:start + length, i] = 1.0
        start += length
    Qbar = scipy.linalg.block_diag(*([Q] * (n_h - 1) + [P]))
    npar = n_parameters(s)
    Ex = np.zeros((2, npar))
    Ex[0, P_E] = Ex[1, P_OMEGA] = 1.0
    D = np.eye(n_h) - np.eye(n_h, k=-1)
    e1 = np.zeros(n_h)
    e1[0] = 1.0

    SuT = Su @ T
    H = np.zeros((nz, nz))
    F = np.zeros((nz, npar))
    f = np.zeros(nz)
    H[:n_b, :n_b] = 2.0 * (SuT.T @ Qbar @ SuT + s.r_u * T.T @ T + s.r_du * T.T @ D.T @ D @ T)
    F[:n_b] = 2.0 * SuT.T @ Qbar @ Sx @ Ex
    F[:n_b, P_WPREV] += -2.0 * s.r_du * T.T @ D.T @ e1
    # The reference preview R_k (k = 1…N+1, relative to r) shifts the tracked state of step k to
    # (R_k, (R_{k+1} − R_k)/dt): x̃_k = x_k − that, so the cost's linear term gains −2·(SuT)'Q̄·E_R·R.
    E_R = np.zeros((2 * n_h, n_h + 1))
    for k in range(n_h):
        E_R[2 * k, k] = 1.0
        E_R[2 * k + 1, k + 1] = 1.0 / s.dt
        E_R[2 * k + 1, k] = -1.0 / s.dt
    preview = -2.0 * SuT.T @ Qbar @ E_R
    if s.preview:
        F[:n_b, P_PREVIEW:P_PREVIEW + n_b] = np.eye(n_b)
    H[n_b, n_b] = 2.0 * s.rho_quadratic
    f[n_b] = s.rho_linear
    H = 0.5 * (H + H.T)

    rows_G, rows_W, rows_S = [], [], []

    def row(g, w, sv):
        rows_G.append(g)
        rows_W.append(w)
        rows_S.append(sv)

    i_k = kink_index(s)
    for i in range(n_b):  # w_i + c (+ κ_i) ≤ 100 and −w_i − c (− κ_i) ≤ 100
        g = np.zeros(nz)
        g[i] = 1.0
        sv = np.zeros(npar)
        sv[P_C] = -1.0
        if s.kink_offsets and i >= 1:
            sv[i_k + i - 1] = -1.0
        row(g, U_MAX, sv)
        row(-g, U_MAX, -sv)
    hi = float(params.theta_max) - s.angle_margin
    lo = float(params.theta_min) + s.angle_margin
    i_h = hull_index(s)
    for k in s.constrained_steps:  # soft angle limits on θ_k = e_k + r (the hull: a⁻ ≤ e_k ≤ a⁺)
        a = np.zeros(nz)
        a[:n_b] = SuT[2 * (k - 1)]
        bx = Sx[2 * (k - 1)] @ Ex  # e_k's dependence on p through x0
        g = a.copy()
        g[n_b] = -1.0
        sv = -bx.copy()
        g_lo = -a
        g_lo[n_b] = -1.0
        if s.no_overshoot:
            sv_lo = bx.copy()
            sv[i_h + 1] += 1.0
            sv_lo[i_h] -= 1.0
            row(g, 0.0, sv)  # e_k − s ≤ a⁺ − bx·p
            row(g_lo, 0.0, sv_lo)  # −e_k − s ≤ −a⁻ + bx·p
            continue
        sv[P_R] -= 1.0
        row(g, hi, sv)  # e_k − s ≤ θmax' − r − bx·p
        row(g_lo, -lo, -sv)  # −e_k − s ≤ −θmin' + r + bx·p
    g = np.zeros(nz)
    g[n_b] = -1.0
    row(g, 0.0, np.zeros(npar))  # s ≥ 0
    if s.hard_angle_limits:
        row(-g, 0.0, np.zeros(npar))  # s ≤ 0
    # the previous plan's angles: its inputs shifted by a period (the last block held), from x0
    Tsh = T[np.minimum(np.arange(n_h) + 1, n_h - 1)]
    plan_angles = np.zeros((n_h, 2 + n_b))
    plan_angles[0, 0] = 1.0
    for k in range(1, n_h):
        plan_angles[k, :2] = Sx[2 * (k - 1)]
        plan_angles[k, 2:] = Su[2 * (k - 1)] @ Tsh
    return QPForm(H, F, f, np.array(rows_G), np.array(rows_W, dtype=float), np.array(rows_S),
                  K_lqr, phi, gamma, preview, plan_angles)


# --------------------------------------------------------------------------- the parameter map
def qp_parameter(params: ThrottleParams, settings: MPCSettings, xhat: Any, v_prev: Any, r: Any,
                 xp: Any = PY, pi: tuple[Any, ...] = (), delta: Any = 0.0,
                 kappa: tuple[Any, ...] = ()) -> tuple[tuple[Any, ...], Any]:
    """(p, u_c): the QP parameter vector and the compensation u_c [%] for estimate x̂ and r.

    ``pi`` are the preview forces (:func:`.preview.preview_forces`; one per move block with
    ``settings.preview``, else empty); :func:`.preview.step_parameter` forms them from the target.
    ``delta`` is the distance α − r to the target [rad] (the no-overshoot hull: a⁻, a⁺ of
    :class:`MPCSettings`; 0: no target ahead).  ``kappa`` are the kink offsets
    (:func:`kink_offsets`, with ``settings.kink_offsets``; empty: κ = 0).
    """
    th, om, d = xhat
    u_c = compensation(params, r, th, settings.compensation, xp)
    e0 = th - r
    p = (e0, om, v_prev + d, u_c - d, r, *pi)
    if settings.no_overshoot:
        b = settings.overshoot_band
        hi = params.theta_max - settings.angle_margin - r
        lo = params.theta_min + settings.angle_margin - r
        p = (*p, xp.maximum(lo, xp.minimum(e0, delta) - b), xp.minimum(hi, xp.maximum(e0, delta) + b))
    if settings.kink_offsets:
        n_k = len(settings.blocks) - 1
        p = (*p, *(tuple(kappa) if kappa else (0.0 * e0,) * n_k))
    return p, u_c


def kink_offsets(params: ThrottleParams, settings: MPCSettings, form: QPForm, xhat: Any, r: float,
                 plan: Any) -> tuple[float, ...]:
    """κ₁…κ_{M−1} [%]: the change of the spring feed-forward (spec eq. 6) from the estimated angle
    θ̂ to the angles the previous plan predicts over each move block after the first, averaged over
    the block's periods (``plan``: its net inputs w₁…w_M [%]; None: no plan yet, κ = 0).

    The plan is the previous period's, shifted by a period (its last block held), run from the
    current estimate: the time-varying linearisation along the previous solution, for the input
    limits only (elsewhere the feed-forward at each period's θ̂ cancels the spring exactly).
    """
    n_b = len(settings.blocks)
    if plan is None:
        return (0.0,) * (n_b - 1)
    th, om = float(xhat[0]), float(xhat[1])
    x = np.concatenate(([th - r, om], np.asarray(plan, dtype=float)[:n_b]))
    lo, hi = float(params.theta_min), float(params.theta_max)
    theta = (form.plan_angles @ x + r).tolist()  # plain floats: the scalar spring is the fast path
    u_s = [spring_torque_scalar(params, min(max(a, lo), hi)) for a in theta]
    u0 = spring_torque_scalar(params, th)
    inv_k = 1.0 / float(params.K)
    out, start = [], settings.blocks[0]
    for length in settings.blocks[1:]:
        out.append((sum(u_s[start:start + length]) / length - u0) * inv_k)
        start += length
    return tuple(out)


def clip_reference(params: ThrottleParams, settings: MPCSettings, r: Any, xp: Any = PY) -> Any:
    """The reference limited to the soft angle limits [rad]."""
    return xp.clip(r, params.theta_min + settings.angle_margin, params.theta_max - settings.angle_margin)


def check_inputs(r: float, y: float, target: float | None = None) -> None:
    """Refuse a non-finite reference, target or measurement (the observer would never recover)."""
    if not (math.isfinite(r) and math.isfinite(y) and (target is None or math.isfinite(target))):
        raise MPCError(
            f"the reference, target and measured angle must be finite radians, got r={r!r}, "
            f"target={target!r}, y={y!r}; "
            "a failed sensor read belongs to the safety monitor, not to the controller"
        )
