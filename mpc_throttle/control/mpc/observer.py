"""The offset-free observer of the throttle MPC: a steady-state Kalman filter on (θ, ω, d).

The compensated plate (:func:`.qp.compensated_model`) is augmented with an integrating input
disturbance d [%] (compensation error, residual friction, model error):

    x⁺ = Φ·x + Γ·(v + d),   d⁺ = d,   y = θ + noise

and a steady-state Kalman gain estimates (θ, ω, d) from the measured angle.  With d in the
prediction the MPC tracks without offset wherever the closed loop settles, whatever the model
error (Pannocchia & Rawlings, AIChE J. 49(2), 2003).  :func:`observe` works on floats and JAX
scalars alike, so the Python, JAX and CasADi (C) forms run this one function.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

from ...model.params import ThrottleParams
from ..compensation import PY, compensation
from .qp import MPCSettings, clip_reference, compensated_model

__all__ = ["ObserverModel", "build_observer", "observe", "rebase_disturbance"]


class ObserverModel(NamedTuple):
    """Augmented model (θ, ω, d) and its steady-state Kalman gain L (filter form)."""

    phi: np.ndarray  # (3, 3)
    gamma: np.ndarray  # (3,)
    L: np.ndarray  # (3,)


def build_observer(params: ThrottleParams, settings: MPCSettings = MPCSettings()) -> ObserverModel:
    """Steady-state Kalman filter for x⁺ = Φ x + Γ (v + d), d⁺ = d, y = θ (offset-free MPC).

    Pannocchia & Rawlings (2003): an integrating input disturbance with an observer gives zero
    steady-state error whenever the closed loop settles, whatever the model error.
    """
    phi, gamma = compensated_model(params, settings.dt)
    Pa = np.zeros((3, 3))
    Pa[:2, :2] = phi
    Pa[:2, 2] = gamma
    Pa[2, 2] = 1.0
    Ga = np.array([gamma[0], gamma[1], 0.0])
    C = np.array([[1.0, 0.0, 0.0]])
    Qn = np.diag([1e-14, settings.sigma_omega ** 2, settings.sigma_d ** 2])
    Rn = np.array([[settings.sigma_theta ** 2]])
    Pp = scipy.linalg.solve_discrete_are(Pa.T, C.T, Qn, Rn)
    L = (Pp @ C.T / (C @ Pp @ C.T + Rn)).ravel()
    return ObserverModel(Pa, Ga, L)


def observe(obs: ObserverModel, xhat: Any, v_prev: Any, y: Any) -> tuple[Any, Any, Any]:
    """One filter step on scalars (works on floats and JAX scalars): predict with v_prev, correct."""
    P, G, L = obs.phi, obs.gamma, obs.L
    th, om, d = xhat
    th_p = P[0, 0] * th + P[0, 1] * om + P[0, 2] * d + G[0] * v_prev
    om_p = P[1, 1] * om + P[1, 2] * d + G[1] * v_prev
    innov = y - th_p
    return th_p + L[0] * innov, om_p + L[1] * innov, d + L[2] * innov


def rebase_disturbance(old: ThrottleParams, new: ThrottleParams, settings: MPCSettings, xhat: Any,
                       v_prev: Any, r: Any, xp: Any = PY) -> tuple[tuple[Any, Any, Any], Any]:
    """(x̂, v_prev) rebased to new parameters so that neither the net input nor u jumps.

    The plate sees u − T(θ, ω)/K: with u = u_c + v it sees v + d, d the compensation's error (the
    part of the spring and friction torque that u_c misses) that d̂ estimates.  New parameters change
    the compensation at the last reference r and estimate θ̂ (where the last period evaluated it) by
    Δ = u_c,new(r, θ̂) − u_c,old(r, θ̂) (spring feed-forward of spec eq. 6 and eq. 11 friction).  The
    new u_c carries Δ that the old d̂ already held, so d̂ + Δ, and the QP's offset c = u_c − d̂
    (u = w₀ + c) keeps its value.  The QP's previous net input w₋₁ = v_prev + d̂ and the observer's
    prediction Γ·(v_prev + d̂) keep theirs when v_prev, the last input beyond the compensation
    (u − u_c), takes the new u_c: v_prev − Δ.  The next u then differs from the run without a change
    only through the new prediction model (and through the next period's move of θ̂ and r).

    ``r`` is the period's reference before clipping [rad]; each parameter set clips it to its own
    soft limits, as the period did.
    """
    th, om, d = xhat
    comp = settings.compensation
    delta = (compensation(new, clip_reference(new, settings, r, xp), th, comp, xp)
             - compensation(old, clip_reference(old, settings, r, xp), th, comp, xp))
    return (th, om, d + delta), v_prev - delta
