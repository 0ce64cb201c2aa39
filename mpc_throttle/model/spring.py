"""The return spring with its limp-home region (spec eq. 6), written once for NumPy and JAX.

Sign convention (DESIGN.md): a positive T_s closes the plate.  With m_lh± ≥ 0 and k± ≥ 0:

    θ > θ_lh+            T_s = m_lh+ + k+·(θ − θ_lh+)
    θ_lh- ≤ θ ≤ θ_lh+    T_s = −m_lh- + (m_lh+ + m_lh-)·(θ − θ_lh-)/(θ_lh+ − θ_lh-)
    θ < θ_lh-            T_s = −m_lh- − k-·(θ_lh- − θ)

The curve is continuous; inside the limp-home region it is the steep "step" of spec Figure 4.
The functions take an array namespace ``xp`` (``numpy`` or ``jax.numpy``) so the JAX plant, the
NumPy analysis code and the static map share one definition.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .params import ThrottleParams

__all__ = ["spring_torque", "spring_torque_scalar", "inverse_spring"]


def spring_torque(p: ThrottleParams, theta: Any, xp: Any = np) -> Any:
    """T_s(θ) of spec eq. 6 [N·m] for an array (or tracer) of angles [rad]."""
    upper = p.m_lh_plus + p.k_plus * (theta - p.theta_lh_plus)
    lower = -p.m_lh_minus - p.k_minus * (p.theta_lh_minus - theta)
    middle = -p.m_lh_minus + p.k_lh * (theta - p.theta_lh_minus)
    return xp.where(theta > p.theta_lh_plus, upper, xp.where(theta < p.theta_lh_minus, lower, middle))


def spring_torque_scalar(p: ThrottleParams, theta: float) -> float:
    """T_s(θ) for one float angle, with plain Python arithmetic (the Pi loop's path)."""
    if theta > p.theta_lh_plus:
        return p.m_lh_plus + p.k_plus * (theta - p.theta_lh_plus)
    if theta < p.theta_lh_minus:
        return -p.m_lh_minus - p.k_minus * (p.theta_lh_minus - theta)
    return -p.m_lh_minus + (p.m_lh_plus + p.m_lh_minus) * (theta - p.theta_lh_minus) / (
        p.theta_lh_plus - p.theta_lh_minus
    )


def inverse_spring(p: ThrottleParams, torque: float) -> float:
    """The angle θ [rad] at which T_s(θ) = torque (the curve is monotone when k± > 0)."""
    if torque > p.m_lh_plus:
        if p.k_plus == 0:
            return p.theta_max
        return p.theta_lh_plus + (torque - p.m_lh_plus) / p.k_plus
    if torque < -p.m_lh_minus:
        if p.k_minus == 0:
            return p.theta_min
        return p.theta_lh_minus - (-p.m_lh_minus - torque) / p.k_minus
    if p.k_lh == 0 or not math.isfinite(p.k_lh):
        return p.theta_lh
    return p.theta_lh_minus + (torque + p.m_lh_minus) / p.k_lh
