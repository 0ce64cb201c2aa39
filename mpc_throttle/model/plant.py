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


class PlantState(NamedTuple):
    """Plate angle θ [rad] and angular velocity ω [rad/s]."""

    theta: jax.Array
    omega: jax.Array


class _Packed(NamedTuple):
    """The parameters as seen inside the substep loop, with 1/J and the limp-home slope folded in.

    Inside ``step`` they travel as *one* array through the loop: on XLA's CPU backend every
    separate loop operand costs a buffer copy per iteration, and a division in the loop body
    splits the fused kernel, so both are done once per control period instead (≈5× faster).
    """

    J: jax.Array
    K: jax.Array
    K_fv: jax.Array
    T_c: jax.Array
    theta_lh_minus: jax.Array
    theta_lh_plus: jax.Array
    m_lh_minus: jax.Array
    m_lh_plus: jax.Array
    k_minus: jax.Array
    k_plus: jax.Array
    theta_min: jax.Array
    theta_max: jax.Array
    inv_J: jax.Array
    k_lh: jax.Array


_PARAM_FIELDS = _Packed._fields[:12]


def _pack(p: ThrottleParams) -> jax.Array:
    vals = [jnp.asarray(getattr(p, n), dtype=float) for n in _PARAM_FIELDS]
    return jnp.stack(vals + [1.0 / vals[0], jnp.asarray(p.k_lh, dtype=float)])


def _substep(q: _Packed, theta, omega, u, h):
    """One substep on the packed parameters; returns (θ, ω).  See the module docstring."""
    Tu = q.K * u
    T_net0 = Tu - spring_torque(q, theta, jnp)
    moving = omega != 0.0
    stuck = jnp.logical_not(moving) & (jnp.abs(T_net0) <= q.T_c)
    s = jnp.where(moving, jnp.sign(omega), jnp.sign(T_net0))
    T_fric = q.T_c * s

    def accel(th, om):
        return (Tu - spring_torque(q, th, jnp) - q.K_fv * om - T_fric) * q.inv_J

    # Classical RK4 on (θ, ω) with the friction direction held over the substep.
    a1 = accel(theta, omega)
    w2 = omega + 0.5 * h * a1
    a2 = accel(theta + 0.5 * h * omega, w2)
    w3 = omega + 0.5 * h * a2
    a3 = accel(theta + 0.5 * h * w2, w3)
    w4 = omega + h * a3
    a4 = accel(theta + h * w3, w4)
    theta1 = theta + h / 6.0 * (omega + 2.0 * w2 + 2.0 * w3 + w4)
    omega1 = omega + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)

    # The plate stops inside the substep when friction acts and the velocity reverses.
    reversed_ = moving & (omega1 * s < 0.0) & (q.T_c > 0.0)
    denom = jnp.where(reversed_, omega - omega1, 1.0)
    frac = jnp.clip(jnp.where(reversed_, omega / denom, 1.0), 0.0, 1.0)
    theta_stop = theta + 0.5 * omega * frac * h
    T_net_stop = Tu - spring_torque(q, theta_stop, jnp)
    rest = (1.0 - frac) * h
    breaks = jnp.abs(T_net_stop) > q.T_c
    omega_after = jnp.where(breaks, rest * (T_net_stop - q.T_c * jnp.sign(T_net_stop)) * q.inv_J, 0.0)
    theta_after = theta_stop + 0.5 * omega_after * rest

    theta1 = jnp.where(reversed_, theta_after, theta1)
    omega1 = jnp.where(reversed_, omega_after, omega1)
    theta1 = jnp.where(stuck, theta, theta1)
    omega1 = jnp.where(stuck, 0.0, omega1)

    # Inelastic end stops.
    omega1 = jnp.where((theta1 >= q.theta_max) & (omega1 > 0.0), 0.0, omega1)
    omega1 = jnp.where((theta1 <= q.theta_min) & (omega1 < 0.0), 0.0, omega1)
    theta1 = jnp.clip(theta1, q.theta_min, q.theta_max)
    return theta1, omega1


def substep(p: ThrottleParams, x: PlantState, u: jax.Array, h: float) -> PlantState:
    """Advance the plant by one substep h [s] at duty u [%] (already saturated)."""
    q = _Packed(*_pack(p))
    return PlantState(*_substep(q, jnp.asarray(x[0], float), jnp.asarray(x[1], float), u, h))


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
    c = _pack(p)

    def body(_, xx):
        q = _Packed(*(c[i] for i in range(len(_Packed._fields))))
        return jnp.stack(_substep(q, xx[0], xx[1], u, h))

    x0 = jnp.stack([jnp.asarray(x[0], dtype=float), jnp.asarray(x[1], dtype=float)])
    x1 = jax.lax.fori_loop(0, substeps, body, x0)
    return PlantState(x1[0], x1[1])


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
