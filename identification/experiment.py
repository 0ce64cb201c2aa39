"""Identification experiments: the inputs to run on a rig, and simulated logs of them.

Recommended experiments (docs/identification.md):

* **Slow triangular sweep** (open loop, spec ch. 4 / Figure 11): ±40 % duty, 20 s period, 2 periods
  at 500 Hz — the data of the hysteresis method.  :func:`triangle_sweep` (from the model's static map).
* **Random steps** (closed loop): angle steps to random levels over the travel, held 0.3–1 s, under
  a stiff experiment controller — fast transients that carry J/K and K_fv/K for batch LS, MHE and
  the Kalman filters.  :func:`random_steps_reference`.
* **WLTC-like reference**: holds, ramps and tip-ins in the driving range, as the ECU would ask for
  while driving (the online estimator's normal diet).  :func:`wltc_like_reference`.

The experiment controller (:class:`ExperimentController`) is a plain PID with spring feed-forward
and a softened friction compensation from a prior parameter set: identification needs only some
stabilising loop, and this one lives here so that ``identification`` depends on ``mpc_throttle.model``
alone.  Simulated logs use the exact JAX plant and the ADS1115/potentiometer sensor model, with
seeded noise, and are returned as :class:`~identification.logs.Log`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.static_map import triangle_sweep
from mpc_throttle.model.timing import CONTROL_PERIOD_S

from .logs import Log

__all__ = [
    "triangle_sweep",
    "random_steps_reference",
    "wltc_like_reference",
    "ExperimentController",
    "simulate_open_loop",
    "simulate_closed_loop",
    "random_params",
    "shifted_limp_home",
]

_DEG = math.pi / 180.0


class ExperimentError(ValueError):
    """An experiment definition that cannot be run."""


def random_steps_reference(duration_s: float = 20.0, dt: float = CONTROL_PERIOD_S, *, seed: int = 0,
                           lo_deg: float = 3.0, hi_deg: float = 80.0,
                           hold_s: tuple[float, float] = (0.3, 1.0)) -> np.ndarray:
    """Angle reference [rad]: steps to uniform random levels in [lo, hi] °, held hold_s [s]."""
    if not (duration_s > 0 and dt > 0 and hi_deg > lo_deg and 0 < hold_s[0] <= hold_s[1]):
        raise ExperimentError("need duration_s > 0, dt > 0, hi_deg > lo_deg and 0 < hold_s[0] ≤ hold_s[1]")
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / dt))
    r = np.empty(n)
    k = 0
    level = rng.uniform(lo_deg, hi_deg)
    while k < n:
        m = int(round(rng.uniform(*hold_s) / dt))
        r[k: k + m] = level
        k += m
        level = rng.uniform(lo_deg, hi_deg)
    return r * _DEG


def wltc_like_reference(duration_s: float = 60.0, dt: float = CONTROL_PERIOD_S, *, seed: int = 0,
                        lo_deg: float = 14.0, hi_deg: float = 60.0) -> np.ndarray:
    """Angle reference [rad] with the texture of a WLTC drive: ramps, holds, tip-ins, ripple.

    Segments of 0.5–4 s: a ramp (0.1–1.5 s) to a new level in [lo, hi] ° followed by a hold with a
    small ripple (±0–1°, 0.5–3 Hz) as the ECU's pressure loop would add.
    """
    if not (duration_s > 0 and dt > 0 and hi_deg > lo_deg):
        raise ExperimentError("need duration_s > 0, dt > 0 and hi_deg > lo_deg")
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / dt))
    r = np.empty(n)
    k = 0
    level = 0.5 * (lo_deg + hi_deg)
    while k < n:
        new = rng.uniform(lo_deg, hi_deg)
        ramp = int(round(rng.uniform(0.1, 1.5) / dt))
        hold = int(round(rng.uniform(0.5, 4.0) / dt))
        seg = np.concatenate([np.linspace(level, new, ramp, endpoint=False), np.full(hold, new)])
        t = np.arange(seg.size) * dt
        seg = seg + rng.uniform(0.0, 1.0) * np.sin(2 * math.pi * rng.uniform(0.5, 3.0) * t) * (t > ramp * dt)
        m = min(seg.size, n - k)
        r[k: k + m] = seg[:m]
        k += m
        level = new
    return np.clip(r, lo_deg - 1.0, hi_deg + 1.0) * _DEG


@dataclass(frozen=True)
class ExperimentController:
    """PID with feed-forward for identification experiments (not a product controller).

    u = T_s(r)/K + c_f·(T_c/K)·tanh(e/e_f) + k_p·e + k_i·∫e − k_d·ω̂, saturated to ±100 %, with
    the integrator frozen while saturated (anti-windup).  Feed-forward terms from the prior.

    Attributes:
        k_p: proportional gain [%/rad].  k_i: integral gain [%/(rad·s)].  k_d: rate gain [%·s/rad].
        c_f: fraction of the prior friction compensated [-].  e_f: its smoothing angle [rad].
        omega_tau: time constant of the rate estimate's low-pass [s].
    """

    k_p: float = 250.0
    k_i: float = 400.0
    k_d: float = 3.0
    c_f: float = 0.8
    e_f: float = 0.3 * _DEG
    omega_tau: float = 0.004


def _as_log(theta_meas: np.ndarray, u: np.ndarray, dt: float, comments: tuple[str, ...],
            extra: dict[str, np.ndarray] | None = None) -> Log:
    t = np.arange(u.size) * dt
    return Log(t, np.asarray(u, dtype=float), np.asarray(theta_meas, dtype=float), extra or {}, comments)


def _noise(n: int, seed: int | None, angle_noise_deg: float | None = None) -> np.ndarray:
    """Standard-normal ADC noise per sensor, shape (n, 2), scaled so that the calibrated mean of
    the two sensors has ``angle_noise_deg`` [°] RMS when given (the ADS1115's own ≈ 190 µV when
    None); quantisation is applied after it by the sensor model."""
    if seed is None:
        return np.zeros((n, 2))
    z = np.random.default_rng(seed).standard_normal((n, 2))
    if angle_noise_deg is None:
        return z
    from mpc_throttle.model.sensors import ADS1115, DEFAULT_SENSORS

    if not (angle_noise_deg >= 0 and math.isfinite(angle_noise_deg)):
        raise ExperimentError(f"angle_noise_deg must be a finite RMS ≥ 0 °, got {angle_noise_deg!r}")
    gains = (abs(DEFAULT_SENSORS.first.gain_V_per_rad), abs(DEFAULT_SENSORS.second.gain_V_per_rad))
    # mean of two independent sensor angles: σ_mean² = (σ1² + σ2²)/4 with σ_i = σ_V/g_i
    per_volt = 0.5 * math.sqrt(1.0 / gains[0] ** 2 + 1.0 / gains[1] ** 2)  # rad of the mean per V
    sigma_v = math.radians(angle_noise_deg) / per_volt
    return z * (sigma_v / ADS1115().noise_V)


def simulate_open_loop(p: ThrottleParams, u: np.ndarray, dt: float = CONTROL_PERIOD_S, *, seed: int | None = 0,
                       substeps: int = 10, theta0: float | None = None,
                       angle_noise_deg: float | None = None) -> Log:
    """A log of the exact plant driven by ``u`` [%] from rest, measured through the sensor model.

    Row k holds (t_k, u_k, θ_meas(t_k)): the angle read at t_k, then u_k applied until t_k+dt.
    ``seed=None`` gives noise-free (but still quantised) readings; ``angle_noise_deg`` sets the RMS
    angle noise [°] before the ADS1115's quantisation (default: the ADC's own noise, ≈ 0.003°).
    """
    from mpc_throttle.model.plant import simulate_jit
    from mpc_throttle.model.sensors import measure_angle

    u = np.clip(np.asarray(u, dtype=float), -100.0, 100.0)
    th0 = float(p.theta_lh if theta0 is None else theta0)
    xs = simulate_jit(p, (th0, 0.0), u, dt=dt, substeps=substeps)
    theta = np.concatenate([[th0], np.asarray(xs.theta)[:-1]])
    meas = measure_angle(theta, _noise(u.size, seed, angle_noise_deg))
    return _as_log(meas, u, dt, ("open-loop experiment, exact plant, ADS1115 860 SPS",),
                   {"theta_true_deg": np.degrees(theta)})


def simulate_closed_loop(p: ThrottleParams, reference: np.ndarray, dt: float = CONTROL_PERIOD_S, *,
                         prior: ThrottleParams | None = None, seed: int | None = 0,
                         controller: ExperimentController = ExperimentController(),
                         switch: tuple[float, ThrottleParams] | None = None,
                         substeps: int = 10, angle_noise_deg: float | None = None) -> Log:
    """A closed-loop log: the experiment controller tracking ``reference`` [rad] on the exact plant.

    Args:
        p: the plant.  prior: the parameters the controller's feed-forward uses (default ``p``).
        switch: (t_s [s], params) — the plant becomes ``params`` from time t_s on (aging test).
        seed: sensor-noise seed (None: no noise).
        angle_noise_deg: RMS angle noise [°] before quantisation (default: the ADC's own).
    """
    from mpc_throttle._jax import jnp

    q = p if prior is None else prior
    n = int(np.asarray(reference).shape[0])
    p2 = p if switch is None else switch[1]
    k_switch = n if switch is None else int(round(switch[0] / dt))
    xs = (jnp.arange(n), jnp.asarray(reference, dtype=float), jnp.asarray(_noise(n, seed, angle_noise_deg)))
    y, u, theta = _closed_loop_scan()(p, p2, q, k_switch, xs, controller, dt, substeps)
    return _as_log(np.asarray(y), np.asarray(u), dt, ("closed-loop experiment, exact plant, ADS1115 860 SPS",),
                   {"theta_true_deg": np.degrees(np.asarray(theta)), "r_deg": np.degrees(np.asarray(reference))})


_SCAN = None


def _closed_loop_scan():
    """The jitted closed-loop scan (built once; parameters are traced, so no recompilation)."""
    global _SCAN
    if _SCAN is not None:
        return _SCAN
    from mpc_throttle._jax import jax, jnp
    from mpc_throttle.model.plant import PlantState, step
    from mpc_throttle.model.sensors import measure_angle
    from mpc_throttle.model.spring import spring_torque

    def run(p, p2, q, k_switch, xs, c, dt, substeps):
        a = dt / (c.omega_tau + dt)

        def body(carry, inp):
            x, integ, y_prev, om_f = carry
            k, rk, nk = inp
            y = measure_angle(x.theta, nk, xp=jnp)
            om_f = om_f + a * ((y - y_prev) / dt - om_f)
            e = rk - y
            ff = spring_torque(q, rk, jnp) / q.K + c.c_f * q.T_c / q.K * jnp.tanh(e / c.e_f)
            u_raw = ff + c.k_p * e + c.k_i * integ - c.k_d * om_f
            u = jnp.clip(u_raw, -100.0, 100.0)
            integ = jnp.where(jnp.abs(u_raw) < 100.0, integ + e * dt, integ)
            pk = jax.tree_util.tree_map(lambda a1, a2: jnp.where(k < k_switch, a1, a2), p, p2)
            x1 = step(pk, x, u, dt, substeps)
            return (x1, integ, y, om_f), (y, u, x.theta)

        th0 = p.theta_lh
        x0 = PlantState(jnp.asarray(th0, dtype=float), jnp.asarray(0.0))
        init = (x0, jnp.asarray(0.0), jnp.asarray(th0, dtype=float), jnp.asarray(0.0))
        return jax.lax.scan(body, init, xs)[1]

    _SCAN = jax.jit(run, static_argnames=("c", "dt", "substeps"))
    return _SCAN


def random_params(seed: int, base: ThrottleParams | None = None, spread: float = 0.25) -> ThrottleParams:
    """A random but plausible throttle: each figure of ``base`` scaled by U(1−spread, 1+spread).

    The limp-home edges move by up to ±1.5° and the preloads stay above the friction (so the
    plate returns to limp-home unpowered, as a real throttle must).
    """
    from mpc_throttle.model.presets import preset

    b = preset("new") if base is None else base
    rng = np.random.default_rng(seed)

    def f():
        return float(rng.uniform(1 - spread, 1 + spread))

    T_c = b.T_c * f()
    return b.replace(
        J=b.J * f(), K=b.K * f(), K_fv=b.K_fv * f(), T_c=T_c,
        m_lh_minus=max(b.m_lh_minus * f(), 1.05 * T_c), m_lh_plus=max(b.m_lh_plus * f(), 1.05 * T_c),
        k_minus=b.k_minus * f(), k_plus=b.k_plus * f(),
        theta_lh_minus=b.theta_lh_minus + rng.uniform(-1.5, 1.5) * _DEG,
        theta_lh_plus=b.theta_lh_plus + rng.uniform(-1.5, 1.5) * _DEG,
    )


def shifted_limp_home(base: ThrottleParams | None = None) -> ThrottleParams:
    """A throttle unlike ``base`` (default ``new``) where a fixed calibration hurts most: the
    limp-home band ≈ 1° lower and narrower (7.2°–10.4°), asymmetric springs (m_lh- 0.45, m_lh+
    0.34 N·m; k- 0.25, k+ 0.075 N·m/rad), J and K_fv +15 %, K −8 % and T_c/K +25 %: the test case
    of the identification robustness work (inside the fleet's ranges, :mod:`mpc_throttle.model.fleet`)."""
    from mpc_throttle.model.presets import preset

    b = preset("new") if base is None else base
    return b.replace(theta_lh_minus=7.2 * _DEG, theta_lh_plus=10.4 * _DEG, m_lh_minus=0.45, m_lh_plus=0.34,
                     k_minus=0.25, k_plus=0.075, J=b.J * 1.15, K_fv=b.K_fv * 1.15, K=b.K * 0.92,
                     T_c=b.T_c * 1.25 * 0.92)
