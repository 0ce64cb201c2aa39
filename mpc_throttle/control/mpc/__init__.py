"""Model predictive control of the throttle: one parametric QP, solved by every back-end.

One concept per module:

* :mod:`.qp` — settings, the compensated linear model, the condensed QP
  min ½z'Hz + (F p + f)'z s.t. G z ≤ W + S p and the parameter map p(x̂, r) (the single source
  every back-end solves, and the tests' cvxpy reference with them);
* :mod:`.preview` — the shaped reference ahead (the setpoint limit's ramp toward the target) as
  the QP's preview forces;
* :mod:`.observer` — the offset-free Kalman filter on (θ, ω, d);
* :mod:`.online` — the online law :class:`MPC` (OSQP set up once, warm-started);
* :mod:`.mpqp` — the multi-parametric solution: the explicit law's region table;
* :mod:`.explicit` — the explicit law :class:`ExplicitMPC` (point location) and its background
  rebuild;
* :mod:`.jax_form` — the explicit law as a pure JAX controller (jit, scan, vmap).

Names load lazily (``from mpc_throttle.control.mpc import MPC`` imports neither JAX nor OSQP until
they are needed); the generated C is in :mod:`mpc_throttle.codegen`.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    **dict.fromkeys(("MPCError", "MPCSettings", "QPForm", "build_qp", "compensated_model", "qp_parameter",
                     "clip_reference", "check_inputs", "N_BASE", "P_PREVIEW", "n_parameters",
                     "P_E", "P_OMEGA", "P_WPREV", "P_C", "P_R", "hull_index", "kink_index", "kink_offsets",
                     "SETTLE_BAND_DEG"), "qp"),
    **dict.fromkeys(("PreviewMap", "preview_map", "preview_reference", "preview_forces", "preview_forces_dense",
                     "step_parameter"), "preview"),
    **dict.fromkeys(("ObserverModel", "build_observer", "observe", "rebase_disturbance"), "observer"),
    **dict.fromkeys(("OSQPSolver", "MPCState", "MPC", "fallback_input", "osqp_px", "osqp_ax"), "online"),
    **dict.fromkeys(("ExplicitLaw", "ExplicitSettings", "build_explicit", "cached_explicit", "parameter_box",
                     "linear_signature", "linear_drift", "chebyshev_ball", "REGION_TOL"), "mpqp"),
    **dict.fromkeys(("ExplicitMPC", "ExplicitState", "BackgroundRecompute", "locate", "evaluate"), "explicit"),
    **dict.fromkeys(("ExplicitMPCJax", "JaxTable", "JaxMPCState", "evaluate_jax", "jax_table"), "jax_form"),
}

__all__ = list(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'mpc_throttle.control.mpc' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
