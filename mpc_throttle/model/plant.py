"""The exact throttle plant in JAX: Karnopp stiction, limp-home spring, inelastic end stops.

Dynamics (spec eq. 5–7, DESIGN.md), with the input held over the control period (ZOH):

    J·dω/dt = K·u − T_s(θ) − K_fv·ω − T_f,     dθ/dt = ω,     |u| ≤ 100 %

Integration, per substep of length h = dt/substeps:

1. **Stick test** (eq. 7, Karnopp 1985): at ω = 0 the plate stays put while the net torque
   |K·u − T_s(θ)| ≤ T_c — friction cancels it exactly.
2. **Sliding**: otherwise the friction direction s is sign(ω) (or, at breakaway, the sign of the
   net torque) and the smooth ODE with T_f = T_c·s is integrated by classical RK4.
3. **Stopping**: if the velocity changes sign within the substep (only possible with T_c > 0) the
   plate stops there.  The stop time is found by linear interpolation of ω, the plate is put at
   the stop angle, and over the rest of the substep it either sticks (stick test again) or starts
   back the other way (one explicit step).  This keeps stick–slip exact to first order in h
   without the velocity dead band of Karnopp's original formulation.
4. **End stops** θ_min, θ_max are inelastic: the angle is clamped and the velocity set to zero.

Between events the scheme is fourth order, so frictionless free motion matches an ODE solver to
rtol 1e-6 (tests/test_plant.py).  :mod:`.plant_py` is the same algorithm in plain Python for the
Pi's simulated hardware; a test shows both agree.
"""

from __future__ import annotations

from typing import NamedTuple

from .._jax import jax, jnp
from .params import ThrottleParams
from .spring import spring_torque

__all__ = ["PlantState", "U_MAX", "step", "simulate", "substep", "DEFAULT_DT", "DEFAULT_SUBSTEPS"]

U_MAX = 100.0  #: input saturation [% duty]
DEFAULT_DT = 0.002  #: control period [s] (500 Hz)
DEFAULT_SUBSTEPS = 10  #: plant substeps per control period (5 kHz at 500 Hz)
_UNROLL_LIMIT = 16  # substep loops up to this length are unrolled into straight-line code


class PlantState(NamedTuple):
    """Plate angle θ [rad] and angular velocity ω [rad/s]."""

    theta: jax.Array
    omega: jax.Array


def substep(p: ThrottleParams, x: PlantState, u: jax.Array, h: float) -> PlantState:
    """Advance the plant by one substep h [s] at duty u [%] (already saturated)."""
    theta, omega = x
    Tu = p.K * u
    T_net0 = Tu - spring_torque(p, theta, jnp)
    moving = omega != 0.0
    stuck = jnp.logical_not(moving) & (jnp.abs(T_net0) <= p.T_c)
    s = jnp.where(moving, jnp.sign(omega), jnp.sign(T_net0))
    T_fric = p.T_c * s

    def accel(th, om):
        return (Tu - spring_torque(p, th, jnp) - p.K_fv * om - T_fric) / p.J

    a1 = accel(theta, omega)
    a2 = accel(theta + 0.5 * h * omega, omega + 0.5 * h * a1)
    w2 = omega + 0.5 * h * a1
    a3 = accel(theta + 0.5 * h * w2, omega + 0.5 * h * a2)
    w3 = omega + 0.5 * h * a2
    a4 = accel(theta + h * w3, omega + h * a3)
    w4 = omega + h * a3
    theta1 = theta + h / 6.0 * (omega + 2.0 * w2 + 2.0 * w3 + w4)
    omega1 = omega + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)

    # The plate stops inside the substep when friction acts and the velocity reverses.
    reversed_ = moving & (omega1 * s < 0.0) & (p.T_c > 0.0)
    denom = jnp.where(reversed_, omega - omega1, 1.0)
    frac = jnp.clip(jnp.where(reversed_, omega / denom, 1.0), 0.0, 1.0)
    theta_stop = theta + 0.5 * omega * frac * h
    T_net_stop = Tu - spring_torque(p, theta_stop, jnp)
    rest = (1.0 - frac) * h
    breaks = jnp.abs(T_net_stop) > p.T_c
    omega_after = jnp.where(breaks, rest * (T_net_stop - p.T_c * jnp.sign(T_net_stop)) / p.J, 0.0)
    theta_after = theta_stop + 0.5 * omega_after * rest

    theta1 = jnp.where(reversed_, theta_after, theta1)
    omega1 = jnp.where(reversed_, omega_after, omega1)
    theta1 = jnp.where(stuck, theta, theta1)
    omega1 = jnp.where(stuck, 0.0, omega1)

    # Inelastic end stops.
    hit_max = theta1 >= p.theta_max
    hit_min = theta1 <= p.theta_min
    omega1 = jnp.where(hit_max & (omega1 > 0.0), 0.0, omega1)
    omega1 = jnp.where(hit_min & (omega1 < 0.0), 0.0, omega1)
    theta1 = jnp.clip(theta1, p.theta_min, p.theta_max)
    return PlantState(theta1, omega1)


def step(
    p: ThrottleParams,
    x: PlantState,
    u: jax.Array,
    dt: float = DEFAULT_DT,
    substeps: int = DEFAULT_SUBSTEPS,
) -> PlantState:
    """Advance by one control period dt [s] with u [%] held (ZOH) over ``substeps`` substeps."""
    if int(substeps) < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    u = jnp.clip(u, -U_MAX, U_MAX)
    h = dt / substeps
    x = PlantState(jnp.asarray(x[0], dtype=float), jnp.asarray(x[1], dtype=float))
    if substeps <= _UNROLL_LIMIT:
        for _ in range(substeps):
            x = substep(p, x, u, h)
        return x
    return jax.lax.fori_loop(0, substeps, lambda _, xx: substep(p, xx, u, h), x)


def simulate(
    p: ThrottleParams,
    x0: PlantState | tuple[float, float],
    u: jax.Array,
    dt: float = DEFAULT_DT,
    substeps: int = DEFAULT_SUBSTEPS,
) -> PlantState:
    """Open-loop simulation: states after each of the len(u) control periods.

    Returns a :class:`PlantState` of arrays of shape (len(u),): entry k is the state at the end of
    period k.  Jit- and vmap-friendly (``dt`` and ``substeps`` are static).
    """
    x0 = PlantState(jnp.asarray(x0[0], dtype=float), jnp.asarray(x0[1], dtype=float))

    def body(x, uk):
        x1 = step(p, x, uk, dt, substeps)
        return x1, x1

    _, xs = jax.lax.scan(body, x0, jnp.asarray(u, dtype=float))
    return xs


simulate_jit = jax.jit(simulate, static_argnames=("dt", "substeps"))
