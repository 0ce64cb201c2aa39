"""The exact throttle plant in JAX: Karnopp stiction, limp-home spring, inelastic end stops.

Dynamics (spec eq. 5–7, DESIGN.md), with the input held over the control period (ZOH):

    J·dω/dt = K·u − T_s(θ) − K_fv·ω − T_f,     dθ/dt = ω,     |u| ≤ 100 %

Integration, per substep of length h = dt/substeps:

1. **Stick test** (eq. 7, Karnopp 1985): at ω = 0 the plate stays put while the net torque
   |K·u − T_s(θ)| ≤ T_c — friction cancels it exactly.
2. **Sliding**: otherwise the friction direction s is sign(ω) (or, at breakaway, the sign of the
   net torque) and the smooth ODE with T_f = T_c·s is integrated by classical RK4.
3. **Stopping**: if the velocity changes sign within the substep (only possible with T_c > 0) the
   plate stops there: the stop time is found by linear interpolation of ω and the plate is put at
   the stop angle at rest.  The next substep's stick test then decides whether it stays or starts
   back the other way, so a restart is at most one substep (0.2 ms at 5 kHz) late.  This keeps
   stick–slip exact to first order in h without the velocity dead band of Karnopp's original
   formulation.
4. **End stops** θ_min, θ_max are inelastic: the angle is clamped and the velocity set to zero.

Between events the scheme is fourth order, so frictionless free motion matches an ODE solver to
rtol 1e-6 (tests/test_plant.py).  :mod:`.plant_py` is the same algorithm in plain Python for the
Pi's simulated hardware; a test shows both agree.
"""

from __future__ import annotations

from typing import NamedTuple

from .._jax import jax, jnp
from .params import ThrottleParams
from .timing import CONTROL_PERIOD_S

__all__ = ["PlantState", "U_MAX", "step", "step_packed", "pack", "complete_packed", "packed_view", "spring_packed",
           "simulate",
           "substep", "DEFAULT_SUBSTEPS"]

U_MAX = 100.0  #: input saturation [% duty]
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


def pack(p: ThrottleParams) -> jax.Array:
    """The parameters as one array (the 12 fields, 1/J and the limp-home slope) for :func:`step_packed`.

    Closed loops that step the plant many times pack once, outside their scan: the loop then
    carries one operand instead of twelve (see :class:`_Packed`).
    """
    return complete_packed(jnp.stack([jnp.asarray(getattr(p, n), dtype=float) for n in _PARAM_FIELDS]))


def complete_packed(fields: jax.Array) -> jax.Array:
    """The 12 fields in :data:`_PARAM_FIELDS` order → the packed array (adds 1/J and k_lh)."""
    v = _Packed(*(fields[i] for i in range(12)), None, None)
    k_lh = (v.m_lh_plus + v.m_lh_minus) / (v.theta_lh_plus - v.theta_lh_minus)
    return jnp.concatenate([fields, jnp.stack([1.0 / v.J, k_lh])])





def spring_packed(q: _Packed, theta):  # q: packed_view(pack(p))
    """Spec eq. 6 written with ramps: the same piecewise-linear curve as :func:`.spring.spring_torque`
    (a test checks), but two ``max`` instead of three branches and two selects per evaluation."""
    return (-q.m_lh_minus + q.k_minus * (theta - q.theta_lh_minus)
            + (q.k_lh - q.k_minus) * jnp.maximum(theta - q.theta_lh_minus, 0.0)
            + (q.k_plus - q.k_lh) * jnp.maximum(theta - q.theta_lh_plus, 0.0))


def _substep(q: _Packed, theta, omega, u, h):
    """One substep on the packed parameters; returns (θ, ω).  See the module docstring."""
    Tu = q.K * u
    T_net0 = Tu - spring_packed(q, theta)
    moving = omega != 0.0
    stuck = jnp.logical_not(moving) & (jnp.abs(T_net0) <= q.T_c)
    s = jnp.where(moving, jnp.sign(omega), jnp.sign(T_net0))
    T_fric = q.T_c * s

    def accel(th, om):
        return (Tu - spring_packed(q, th) - q.K_fv * om - T_fric) * q.inv_J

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

    # The plate stops inside the substep when friction acts and the velocity reverses: it is put at
    # the stop angle (stop time by linear interpolation of ω) with ω = 0, and the next substep's
    # stick test decides whether it stays or starts back.
    reversed_ = moving & (omega1 * s < 0.0) & (q.T_c > 0.0)
    frac = omega / jnp.where(reversed_, omega - omega1, 1.0)
    theta1 = jnp.where(reversed_, theta + 0.5 * omega * frac * h, theta1)
    omega1 = jnp.where(reversed_, 0.0, omega1)
    theta1 = jnp.where(stuck, theta, theta1)
    omega1 = jnp.where(stuck, 0.0, omega1)

    # Inelastic end stops.
    omega1 = jnp.where((theta1 >= q.theta_max) & (omega1 > 0.0), 0.0, omega1)
    omega1 = jnp.where((theta1 <= q.theta_min) & (omega1 < 0.0), 0.0, omega1)
    theta1 = jnp.clip(theta1, q.theta_min, q.theta_max)
    return theta1, omega1


def packed_view(c: jax.Array) -> _Packed:
    """Named access to a packed parameter array (fields, ``inv_J``, ``k_lh``)."""
    return _Packed(*(c[i] for i in range(len(_Packed._fields))))


def substep(p: ThrottleParams, x: PlantState, u: jax.Array, h: float) -> PlantState:
    """Advance the plant by one substep h [s] at duty u [%] (already saturated)."""
    q = _Packed(*pack(p))
    return PlantState(*_substep(q, jnp.asarray(x[0], float), jnp.asarray(x[1], float), u, h))


def step(
    p: ThrottleParams,
    x: PlantState,
    u: jax.Array,
    dt: float = CONTROL_PERIOD_S,
    substeps: int = DEFAULT_SUBSTEPS,
) -> PlantState:
    """Advance by one control period dt [s] with u [%] held (ZOH) over ``substeps`` substeps."""
    return step_packed(pack(p), x, u, dt, substeps)


def step_packed(
    c: jax.Array,
    x: PlantState,
    u: jax.Array,
    dt: float = CONTROL_PERIOD_S,
    substeps: int = DEFAULT_SUBSTEPS,
) -> PlantState:
    """:func:`step` on parameters packed by :func:`pack`."""
    if int(substeps) < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    u = jnp.clip(u, -U_MAX, U_MAX)
    h = dt / substeps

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
    dt: float = CONTROL_PERIOD_S,
    substeps: int = DEFAULT_SUBSTEPS,
) -> PlantState:
    """Open-loop simulation: states after each of the len(u) control periods.

    Returns a :class:`PlantState` of arrays of shape (len(u),): entry k is the state at the end of
    period k.  Jit- and vmap-friendly (``dt`` and ``substeps`` are static).
    """
    x0 = PlantState(jnp.asarray(x0[0], dtype=float), jnp.asarray(x0[1], dtype=float))
    c = pack(p)

    def body(x, uk):
        x1 = step_packed(c, x, uk, dt, substeps)
        return x1, x1

    _, xs = jax.lax.scan(body, x0, jnp.asarray(u, dtype=float))
    return xs


simulate_jit = jax.jit(simulate, static_argnames=("dt", "substeps"))
