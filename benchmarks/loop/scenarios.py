"""The drift scenarios of the benchmark: the true plant changes during a run.

Controllers are the catalogue's (:mod:`mpc_throttle.control.catalog`).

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

import numpy as np

from mpc_throttle.model.params import FIELD_UNITS, ThrottleParams
from mpc_throttle.model.presets import preset

__all__ = ["SCENARIOS", "BenchInputError", "scenario_target", "scenario_weights"]

SCENARIOS = {
    "none": "no drift",
    "aging": "slow aging over the run towards the aged_350k ratios",
    "friction_step": "Coulomb friction +50 % at mid-run",
    "hot": "warm-up over the first 600 s towards the hot ratios",
    "cold": "cold start: from the cold ratios back to nominal over the first 600 s",
}

_ANGLES = ("theta_lh_minus", "theta_lh_plus", "theta_min", "theta_max")


class BenchInputError(ValueError):
    """A cycle, throttle, scenario or option value the benchmark cannot run."""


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
