"""The online MPC law ``MPC``: OSQP set up once, vectors updated each period, warm-started.

Each period: observer step (:mod:`.observer`), QP parameter p (:func:`.qp.qp_parameter`), OSQP
solve of the QP of :func:`.qp.build_qp`, u = w₀* + c.  A parameter change updates the matrices in
place (``update(Px=, Ax=)``, the same sparsity), never a new setup.  A solve that fails falls back
to the saturated LQR tail law and is counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp

from ...model.params import ThrottleParams
from ..base import U_MAX
from ..compensation import PY
from .observer import ObserverModel, build_observer, observe, rebase_disturbance
from .preview import PreviewMap, preview_map, step_parameter
from .qp import (
    P_C,
    P_E,
    P_OMEGA,
    MPCError,
    MPCSettings,
    QPForm,
    build_qp,
    check_inputs,
    clip_reference,
    kink_offsets,
)

__all__ = ["OSQPSolver", "MPCState", "MPC", "fallback_input", "osqp_px", "osqp_ax"]


def osqp_px(form: QPForm) -> np.ndarray:
    """OSQP's P data of the QP: the CSC of H's upper triangle, column-major (column j: rows 0..j)."""
    return np.concatenate([form.H[: j + 1, j] for j in range(form.nz)])


def osqp_ax(form: QPForm) -> np.ndarray:
    """OSQP's A data of the QP: every entry of G, column-major (the dense pattern)."""
    return form.G.T.ravel().copy()


class OSQPSolver:
    """OSQP set up once on the dense-pattern QP; per step only q and u are updated (warm start).

    A solve that ADMM does not finish is tried once more from a cold start, then by DAQP on the
    same QP (:meth:`_active_set`); only when both fail does the law fall back.

    All matrix entries are stored explicitly (dense pattern: the QP is small), so a parameter
    change is an in-place ``update(Px=, Ax=)`` with the same sparsity, never a new setup.
    """

    def __init__(self, form: QPForm, settings: MPCSettings):
        import osqp

        self.settings = settings
        self._form = form
        P = sp.csc_matrix(np.triu(np.ones((form.nz, form.nz))))
        P.data = osqp_px(form)
        A = sp.csc_matrix(np.ones_like(form.G))
        A.data = osqp_ax(form)
        self.solver = osqp.OSQP()
        self.solver.setup(
            P, form.f.copy(), A, np.full(form.m, -np.inf), form.W.copy(),
            eps_abs=settings.eps_abs, eps_rel=settings.eps_rel, polishing=settings.polish,
            warm_starting=True, max_iter=settings.max_iter, verbose=False,
            eps_prim_inf=1e-6, eps_dual_inf=1e-6, polish_refine_iter=10,
        )
        self._solved = int(osqp.SolverStatus.OSQP_SOLVED)
        self.n_rescued = 0  #: solves that ADMM did not finish and the active-set method did

    @property
    def form(self) -> QPForm:
        """The QP the solver holds now."""
        return self._form

    def update_form(self, form: QPForm) -> None:
        """New matrices in place (same pattern): Px, Ax and the vectors' affine maps."""
        if form.G.shape != self._form.G.shape:
            raise MPCError(
                f"the new QP has {form.G.shape} constraints, the solver was set up with "
                f"{self._form.G.shape}: settings that change the QP's size need a new law"
            )
        self._form = form
        self.solver.update(Px=osqp_px(form), Ax=osqp_ax(form))

    def solve(self, p: np.ndarray) -> tuple[np.ndarray, bool]:
        form = self._form
        self.solver.update(q=form.F @ p + form.f, u=form.W + form.S @ p)
        res = self.solver.solve(raise_error=False)
        ok = res.info.status_val == self._solved and bool(np.all(np.isfinite(res.x)))
        if not ok:
            # the last period's iterate can be a poor start when the active set changes (the hull's
            # rows at a move's arrival): once more from a cold start before the law falls back; and
            # never warm-start the next period from a failed iterate
            self.solver.warm_start(x=np.zeros(self._form.nz), y=np.zeros(self._form.m))
            res = self.solver.solve(raise_error=False)
            ok = res.info.status_val == self._solved and bool(np.all(np.isfinite(res.x)))
            if not ok:
                self.solver.warm_start(x=np.zeros(self._form.nz), y=np.zeros(self._form.m))
                return self._active_set(p)
        return res.x, ok

    def _active_set(self, p: np.ndarray) -> tuple[np.ndarray, bool]:
        """The same QP by DAQP (a dual active-set method, exact once its active set is found), when
        ADMM has not converged within ``max_iter`` twice: its iterations grow where the near
        time-optimal plans of the hull make the QP ill-conditioned (``n_rescued`` counts these)."""
        import daqp

        form = self._form
        bu = form.W + form.S @ p
        x, _f, flag, _info = daqp.solve(form.H, form.F @ p + form.f, form.G, bu, np.full(len(bu), -1e30),
                                        np.zeros(len(bu), dtype=np.intc))
        ok = flag >= 1 and bool(np.all(np.isfinite(x)))
        self.n_rescued += int(ok)
        return np.asarray(x), ok


