"""The closed loop on the smooth model, differentiable in the law's settings.

One control period, as the kernel's (:func:`benchmarks.loop.kernel.control_period`) but on the
smooth model (:func:`mpc_throttle.model.smooth.smooth_step`, Coulomb friction as T_c·tanh(ω/ε_ω),
softplus spring kinks) so that ``jax.grad`` sees through it:

    (state, u_k) = law.step(state, r_k, y_k[, target=α_k])
    x(t_k + h·(m − a)) = RK4 substeps of the smooth model, u_k held;  y_k+1 = θ there
    x(t_k+1)           = the remaining a substeps

(m substeps per period, a of them between the sensor sample and the next control instant: the
ADS1115's conversion age, as in the kernel).  No sensor noise or quantisation: the gradient is of
the deterministic loop, the exact plant with the sensor chain validates it (:mod:`.tuner`).

Two friction models (``SmoothLoop.friction``):

* ``"tanh"``: the smooth model of :mod:`mpc_throttle.model.smooth`, T_c·tanh(ω/ε_ω), RK4.  It has
  no sticking: a plate held by a net torque |T_net| < T_c creeps at ε_ω·artanh(T_net/T_c)
  (≈ 0.03 rad/s at T_net = T_c/2 for ε_ω = 0.05), so an integrator that breaks the plate away
  from a small settled error is worth little in that loop, and a tuner lowers K_I (measured:
  docs/tuning.md).
* ``"stick"`` (default): Coulomb friction with sticking, as the plant, in a time-stepping form
  (Moreau's scheme: friction is a constraint on the substep's velocity, not a force of ω).  Over a
  substep h the velocity solves J·(ω⁺ − ω)/h = T − K_fv·ω⁺ − T_f with |T_f| ≤ T_c and T_f opposing
  ω⁺, T = K·u − T_s(θ), whose solution is a dead zone of the "free" torque a = J·ω/h + T:

      ω⁺ = dz(a)/(J/h + K_fv),   dz(a) = sign(a)·max(|a| − T_c, 0);   θ⁺ = θ + h·ω⁺

  (semi-implicit Euler: backward in ω, forward in θ; a plate whose free torque is inside ±T_c
  sticks at once, a moving one stops inside the substep where friction wins, as in the exact
  plant).  The dead zone is smoothed, dz_δ(a) = δ·[sp((a − T_c)/δ) − sp((−a − T_c)/δ)],
  sp = softplus, over δ = ``stick_width``·T_c: a held plate creeps at ≈ δ·e^{−(T_c − |a|)/δ}/(J/h),
  exponentially small away from breakaway (10⁻⁹ rad/s at |a| = T_c/2 and δ = 0.02·T_c), and the
  gradient sees the breakaway as a smooth kink of torque width δ.  The spring kinks are the smooth
  model's softplus blends (:func:`mpc_throttle.model.smooth.smooth_spring_torque`), the end stops
  inelastic as in the plant.

The scan runs in chunks of ``chunk`` periods under ``jax.checkpoint``: reverse mode keeps the
carry at each chunk boundary and recomputes a chunk's inside on the way back, so memory grows with
n/chunk + chunk, not n (a 300 s window is 150,000 periods).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from benchmarks.loop.kernel import strong_types
from mpc_throttle._jax import jax, jnp
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.smooth import SmoothSettings, smooth_spring_torque, smooth_step
from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["SmoothLoop", "rollout", "pad_windows", "stick_step", "FRICTIONS"]

FRICTIONS = ("stick", "tanh")


class SmoothLoop(NamedTuple):
    """Settings of the smooth closed loop.

    dt: control period [s]; substeps: substeps per period (10 → 0.2 ms as the exact plant of the
    kernel; with ``friction="tanh"`` RK4 at 5 → 0.4 ms is inside RK4's stability for the tanh's
    slope T_c/(ε_ω·J) ≈ 2,700 1/s); age_substeps: substeps between the sample and the next
    control instant (6 of 10 at 500 Hz = 1.2 ms, the kernel's default age); smooth: the smoothing
    widths (ε_ω is used by ``"tanh"`` only, ε_θ by both); friction: ``"stick"`` or ``"tanh"``
    (module docstring); stick_width: δ/T_c of the smoothed dead zone (dimensionless); chunk:
    periods per checkpointed chunk.
    """

    dt: float = CONTROL_PERIOD_S
    substeps: int = 10
    age_substeps: int = 6
    smooth: SmoothSettings = SmoothSettings()
    chunk: int = 250
    friction: str = "stick"
    stick_width: float = 0.02


def stick_step(p: ThrottleParams, x: Any, u: Any, dt: float, substeps: int, eps_theta: float,
               width: Any) -> Any:
    """``substeps`` time-stepping substeps of the plate with sticking (module docstring) over dt
    [s] at duty u [%] (held, saturated here); x = (θ [rad], ω [rad/s]); width: δ/T_c."""
    u = jnp.clip(u, -100.0, 100.0)
    h = dt / substeps
    m = p.J / h
    delta = width * p.T_c + 1e-12

    def sub(_, xx):
        th, om = xx[0], xx[1]
        a = m * om + p.K * u - smooth_spring_torque(p, th, eps_theta)
        dz = delta * (jax.nn.softplus((a - p.T_c) / delta) - jax.nn.softplus((-a - p.T_c) / delta))
        om1 = dz / (m + p.K_fv)
        th1 = th + h * om1
        om1 = jnp.where(((th1 >= p.theta_max) & (om1 > 0.0)) | ((th1 <= p.theta_min) & (om1 < 0.0)), 0.0, om1)
        return jnp.stack([jnp.clip(th1, p.theta_min, p.theta_max), om1])

    return jax.lax.fori_loop(0, substeps, sub, jnp.asarray(x, dtype=float))


def pad_windows(r: np.ndarray, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """Pad (lanes, n) to a multiple of chunk by holding the last sample; returns (padded, mask)."""
    r = np.asarray(r, dtype=float)
    n = r.shape[-1]
    n_pad = -(-n // chunk) * chunk
    mask = np.zeros(r.shape[:-1] + (n_pad,))
    mask[..., :n] = 1.0
    if n_pad > n:
        r = np.concatenate([r, np.repeat(r[..., -1:], n_pad - n, axis=-1)], axis=-1)
    return r, mask


def rollout(law: Any, p_ctrl: ThrottleParams, p_plant: ThrottleParams, r: Any, target: Any, s: SmoothLoop,
            theta0: Any = None) -> tuple[Any, Any]:
    """One lane: (θ at each control instant [rad], u [%]), each (n,); n a multiple of ``s.chunk``.

    The plant starts at rest at ``theta0`` (default r[0]), the law on (r[0], θ0).  ``target``:
    the α_ref the setpoint limit heads to (the law's preview), or None.
    """
    n = r.shape[0]
    if n % s.chunk:
        raise ValueError(f"the window of {n} periods is not a multiple of the chunk {s.chunk} (use pad_windows)")
    th0 = r[0] if theta0 is None else theta0
    h = s.dt / s.substeps
    m1, m2 = s.substeps - s.age_substeps, s.age_substeps
    cs0 = strong_types(law.init(p_ctrl, th0, r[0]))
    x0 = jnp.stack([jnp.asarray(th0, dtype=float), jnp.asarray(0.0)])
    if s.friction == "stick":
        def adv(x, u, k):
            return stick_step(p_plant, x, u, h * k, k, s.smooth.eps_theta, s.stick_width)
    elif s.friction == "tanh":
        def adv(x, u, k):
            return smooth_step(p_plant, x, u, h * k, k, s.smooth)
    else:
        raise ValueError(f"friction must be one of {', '.join(FRICTIONS)}, got {s.friction!r}")

    def period(carry, xs):
        cs, x, y = carry
        if target is None:
            cs, u = law.step(cs, xs, y)
        else:
            cs, u = law.step(cs, xs[0], y, target=xs[1])
        x_mid = adv(x, u, m1)
        x1 = adv(x_mid, u, m2) if m2 else x_mid
        return (cs, x1, x_mid[0]), (x[0], u)

    @jax.checkpoint
    def chunk(carry, xs):
        return jax.lax.scan(period, carry, xs)

    xs = r if target is None else jnp.stack([r, target], axis=-1)
    xs = xs.reshape(n // s.chunk, s.chunk, *xs.shape[1:])
    _, (theta, u) = jax.lax.scan(chunk, (cs0, x0, jnp.asarray(th0, dtype=float)), xs)
    return theta.reshape(n), u.reshape(n)
