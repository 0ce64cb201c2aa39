"""The closed-loop cost of a tuning, over a batch of throttles, on the smooth model.

For member i of the tuning fleet (its own true parameters; the law built from the calibration):

    J_i = w_t·T_i/T⁰ + w_e·E_i/E⁰ + w_a·A_i/A⁰ + w_r·V_i/V⁰ + w_s·S_i/S⁰ + w_o·O_i/O⁰ + w_g·G_i + w_ρ·P_i

* T: tracking, the mean of (θ − r)² [deg²] over the member's cycle windows, r the shaped reference
  (the throttle task's setpoint limit, :mod:`mpc_throttle.control.setpoint`);
* E: settled tracking, the mean of (θ − r)² [deg²] over the samples where the reference is still
  (:func:`benchmarks.loop.metrics.settled_mask`: it spanned < 1° over the last 0.15 s), the
  validation's settled RMS squared.  T is dominated by the ramps (the lag behind a reference moving
  at the setpoint limit), E by what the integrator and the friction compensation leave at rest: a
  tuner that trades one for the other must pay for it;
* A: control activity, the mean of (Δu)² [%²] (smoothness of the duty);
* V: reversals [1/s], smoothed: mean over k of relu(−tanh(Δu_k/δ)·tanh(Δu_k−1/δ))/dt, δ = 1 %
  (the metrics' threshold, :func:`benchmarks.loop.metrics.tracking_metrics`): → the count of sign
  changes of Δu larger than δ per second as δ → 0;
* S: the settle-time surrogate on the step moves, the time-weighted squared error
  ∫ t·(θ − θ_end)² dt after each step (ITSE; a late settle weighs by its time), per move j;
* O: overshoot, (max(0, d·(θ − θ_end)) / o_tol)² with the smooth maximum over time
  (log-sum-exp at 0.01°) and o_tol = 0.1°, the step suite's settle band; d the step's direction;
  per move j;
* G: the step guard, mean_j relu(S_j/S⁰_j − 1)² + relu(O_j/O⁰_j − 1)²: zero while no move settles
  or overshoots worse than with the hand rule, steep beyond (the issue's "no step-suite ratio
  worse": a bound, where S and O are prices);
* P: the stability bound (PID; the MPC's DARE terminal weight makes its nominal loop stable for
  every positive weight, P = 0 there), Σ over the three scheduled gain sets of relu(ρ − ρ_max)²/(1 − ρ_max)²,
  ρ the spectral radius of the linearised closed loop (:func:`pid_closed_loop`) and
  ρ_max = exp(−ω_min·dt), ω_min = 5 rad/s: every mode of the linear loop decays at least as fast
  as τ = 0.2 s, a fifth of a step suite move.

T⁰, E⁰, A⁰, V⁰ are the fleet means of the hand tuning's terms (so J = Σ weights at the hand rule,
and each weight is the relative price of its term).  S and O are normalised *per move* and
averaged over the moves, S/S⁰ = mean_j S_j/S⁰_j, O/O⁰ = mean_j O_j/max(O⁰_j, 1) (1: an overshoot
of o_tol): the step suite judges every move by its own settle time, and with one normaliser for
all moves the large moves (whose ITSE is 10³× a 1° move's) decided alone, so the tuner raised K_I
until the small moves rang (measured: 9→11° and 20→21° settle ×3; docs/tuning.md).  Unnormalised,
the overshoot (0.2–0.4° on the 30→60° move, (o/0.1°)² ≈ 7–14) was the largest term and the tuner
bought it with tracking and settled error.  The fleet's cost is the
mean of J_i, or CVaR_β: the mean of the worst ⌈(1 − β)·M⌉ members.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.tuning import zoh_plant
from mpc_throttle.model.params import ThrottleParams

from .smooth_loop import SmoothLoop, rollout

__all__ = ["CostWeights", "CostSettings", "TuneBatch", "pid_closed_loop", "spectral_radius", "member_terms",
           "fleet_cost", "hand_norms", "TERMS"]

_DEG = 180.0 / math.pi
#: the terms normalised by the hand tuning's fleet means
NORMED = ("track", "settled", "activity", "reversals", "settle", "overshoot")
TERMS = ("track", "settled", "activity", "reversals", "settle", "overshoot", "stability")


class CostWeights(NamedTuple):
    track: float = 1.0
    settled: float = 1.0
    activity: float = 0.05
    reversals: float = 0.1
    settle: float = 1.0
    overshoot: float = 0.3
    step_guard: float = 10.0
    stability: float = 100.0


class CostSettings(NamedTuple):
    """weights; reversal_du [%]: δ of the smoothed reversals; overshoot_tol_deg [°];
    omega_min [rad/s]: the slowest decay the linearised loop may have; risk: ``"mean"`` or
    ``"cvar"``; beta: CVaR level (0.8: the worst 20 % of members)."""

    weights: CostWeights = CostWeights()
    reversal_du: float = 1.0
    overshoot_tol_deg: float = 0.1
    omega_min: float = 5.0
    risk: str = "mean"
    beta: float = 0.8


class TuneBatch(NamedTuple):
    """The tuning problem's data (arrays; M members, W cycle windows, S step moves).

    p_ctrl, p_plant: (M,) batched ThrottleParams (the calibration the law is built from, the true
    throttle).  r, target, mask: (M, W, n) shaped reference, raw α_ref, 1 on real samples.
    step_r, step_mask, step_t: (S, n_s) step references, mask of the samples after the move and
    the time since it [s]; step_end, step_dir: (S,) final angle [rad] and direction ±1;
    step_theta0: (S,) the rest angle.
    """

    p_ctrl: ThrottleParams
    p_plant: ThrottleParams
    r: Any
    target: Any
    mask: Any
    settled: Any
    step_r: Any
    step_mask: Any
    step_t: Any
    step_end: Any
    step_dir: Any
    step_theta0: Any


def pid_closed_loop(law: Any, p_ctrl: ThrottleParams, p_plant: ThrottleParams, gains: Any, s: SmoothLoop) -> Any:
    """The linearised closed loop of the PID inside its linear band, state (θ, ω, I, y_prev, ẏ).

    Plant: the compensated J·θ'' + K_fv·θ' = K·u (spring cancelled, friction compensated) of the
    true throttle, exact ZOH (:func:`mpc_throttle.control.tuning.zoh_plant`); the reading is
    y_k = θ_k − τ·ω_k (the sample's age τ, to first order); the law (r = 0):
    ẏ_k = a·ẏ_k−1 + (1 − a)(y_k − y_k−1)/h, u_k = −K_P·y_k + I_k − K_D·ẏ_k, I_k+1 = I_k − K_I·h·y_k.
    Returns the 5×5 transition matrix.
    """
    kp, ki, kd = gains
    h = s.dt
    tau = h * s.age_substeps / s.substeps
    f12, f22, g1, g2 = zoh_plant(p_plant, h, jnp)
    tf = kd / (jnp.maximum(kp, 1e-12) * law.derivative_n)
    a = tf / (tf + h)

    def f(z):
        th, om, integ, yp, yd = z[0], z[1], z[2], z[3], z[4]
        y = th - tau * om
        yd1 = a * yd + (1.0 - a) * (y - yp) / h
        u = -kp * y + integ - kd * yd1
        return jnp.stack([th + f12 * om + g1 * u, f22 * om + g2 * u, integ - ki * h * y, y, yd1])

    return jax.jacfwd(f)(jnp.zeros(5))


def spectral_radius(A: Any) -> Any:
    """max |λ(A)| (differentiable where the largest eigenvalue is simple)."""
    lam = jnp.linalg.eigvals(A)
    return jnp.max(jnp.sqrt(jnp.real(lam) ** 2 + jnp.imag(lam) ** 2 + 1e-30))


def member_terms(law: Any, batch: TuneBatch, s: SmoothLoop, cs: CostSettings) -> dict[str, Any]:
    """The raw cost terms per member (M,), before normalisation (see the module docstring)."""
    def lane(pc, pp, r, tg):
        return rollout(law, pc, pp, r, tg, s)

    per_window = jax.vmap(lane, in_axes=(None, None, 0, 0))
    theta, u = jax.vmap(per_window, in_axes=(0, 0, None, None))(batch.p_ctrl, batch.p_plant, batch.r,
                                                                 batch.target)  # (M, W, n)
    m = jnp.broadcast_to(batch.mask, theta.shape)
    e2 = ((theta - batch.r[None]) * _DEG) ** 2
    track = jnp.sum(m * e2, axis=(1, 2)) / jnp.sum(m, axis=(1, 2))
    ms = jnp.broadcast_to(batch.settled, theta.shape)
    settled = jnp.sum(ms * e2, axis=(1, 2)) / jnp.maximum(jnp.sum(ms, axis=(1, 2)), 1.0)
    du = jnp.diff(u, axis=-1)
    md = m[..., 1:]
    activity = jnp.sum(md * du ** 2, axis=(1, 2)) / jnp.sum(md, axis=(1, 2))
    sg = jnp.tanh(du / cs.reversal_du)
    rev = jax.nn.relu(-sg[..., 1:] * sg[..., :-1])
    mr = m[..., 2:]
    reversals = jnp.sum(mr * rev, axis=(1, 2)) / (jnp.sum(mr, axis=(1, 2)) * s.dt)

    def step_lane(pc, pp, r, th0):
        return rollout(law, pc, pp, r, None, s, theta0=th0)[0]

    per_step = jax.vmap(step_lane, in_axes=(None, None, 0, 0))
    th_s = jax.vmap(per_step, in_axes=(0, 0, None, None))(batch.p_ctrl, batch.p_plant, batch.step_r,
                                                           batch.step_theta0)  # (M, S, n_s)
    es = (th_s - batch.step_end[None, :, None]) * _DEG
    settle = jnp.sum(batch.step_mask * batch.step_t * es ** 2, axis=2) * s.dt  # (M, S)
    over = batch.step_dir[None, :, None] * es
    k = 100.0  # 1/deg: log-sum-exp at 0.01°
    big = jnp.where(batch.step_mask > 0, k * over, -1e9)
    smooth_max = jax.nn.logsumexp(big, axis=-1) / k
    overshoot = jax.nn.relu(smooth_max) ** 2 / cs.overshoot_tol_deg ** 2  # (M, S)

    rho_max = math.exp(-cs.omega_min * s.dt)

    def stab(pc, pp):
        g = law.gains(pc, jnp)
        rho = jnp.stack([spectral_radius(pid_closed_loop(law, pc, pp, gi, s)) for gi in g])
        return jnp.sum(jax.nn.relu(rho - rho_max) ** 2) / (1.0 - rho_max) ** 2, jnp.max(rho)

    if hasattr(law, "gains"):  # the PID's scheduled gain sets
        stability, rho = jax.vmap(stab)(batch.p_ctrl, batch.p_plant)
    else:  # the MPC: its DARE terminal weight makes the nominal loop stable for any positive weights
        stability = rho = jnp.zeros_like(track)
    return {"track": track, "settled": settled, "activity": activity, "reversals": reversals, "settle": settle,
            "overshoot": overshoot, "stability": stability, "rho": rho}


def fleet_cost(terms: dict[str, Any], norms: dict[str, float], cs: CostSettings) -> tuple[Any, Any]:
    """(the fleet's cost, J_i per member) from :func:`member_terms` and the hand tuning's means."""
    w = cs.weights
    j = (w.track * terms["track"] / norms["track"] + w.settled * terms["settled"] / norms["settled"]
         + w.activity * terms["activity"] / norms["activity"]
         + w.reversals * terms["reversals"] / norms["reversals"]
         + w.settle * jnp.mean(terms["settle"] / norms["settle"], axis=-1)
         + w.overshoot * jnp.mean(terms["overshoot"] / norms["overshoot"], axis=-1) + w.stability * terms["stability"]
         + w.step_guard * jnp.mean(jax.nn.relu(terms["settle"] / norms["settle"] - 1.0) ** 2
                                   + jax.nn.relu(terms["overshoot"] / norms["overshoot"] - 1.0) ** 2, axis=-1))
    if cs.risk == "mean":
        return jnp.mean(j), j
    if cs.risk == "cvar":
        k = max(1, int(math.ceil((1.0 - cs.beta) * j.shape[0])))
        return jnp.mean(jax.lax.top_k(j, k)[0]), j
    raise ValueError(f"risk must be 'mean' or 'cvar', got {cs.risk!r}")


def hand_norms(terms: dict[str, Any]) -> dict[str, Any]:
    """The hand tuning's fleet means of the normalised terms: floats, per-move arrays for the step
    terms (floored: a term that is zero at the hand rule is priced per unit instead, the overshoot
    per o_tol)."""
    out: dict[str, Any] = {}
    for k in NORMED:
        v = np.asarray(terms[k], dtype=float)
        if k in ("settle", "overshoot"):
            out[k] = np.maximum(np.mean(v, axis=0), 1.0 if k == "overshoot" else 1e-12)
        else:
            out[k] = float(max(np.mean(v), 1e-12))
    return out
