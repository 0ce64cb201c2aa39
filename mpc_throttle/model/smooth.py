"""The smooth, differentiable throttle model (JAX) and its linearisation.

The exact plant (:mod:`.plant`) has three non-smooth parts; here each is replaced by a smooth
function with a width, and the model tends to the plant as the widths go to zero
(tests/test_smooth.py shows a decreasing error sequence):

* Coulomb friction T_c·sign(ω) → T_c·tanh(ω/ε_ω)   (ε_ω [rad/s]); there is no sticking, only a
  creep speed ε_ω·artanh(T_net/T_c) that vanishes with ε_ω.
* The spring kinks at θ_lh± → softplus blends of width ε_θ [rad]:
  T_s(θ) = −m_lh- + k-·(θ−θ_lh-) + (k_lh−k-)·ε_θ·sp((θ−θ_lh-)/ε_θ) + (k+−k_lh)·ε_θ·sp((θ−θ_lh+)/ε_θ),
  with sp(x) = log(1 + eˣ), which is spec eq. 6 exactly as ε_θ → 0.
* The end stops → a stiff one-sided penalty, off inside the travel (the smooth model is for
  identification and design, which stay inside the travel).

``linearise`` gives the continuous (A, B) at an operating point and the ZOH pair at the control
period; by default friction is left out (``friction=False``), i.e. the linear part of the
*compensated* plant that PID/MPC designs use.
"""

from __future__ import annotations

from typing import NamedTuple

from .._jax import jax, jnp
from .params import ThrottleParams
from .timing import CONTROL_PERIOD_S

__all__ = [
    "SmoothSettings",
    "smooth_spring_torque",
    "smooth_dynamics",
    "smooth_step",
    "smooth_simulate",
    "linearise",
    "zoh",
]


class SmoothSettings(NamedTuple):
    """Smoothing widths: ε_ω [rad/s] for friction, ε_θ [rad] for the spring kinks."""

    eps_omega: float = 0.05
    eps_theta: float = 2e-3
    stop_stiffness: float = 200.0  # N·m/rad of the end-stop penalty


def _softplus_width(x, eps):
    return eps * jax.nn.softplus(x / eps)


def smooth_spring_torque(p: ThrottleParams, theta, eps_theta: float):
    """Spring torque of eq. 6 with kinks smoothed over ε_θ [rad]."""
    return (
        -p.m_lh_minus
        + p.k_minus * (theta - p.theta_lh_minus)
        + (p.k_lh - p.k_minus) * _softplus_width(theta - p.theta_lh_minus, eps_theta)
        + (p.k_plus - p.k_lh) * _softplus_width(theta - p.theta_lh_plus, eps_theta)
    )


def smooth_dynamics(p: ThrottleParams, x, u, s: SmoothSettings = SmoothSettings(), friction: bool = True):
    """Continuous-time right-hand side d(θ, ω)/dt of the smooth model; x = (θ, ω)."""
    theta, omega = x[0], x[1]
    torque = p.K * u - smooth_spring_torque(p, theta, s.eps_theta) - p.K_fv * omega
    if friction:
        torque = torque - p.T_c * jnp.tanh(omega / s.eps_omega)
    torque = torque - s.stop_stiffness * (
        jax.nn.relu(theta - p.theta_max) - jax.nn.relu(p.theta_min - theta)
    )
    return jnp.stack([omega, torque / p.J])


def smooth_step(p: ThrottleParams, x, u, dt: float = CONTROL_PERIOD_S, substeps: int = 10,
                s: SmoothSettings = SmoothSettings()):
    """One control period of the smooth model by RK4 substeps; x = array (θ, ω)."""
    u = jnp.clip(u, -100.0, 100.0)
    h = dt / substeps

    def rk4(_, xx):
        k1 = smooth_dynamics(p, xx, u, s)
        k2 = smooth_dynamics(p, xx + 0.5 * h * k1, u, s)
        k3 = smooth_dynamics(p, xx + 0.5 * h * k2, u, s)
        k4 = smooth_dynamics(p, xx + h * k3, u, s)
        return xx + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    return jax.lax.fori_loop(0, substeps, rk4, jnp.asarray(x, dtype=float))


def smooth_simulate(p: ThrottleParams, x0, u, dt: float = CONTROL_PERIOD_S, substeps: int = 10,
                    s: SmoothSettings = SmoothSettings()):
    """States (len(u), 2) after each control period; differentiable in p, x0 and u."""

    def body(x, uk):
        x1 = smooth_step(p, x, uk, dt, substeps, s)
        return x1, x1

    _, xs = jax.lax.scan(body, jnp.asarray(x0, dtype=float), jnp.asarray(u, dtype=float))
    return xs


def zoh(A, B, dt: float):
    """Zero-order-hold discretisation: (Φ, Γ) = blocks of expm([[A, B], [0, 0]]·dt)."""
    A = jnp.asarray(A, dtype=float)
    B = jnp.asarray(B, dtype=float).reshape(A.shape[0], -1)
    n, m = B.shape
    M = jnp.zeros((n + m, n + m)).at[:n, :n].set(A).at[:n, n:].set(B)
    E = jax.scipy.linalg.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def linearise(p: ThrottleParams, theta0, u0=0.0, omega0=0.0, dt: float = CONTROL_PERIOD_S,
              s: SmoothSettings = SmoothSettings(), friction: bool = False):
    """Linearise the smooth model at (θ0, ω0, u0).

    Returns ``(A, B, Phi, Gamma)``: continuous dx/dt = A·dx + B·du and its ZOH pair at ``dt``.
    With ``friction=False`` (default) the Coulomb term is left out: this is the linear part of the
    friction-compensated plant, A = [[0, 1], [−k(θ0)/J, −K_fv/J]], B = [[0], [K/J]].
    """
    x0 = jnp.array([theta0, omega0], dtype=float)

    def f(x, u):
        return smooth_dynamics(p, x, u, s, friction=friction)

    A = jax.jacfwd(f, argnums=0)(x0, jnp.asarray(u0, dtype=float))
    B = jax.jacfwd(f, argnums=1)(x0, jnp.asarray(u0, dtype=float)).reshape(2, 1)
    Phi, Gamma = zoh(A, B, dt)
    return A, B, Phi, Gamma