class MPCState(NamedTuple):
    """State of the online MPC.

    ``solver`` is the OSQP workspace (a resource handle, updated in place: warm start and
    matrices); everything else is a value.  ``n_fallback`` counts failed solves.
    """

    params: ThrottleParams
    form: QPForm
    observer: ObserverModel
    xhat: tuple[float, float, float]  # θ̂ [rad], ω̂ [rad/s], d̂ [%]
    v_prev: float  # last input beyond the compensation [%]
    r_prev: float  # last reference [rad] (where the compensation was evaluated: set_params rebases there)
    u_prev: float  # last applied input [%]
    n_fallback: int
    n_steps: int
    solver: Any
    preview: PreviewMap  # the parameter map's tables for the preview forces (of ``form``)
    #: the QP solved when the step is given the target (``MPCSettings.with_target``): its
    #: settings, form, solver and preview tables; None when the law has one QP for both
    t_settings: MPCSettings | None = None
    t_form: QPForm | None = None
    t_solver: Any = None
    t_preview: PreviewMap | None = None
    plan: tuple[float, ...] | None = None  # the last solve's net inputs w₁…w_M [%] (kink offsets)


def fallback_input(form: QPForm, p: tuple[float, ...], xp: Any = PY) -> Any:
    """The safe input when a solve fails: the saturated LQR tail law w = −K·x̃, u = w + c [%]."""
    w = -(form.K_lqr[0] * p[P_E] + form.K_lqr[1] * p[P_OMEGA])
    return xp.clip(w + p[P_C], -U_MAX, U_MAX)


@dataclass(frozen=True)
class MPC:
    """Online MPC: OSQP set up once, vectors updated each period, matrices on a parameter change.

    Use through :class:`~mpc_throttle.control.base.ControllerRunner` in a loop; ``step`` is the
    reference implementation against which the explicit, JAX and C forms are tested.

    A step given the target α_ref solves the QP of ``settings.with_target()`` (the no-overshoot
    hull at every step, the kink offsets, the velocity weight q_θ·dt²); a step without one the QP
    of ``settings`` (what a loop that passes no target has always had).  ``with_target=False``:
    the QP of ``settings`` for both.  The two QPs share the observer and the compensation.
    """

    settings: MPCSettings = field(default_factory=MPCSettings)
    name: str = "MPC"
    with_target: bool = True

    def _target_settings(self) -> MPCSettings | None:
        ts = self.settings.with_target() if self.with_target else self.settings
        return None if ts == self.settings else ts

    def init(self, params: ThrottleParams, y0: float, r0: float) -> MPCState:
        form = build_qp(params, self.settings)
        obs = build_observer(params, self.settings)
        xhat = (float(y0), 0.0, 0.0)
        ts = self._target_settings()
        t_form = None if ts is None else build_qp(params, ts)
        return MPCState(params, form, obs, xhat, 0.0, float(r0), 0.0, 0, 0, OSQPSolver(form, self.settings),
                        preview_map(form.preview, self.settings, PY), ts, t_form,
                        None if ts is None else OSQPSolver(t_form, ts),
                        None if ts is None else preview_map(t_form.preview, ts, PY))

    def step(self, state: MPCState, r: float, y: float, target: float | None = None) -> tuple[MPCState, float]:
        """One period: r the shaped reference, y the measured angle [rad]; ``target`` the α_ref the
        setpoint limit heads to (the preview: a ramp at ``settings.preview_rate`` toward it, then
        held); None: r held over the horizon."""
        check_inputs(r, y, target)
        p_th = state.params
        xhat = observe(state.observer, state.xhat, state.v_prev, float(y))
        if target is not None and state.t_settings is not None:
            s, form, solver, pm = state.t_settings, state.t_form, state.t_solver, state.t_preview
        else:
            s, form, solver, pm = self.settings, state.form, state.solver, state.preview
        kappa: tuple[float, ...] = ()
        if s.kink_offsets:
            kappa = kink_offsets(p_th, s, form, xhat, float(clip_reference(p_th, s, float(r))), state.plan)
        p, u_c, _ = step_parameter(p_th, s, pm, xhat, state.v_prev, float(r),
                                   None if target is None else float(target), PY, kappa=kappa)
        z, ok = solver.solve(np.array(p))
        if ok:
            u = min(max(float(z[0]) + p[P_C], -U_MAX), U_MAX)
        else:
            u = float(fallback_input(form, p))
        n_b = len(s.blocks)
        return state._replace(
            xhat=xhat, v_prev=u - u_c, r_prev=float(r), u_prev=u, n_fallback=state.n_fallback + (not ok),
            n_steps=state.n_steps + 1, plan=tuple(float(v) for v in z[:n_b]) if ok else None,
        ), u

    def set_params(self, state: MPCState, params: ThrottleParams) -> MPCState:
        """New parameters: compensation at once, QP matrices updated in place (no re-setup).

        Bumpless: the disturbance estimate d̂ and the last input beyond the compensation are rebased
        by the change of the compensation at the last (r, θ̂) (:func:`rebase_disturbance`), so the
        net torque the law commands, and with it u, does not jump.
        """
        form = build_qp(params, self.settings)
        obs = build_observer(params, self.settings)
        state.solver.update_form(form)
        xhat, v_prev = rebase_disturbance(state.params, params, self.settings, state.xhat, state.v_prev,
                                          state.r_prev)
        extra = {}
        if state.t_settings is not None:
            t_form = build_qp(params, state.t_settings)
            state.t_solver.update_form(t_form)
            extra = dict(t_form=t_form, t_preview=preview_map(t_form.preview, state.t_settings, PY))
        return state._replace(params=params, form=form, observer=obs,
                              preview=preview_map(form.preview, self.settings, PY), xhat=xhat, v_prev=v_prev,
                              **extra)
