"""Run the generated C from the Python loop: the online law on generated OSQP, the explicit law in C.

The observer, compensation and saturation stay the laws' own (a few float operations); only the
QP solve or the point location moves to C.  Typical use on the Pi::

    lib = build_osqp(generate_osqp(build_qp(params), "gen/osqp"))
    state = with_generated_osqp(MPC().init(params, y0, r0), lib)
    runner = ControllerRunner(...)  # or call MPC().step(state, r, y) directly

    step = explicit_c_step(ExplicitMPC(), ExplicitC(build_explicit_c(table, "gen/empc")))
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np

from ..control.base import U_MAX
from ..control.compensation import PY
from ..control.mpc import P_C, ExplicitMPC, ExplicitState, MPCState, QPForm, observe, step_parameter
from .casadi_c import CasadiPrep
from .explicit_c import ExplicitC
from .osqp_c import OSQPC

__all__ = ["GeneratedOSQPSolver", "with_generated_osqp", "explicit_c_step", "full_c_step"]


class GeneratedOSQPSolver:
    """The generated OSQP behind the online law's solver interface (``solve``, ``update_form``)."""

    def __init__(self, c: OSQPC):
        self.c = c
        self.n_rescued = 0  # the generated C has no second method: what it does not solve falls back

    def solve(self, p: np.ndarray) -> tuple[np.ndarray, bool]:
        z, status = self.c.solve(p)
        return z, status == 1 and bool(np.all(np.isfinite(z)))

    def update_form(self, form: QPForm) -> None:
        self.c.update_form(form)


def with_generated_osqp(state: MPCState, library: str | os.PathLike[str] | OSQPC,
                        prefix: str = "thr_", target: str | os.PathLike[str] | OSQPC | None = None) -> MPCState:
    """The online MPC state with its Python OSQP replaced by the generated C solver.

    ``MPC.step`` and ``MPC.set_params`` then run on the C (set_params pushes new matrices).
    ``library`` is the C of the QP without the target (``state.form``); ``target``, if given, the
    C of the QP the law solves when given the target (``state.t_form``, generated from
    ``settings.with_target()``), else that one stays on Python's OSQP.
    """
    c = library if isinstance(library, OSQPC) else OSQPC(library, prefix)
    c.update_form(state.form)  # the state's current parameters, whatever the C was generated from
    state = state._replace(solver=GeneratedOSQPSolver(c))
    if target is not None:
        if state.t_form is None:
            raise ValueError("target= is the C of the law's target QP, and this law has none (with_target=False)")
        ct = target if isinstance(target, OSQPC) else OSQPC(target, prefix)
        ct.update_form(state.t_form)
        state = state._replace(t_solver=GeneratedOSQPSolver(ct))
    return state


StepFn = Callable[..., tuple[Any, float]]


def explicit_c_step(law: ExplicitMPC, c: ExplicitC) -> StepFn:
    """A ``step_fn`` for :class:`~mpc_throttle.control.base.ControllerRunner`: ExplicitMPC.step with
    the point location in C.  A new table in the state (``BackgroundRecompute``) is pushed into
    the C on the next call (the C starts with the table it was emitted from)."""
    s = law.settings.mpc
    tables: list[Any] = [None]

    def step(state: ExplicitState, r: float, y: float, target: float | None = None) -> tuple[ExplicitState, float]:
        if tables[0] is None:
            tables[0] = state.table  # assume the emitted table until the state brings another
        elif state.table is not tables[0]:
            c.set_table(state.table)
            tables[0] = state.table
        xhat = observe(state.observer, state.xhat, state.v_prev, float(y))
        p, u_c, _ = step_parameter(state.params, s, state.preview, xhat, state.v_prev, float(r),
                                   None if target is None else float(target), PY)
        w0, k = c.evaluate(p, state.region)
        u = min(max(w0 + p[P_C], -U_MAX), U_MAX)
        return state._replace(xhat=xhat, v_prev=u - u_c, r_prev=float(r), region=k), u

    return step


def full_c_step(law: ExplicitMPC, prep: CasadiPrep, c: ExplicitC) -> StepFn:
    """A ``step_fn`` with the whole period in generated C: the CasADi prep (observer,
    compensation, p), then the explicit law's point location; Python only moves numbers between
    the two.  New parameters in the state (``law.swap``/``BackgroundRecompute``) are pushed into
    the prep's inputs on the next call."""
    last: list[Any] = [None, None]

    def step(state: ExplicitState, r: float, y: float, target: float | None = None) -> tuple[ExplicitState, float]:
        if last[1] is None:
            last[1] = state.table
        elif state.table is not last[1]:
            c.set_table(state.table)
            last[1] = state.table
            last[0] = None  # the new table's preview map goes to the prep too
        if state.params is not last[0]:
            prep.set_model(state.params, state.observer, state.table.preview)
            last[0] = state.params
        xhat, p, u_c = prep(state.xhat, state.v_prev, float(r), float(y), target)
        w0, k = c.evaluate(p, state.region)
        u = min(max(w0 + p[P_C], -U_MAX), U_MAX)
        return state._replace(xhat=xhat, v_prev=u - u_c, r_prev=float(r), region=k), u

    return step
