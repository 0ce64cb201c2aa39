"""The explicit MPC law ``ExplicitMPC``: point location in the region table, and its background rebuild.

The table (:mod:`.mpqp`) is the exact solution of the QP of :mod:`.qp` over a parameter box.
Each period: observer step (:mod:`.observer`), QP parameter p, point location (the last region,
then its neighbours across its facets, then all regions in order, else the least-violated one),
u = w₀ + c.  When the identified linear part (K/J, K_fv/J) drifts past a threshold,
:class:`BackgroundRecompute` builds a new table in a worker process and swaps it in atomically
between two periods (one reference assignment).
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ...model.params import ThrottleParams
from ..base import U_MAX
from ..compensation import PY
from .mpqp import REGION_TOL, ExplicitLaw, ExplicitSettings, build_explicit, cached_explicit, linear_drift
from .observer import ObserverModel, build_observer, observe, rebase_disturbance
from .preview import PreviewMap, preview_map, step_parameter
from .qp import P_C, MPCError, check_inputs

__all__ = ["ExplicitMPC", "ExplicitState", "BackgroundRecompute", "locate", "evaluate"]


def locate(law: ExplicitLaw, xi: np.ndarray, hint: int = 0) -> int:
    """Index of a region containing ξ: the hint and its neighbours first (in the order of
    ``law.neighbours[hint]``), then all regions in order, else the least violated."""
    if np.all(law.A[hint] @ xi <= law.b[hint] + REGION_TOL):
        return hint  # the first entry of the neighbour row, checked alone: the common case
    cand = law.neighbours[hint]
    v_c = np.max(np.einsum("rmn,n->rm", law.A[cand], xi) - law.b[cand], axis=1)
    ok = np.nonzero(v_c <= REGION_TOL)[0]
    if len(ok):
        return int(cand[ok[0]])
    viol = np.max(np.einsum("rmn,n->rm", law.A, xi) - law.b, axis=1)
    inside = np.nonzero(viol <= REGION_TOL)[0]
    return int(inside[0]) if len(inside) else int(np.argmin(viol))


def evaluate(law: ExplicitLaw, p: np.ndarray, hint: int = 0) -> tuple[float, int]:
    """(w₀*, region) for the QP parameter p (clipped into the box)."""
    xi = np.clip((np.asarray(p, dtype=float) - law.centre) / law.half, -1.0, 1.0)
    k = locate(law, xi, hint)
    return float(law.g[k] @ xi + law.g0[k]), k


class ExplicitState(NamedTuple):
    """State of the explicit law (all values; the table travels with the state)."""

    params: ThrottleParams
    table: ExplicitLaw
    observer: ObserverModel
    xhat: tuple[float, float, float]
    v_prev: float
    r_prev: float  # last reference [rad] (set_params rebases the compensation there)
    region: int
    preview: PreviewMap  # the parameter map's preview tables, of the table's QP


@dataclass(frozen=True)
class ExplicitMPC:
    """The explicit law: the same QP as :class:`~mpc_throttle.control.mpc.online.MPC`, solved off-line.

    ``step`` runs on NumPy (the Pi loop's Python path; the C form is in :mod:`mpc_throttle.codegen`,
    the JAX form in :mod:`.jax_form`).  ``set_params`` takes the compensation and observer at once and
    rebuilds the table synchronously when the linear part drifted past the threshold; in a loop use
    :class:`BackgroundRecompute` to rebuild it off the loop thread instead.
    """

    settings: ExplicitSettings = field(default_factory=ExplicitSettings)
    name: str = "eMPC"

    def init(self, params: ThrottleParams, y0: float, r0: float,
             table: ExplicitLaw | None = None) -> ExplicitState:
        """The initial state; ``table`` reuses a built law (else the memoised build for these
        parameters, a few seconds the first time)."""
        if table is None:
            try:
                table = cached_explicit(params, self.settings)
            except TypeError:  # unhashable (array-valued) parameters: build without the memo
                table = build_explicit(params, self.settings)
        obs = build_observer(params, self.settings.mpc)
        return ExplicitState(params, table, obs, (float(y0), 0.0, 0.0), 0.0, float(r0), 0,
                             preview_map(table.preview, self.settings.mpc, PY))

    def step(self, state: ExplicitState, r: float, y: float,
             target: float | None = None) -> tuple[ExplicitState, float]:
        """One period (r, y, target as :meth:`MPC.step <mpc_throttle.control.mpc.online.MPC.step>`)."""
        check_inputs(r, y, target)
        s = self.settings.mpc
        xhat = observe(state.observer, state.xhat, state.v_prev, float(y))
        p, u_c, _ = step_parameter(state.params, s, state.preview, xhat, state.v_prev, float(r),
                                   None if target is None else float(target))
        w0, k = evaluate(state.table, np.array(p), state.region)
        u = min(max(w0 + p[P_C], -U_MAX), U_MAX)
        return state._replace(xhat=xhat, v_prev=u - u_c, r_prev=float(r), region=k), u

    def set_params(self, state: ExplicitState, params: ThrottleParams) -> ExplicitState:
        table = state.table
        if linear_drift(table, params) > self.settings.drift_threshold:
            table = build_explicit(params, self.settings)
        return self.swap(state, params, table)

    def swap(self, state: ExplicitState, params: ThrottleParams,
             table: ExplicitLaw | None = None) -> ExplicitState:
        """New parameters (and optionally a new table) without a bump (see ``MPC.set_params``)."""
        obs = build_observer(params, self.settings.mpc)
        table = state.table if table is None else table
        xhat, v_prev = rebase_disturbance(state.params, params, self.settings.mpc, state.xhat, state.v_prev,
                                          state.r_prev)
        return state._replace(params=params, observer=obs, table=table, xhat=xhat, v_prev=v_prev, region=0,
                              preview=preview_map(table.preview, self.settings.mpc, PY))


class BackgroundRecompute:
    """Rebuild the explicit table off the loop and swap it in atomically.

    In the loop: ``runner.state = bg.offer(runner.state, params)`` when an estimator delivers new
    parameters (cheap: compensation and observer switch at once; a rebuild starts in the
    background only if the linear part drifted past the threshold), and ``runner.state =
    bg.poll(runner.state)`` once per period (a non-blocking check; the swap replaces the table in
    one assignment between two periods, so a step never sees half a table).

    ``worker="process"`` (default) builds in a separate, spawned process: the build is seconds of
    Python and LP calls, and on a thread it would hold the GIL for up to the interpreter's switch
    interval (5 ms) at a time, longer than a 2 ms period.  ``worker="thread"`` shares the process
    (no start-up cost; fine off-line and in tests, not next to a hard real-time loop).
    """

    def __init__(self, law: ExplicitMPC, worker: str = "process"):
        if worker not in ("process", "thread"):
            raise MPCError(f"worker must be 'process' or 'thread', got {worker!r}")
        self.law = law
        self.worker = worker
        self._pool: concurrent.futures.Executor | None = None
        self._future: concurrent.futures.Future | None = None
        self.n_rebuilds = 0

    def _executor(self) -> concurrent.futures.Executor:
        if self._pool is None:
            if self.worker == "process":
                ctx = multiprocessing.get_context("spawn")  # never fork a multithreaded (JAX) process
                self._pool = concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx)
            else:
                self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1,
                                                                   thread_name_prefix="empc-rebuild")
        return self._pool

    @property
    def busy(self) -> bool:
        return self._future is not None and not self._future.done()

    def offer(self, state: ExplicitState, params: ThrottleParams) -> ExplicitState:
        state = self.law.swap(state, params)
        if linear_drift(state.table, params) > self.law.settings.drift_threshold and not self.busy:
            self._future = self._executor().submit(build_explicit, params, self.law.settings)
        return state

    def poll(self, state: ExplicitState) -> ExplicitState:
        fut = self._future
        if fut is None or not fut.done():
            return state
        self._future = None
        table = fut.result()  # a failed build raises here, in the loop's thread, with its message
        self.n_rebuilds += 1
        return state._replace(table=table, region=0, preview=preview_map(table.preview, self.law.settings.mpc, PY))

    def wait(self, timeout: float | None = None) -> None:
        """Block until a running rebuild finishes (tests and off-line use, never in the loop)."""
        if self._future is not None:
            concurrent.futures.wait([self._future], timeout)

    def close(self) -> None:
        """Stop the worker (a running build is abandoned)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
