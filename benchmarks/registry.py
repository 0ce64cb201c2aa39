"""What the benchmark can run: controllers by name, throttles, and drift scenarios.

Controllers (``--controllers``):

* ``pid``  — :class:`mpc_throttle.PID`, tuned from the controller's parameters.
* ``str``  — :class:`mpc_throttle.STR` (self-tuning: RLS + pole placement).
* ``mrac`` — :class:`mpc_throttle.MRAC` (MIT rule with projection).
* ``mpc``  — the online MPC (OSQP on the Pi).  In the JAX closed loop it runs as the explicit
  solution of the *same* QP (exact in every critical region; tests/test_mpc_jax.py: same u as
  OSQP to 1e-5), so its tracking figures equal ``empc``'s; the two differ in their deployable
  form and its compute time.
* ``empc`` — the explicit MPC (piecewise-affine law, point location; plain C on the Pi).

Scenarios (``--scenario``): the true plant drifts during the run while the controller starts from
the throttle's nominal parameters; p(t) = p_a + w(t)·(p_b − p_a):

* ``none``          — no drift.
* ``aging``         — slow aging over the run, w: 0 → 1, towards the throttle aged as
  ``aged_350k`` is aged relative to ``new``.
* ``friction_step`` — Coulomb friction +50 % at mid-run (contamination, icing).
* ``hot``           — warm-up: w rises to 1 over the first 600 s towards the ``hot`` ratios.
* ``cold``          — cold start: w falls from 1 to 0 over the first 600 s from the ``cold`` ratios.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpc_throttle.model.params import FIELD_UNITS, ThrottleParams
from mpc_throttle.model.presets import preset

__all__ = ["CONTROLLERS", "SCENARIOS", "BenchInputError", "make_law", "scenario_target", "scenario_weights",
           "parse_controllers"]

CONTROLLERS = {
    "pid": "PID with friction/limp-home compensation, anti-windup, bumpless transfer, scheduling",
    "str": "self-tuning regulator: RLS + pole placement (Åström–Wittenmark)",
    "mrac": "model-reference adaptive control, MIT rule with normalisation and projection",
    "mpc": "online MPC (OSQP); in the JAX loop the same QP solved explicitly",
    "empc": "explicit MPC: piecewise-affine law over critical regions",
}

SCENARIOS = {
    "none": "no drift",
    "aging": "slow aging over the run towards the aged_350k ratios",
    "friction_step": "Coulomb friction +50 % at mid-run",
    "hot": "warm-up over the first 600 s towards the hot ratios",
    "cold": "cold start: from the cold ratios back to nominal over the first 600 s",
}

_ANGLES = ("theta_lh_minus", "theta_lh_plus", "theta_min", "theta_max")


class BenchInputError(ValueError):
    """A controller, cycle, throttle or scenario the benchmark does not know."""


def parse_controllers(text: str) -> list[str]:
    names = [t.strip().lower() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in CONTROLLERS]
    if unknown or not names:
        raise BenchInputError(f"unknown controller(s) {unknown or text!r}; choose from {', '.join(CONTROLLERS)}")
    return list(dict.fromkeys(names))


def make_law(name: str, p_ctrl: ThrottleParams, dt: float = 0.002) -> Any:
    """The JAX form of controller ``name`` built for the nominal parameters ``p_ctrl``."""
    if name == "pid":
        from mpc_throttle.control.pid import PID

        return PID(dt=dt)
    if name == "str":
        from mpc_throttle.control.str_ import STR

        return STR(dt=dt)
    if name == "mrac":
        from mpc_throttle.control.mrac import MRAC

        return MRAC(dt=dt)
    if name in ("mpc", "empc"):
        from mpc_throttle.control.mpc import ExplicitMPCJax

        return ExplicitMPCJax.from_params(p_ctrl)
    raise BenchInputError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")


def _apply_ratios(p: ThrottleParams, ref: ThrottleParams, changed: ThrottleParams) -> ThrottleParams:
    """p changed as ``changed`` differs from ``ref``: torques and J by ratio, angles by offset."""
    out = {}
    for k in FIELD_UNITS:
        v, a, b = float(getattr(p, k)), float(getattr(ref, k)), float(getattr(changed, k))
        out[k] = v + (b - a) if k in _ANGLES else (v * b / a if a != 0 else b)
    return ThrottleParams(**out)


def scenario_target(name: str, p: ThrottleParams) -> ThrottleParams:
    """p_b of the scenario for a throttle p (p itself for ``none``)."""
    new = preset("new")
    if name == "none":
        return p
    if name == "aging":
        return _apply_ratios(p, new, preset("aged_350k"))
    if name == "friction_step":
        return p.replace(T_c=1.5 * p.T_c)
    if name in ("hot", "cold"):
        return _apply_ratios(p, new, preset(name))
    raise BenchInputError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")


def scenario_weights(name: str, n: int, dt: float) -> np.ndarray:
    """w(t) of the scenario over n control periods."""
    t = np.arange(n) * dt
    T = max(n * dt, dt)
    if name == "none":
        return np.zeros(n)
    if name == "aging":
        return t / T
    if name == "friction_step":
        return (t >= 0.5 * T).astype(float)
    ramp = np.clip(t / min(600.0, 0.5 * T), 0.0, 1.0)
    if name == "hot":
        return ramp
    if name == "cold":
        return 1.0 - ramp
    raise BenchInputError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")
