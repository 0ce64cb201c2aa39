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
from ..compensation import PY, feedforward
from .qp import MPCSettings, compensated_model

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


def rebase_disturbance(old: ThrottleParams, new: ThrottleParams, xhat: Any, xp: Any = PY) -> Any:
    """x̂ with d̂ shifted by the change of the spring feed-forward at θ̂, so u does not jump.

    The estimate d̂ has absorbed the old compensation's error; the new feed-forward corrects
    part of it, so that part leaves d̂ (the next u is then the same as with the old parameters).
    """
    th, om, d = xhat
    delta = feedforward(new, th, xp) - feedforward(old, th, xp)
    return (th, om, d - delta)
