"""The throttle MPC in JAX: the explicit law (same QP as OSQP) as a jit/scan/vmap-able controller.

The benchmark closed loop runs whole drive cycles under ``jax.lax.scan``, where OSQP cannot be
called.  The explicit law of :mod:`.mpqp` *is* the solution of the same QP (exact inside every
critical region, so it agrees with OSQP to the solvers' tolerances: tests/test_mpc_jax.py checks
1e-5 in u on random states), and point location is a few array operations:

    ξ = clip((p − p̄)/Δp, −1, 1)
    k = hint            if  max(A[hint] ξ − b[hint]) ≤ tol      (the last region: almost always)
        argmin_i max(A[i] ξ − b[i])   otherwise                   (all regions; first inside)
    u = clip(g[k]·ξ + g0[k] + c, −100, 100)

The search runs only when the hint fails: unvmapped behind a ``lax.cond``; under ``vmap`` a
batching rule gathers the lanes whose hint failed and searches only those, a group at a time
(a ``lax.cond`` per lane would become a select there, and every lane would pay the whole search).
The table, the observer gain and the parameters live in the state, so
:meth:`ExplicitMPCJax.set_params` can take new parameters (and, outside ``jit``, a rebuilt table
when the linear part drifted).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from ..._jax import jax, jnp
from ...model.params import ThrottleParams
from ..base import U_MAX
from .mpqp import REGION_TOL, ExplicitLaw, ExplicitSettings, build_explicit, cached_explicit, linear_signature
from .observer import build_observer, observe, rebase_disturbance
from .preview import PreviewMap, preview_map, step_parameter
from .qp import P_C

__all__ = ["ExplicitMPCJax", "JaxTable", "JaxMPCState", "evaluate_jax", "jax_table"]

_TOL = REGION_TOL


class JaxTable(NamedTuple):
    """The explicit law as JAX arrays (a pytree)."""

    A: jax.Array
    b: jax.Array
    g: jax.Array
    g0: jax.Array
    centre: jax.Array
    half: jax.Array
    ratios: jax.Array  # (K/J, K_fv/J, travel) the table was built for
    neighbours: jax.Array  # (R, C) int32: each region, the regions across its facets, padded
    A_pad: jax.Array  # (n_chunks·C, m, NP): the regions in order, padded with empty regions
    b_pad: jax.Array  # (n_chunks·C, m)
    pv_ramp: jax.Array  # (N+2, M) the preview tables of the table's QP (:mod:`.preview`)
    pv_hold: jax.Array
    pv_matrix: jax.Array  # (M, N+1)


def jax_table(law: ExplicitLaw, settings: ExplicitSettings | None = None) -> JaxTable:
    arrays = (law.A, law.b, law.g, law.g0, law.centre, law.half, law.ratios)
    R, m, n = law.A.shape
    size = max(32, law.neighbours.shape[1])  # one chunk of the search: neighbours or 32 regions
    n_chunks = -(-R // size)
    A_pad = np.zeros((n_chunks * size, m, n))
    b_pad = -np.ones((n_chunks * size, m))  # padding regions are empty: 0 ≤ −1 never holds
    A_pad[:R], b_pad[:R] = law.A, law.b
    nb = np.concatenate([law.neighbours, np.repeat(law.neighbours[:, :1], size - law.neighbours.shape[1], 1)], 1)
    pm = preview_map(law.preview, (ExplicitSettings() if settings is None else settings).mpc, jnp)
    return JaxTable(*(jnp.asarray(a, dtype=float) for a in arrays), jnp.asarray(nb, dtype=jnp.int32),
                    jnp.asarray(A_pad), jnp.asarray(b_pad), pm.ramp, pm.hold, pm.matrix)


def _full_search(table: JaxTable, xi: jax.Array, dtype) -> jax.Array:
    viol = jnp.max(jnp.einsum("rmn,n->rm", table.A, xi) - table.b, axis=1)
    inside = viol <= _TOL
    return jnp.where(jnp.any(inside), jnp.argmax(inside), jnp.argmin(viol)).astype(dtype)


def _in_region(table: JaxTable, xi: jax.Array, k: jax.Array) -> jax.Array:
    """ξ lies in region k (all its facets, to the table's tolerance)."""
    return jnp.max(table.A[k] @ xi - table.b[k]) <= _TOL


def _walk(table: JaxTable, xi: jax.Array, hint: jax.Array, in_hint: jax.Array) -> jax.Array:
    """One lane's search from its hint: the hint's neighbours, then the regions in order a chunk at a
    time until one holds ξ, else the least violated one checked."""
    size = table.neighbours.shape[1]
    n_chunks = table.A_pad.shape[0] // size
    offsets = jnp.arange(size, dtype=hint.dtype)

    def cond(s):
        i, found, _k, _bv, _bk = s
        return jnp.logical_not(found) & (i < n_chunks)

    def body(s):
        i, _found, k, bv, bk = s
        idx = jnp.where(i < 0, table.neighbours[hint], (i * size).astype(hint.dtype) + offsets)
        v = jnp.max(jnp.einsum("rmn,n->rm", table.A_pad[idx], xi) - table.b_pad[idx], axis=1)
        inside = v <= _TOL
        j = jnp.argmin(v)
        better = v[j] < bv
        hit = jnp.any(inside)
        return (i + 1, hit, jnp.where(hit, idx[jnp.argmax(inside)], k),
                jnp.where(better, v[j], bv), jnp.where(better, idx[j], bk))

    init = (jnp.asarray(-1), in_hint, hint, jnp.asarray(jnp.inf), hint)
    _, found, k, _, best = jax.lax.while_loop(cond, body, init)
    return jnp.where(found, k, best)


#: lanes whose last region no longer holds ξ, searched together in one pass of the batched search
#: (:func:`_locate_vmap`); more in one period take further passes.  In the benchmark's split MPC
#: run (hundreds of lanes) about 0.4 % of the lanes leave their region in a period, about one lane
#: per period, so a period takes one pass or none
SEARCH_GROUP = 8


def _group_search(table: JaxTable, xi: jax.Array, hint: jax.Array) -> jax.Array:
    """:func:`_walk`'s region for a group of lanes at once, ``xi`` (G, NP), ``hint`` (G,): the
    hints' neighbours for every lane, and only if one of them holds none, all regions (in order:
    the first that holds ξ, else the least violated, a neighbour first on a tie), as :func:`_walk`."""
    nb = table.neighbours[hint]  # (G, C): the padded columns repeat the first neighbour
    v = jnp.max(jnp.einsum("gcmn,gn->gcm", table.A_pad[nb], xi) - table.b_pad[nb], axis=2)  # (G, C)
    inside = v <= _TOL
    hit = jnp.any(inside, axis=1)
    rows = jnp.arange(nb.shape[0])
    k_nb = nb[rows, jnp.argmax(inside, axis=1)]
    j = jnp.argmin(v, axis=1)
    v_best, k_best = v[rows, j], nb[rows, j]

    def everywhere(_):
        R, m, n = table.A.shape
        V = jnp.max((table.A.reshape(R * m, n) @ xi.T).reshape(R, m, -1) - table.b[:, :, None], axis=1)  # (R, G)
        ins = V <= _TOL
        jb = jnp.argmin(V, axis=0)
        least = jnp.where(V[jb, rows] < v_best, jb.astype(hint.dtype), k_best)
        return jnp.where(jnp.any(ins, axis=0), jnp.argmax(ins, axis=0).astype(hint.dtype), least)

    k_all = jax.lax.cond(jnp.all(hit), lambda _: k_nb, everywhere, None)
    return jnp.where(hit, k_nb, k_all)


class _Search(NamedTuple):
    """The part of the table the search reads (the arrays of :class:`JaxTable` of the same names)."""

    A: jax.Array
    b: jax.Array
    neighbours: jax.Array
    A_pad: jax.Array
    b_pad: jax.Array


@jax.custom_batching.custom_vmap
def _locate_lanes(table: _Search, xi: jax.Array, hint: jax.Array) -> jax.Array:
    """The region holding ξ, from the hint: one lane (the search behind a ``lax.cond``, run only
    when the hint fails).  Under ``vmap`` (:func:`_locate_vmap`) only the lanes whose hint fails
    are searched."""
    in_hint = _in_region(table, xi, hint)
    return jax.lax.cond(in_hint, lambda _: hint, lambda _: _walk(table, xi, hint, in_hint), None)


@_locate_lanes.def_vmap
def _locate_vmap(axis_size: int, in_batched: Any, table: _Search, xi: jax.Array, hint: jax.Array):
    """The batching rule of :func:`_locate_lanes`: every lane checks its hint (cheap); the lanes it
    fails are gathered, :data:`SEARCH_GROUP` at a time, and only those are searched, so a period
    costs a search only for the lanes that left their region, and none when no lane did.  (Under
    ``vmap`` a ``lax.cond`` per lane would become a select, and every lane would pay the whole
    search.)  A table shared by the lanes is searched for the group at once
    (:func:`_group_search`); arrays of it that come per lane (a table per lane, or its smaller
    arrays batched by the caller) are gathered for the group's lanes only, each lane walking its own."""
    t_b, xi_b, h_b = in_batched
    xi = xi if xi_b else jnp.broadcast_to(xi, (axis_size, *xi.shape))
    hint = hint if h_b else jnp.broadcast_to(hint, (axis_size,))
    flags = jax.tree.leaves(t_b)
    axes = jax.tree.unflatten(jax.tree.structure(table), [0 if f else None for f in flags])
    todo = jnp.logical_not(jax.vmap(_in_region, in_axes=(axes, 0, 0))(table, xi, hint))
    g = min(SEARCH_GROUP, axis_size)
    if any(flags):
        def search(idx):
            own = jax.tree.unflatten(jax.tree.structure(table),
                                     [a[idx] if f else a for a, f in zip(jax.tree.leaves(table), flags)])
            walk = jax.vmap(lambda t, x, h: _walk(t, x, h, jnp.asarray(False)), in_axes=(axes, 0, 0))
            return walk(own, xi[idx], hint[idx])
    else:
        def search(idx):
            return _group_search(table, xi[idx], hint[idx])

    def cond(s):
        return jnp.any(s[1])

    def body(s):
        k, todo = s
        (idx,) = jnp.nonzero(todo, size=g, fill_value=axis_size)  # the first g lanes to search
        found = search(jnp.where(idx < axis_size, idx, 0))
        return k.at[idx].set(found, mode="drop"), todo.at[idx].set(False, mode="drop")

    k, _ = jax.lax.while_loop(cond, body, (hint, todo))
    return k, True


def evaluate_jax(table: JaxTable, p: jax.Array, hint: jax.Array, search_always: bool = False,
                 batched: bool = True):
    """(w₀*, region) for the QP parameter p; the JAX twin of :func:`.explicit.evaluate`.

    The hint is checked first (44 facets).  Only if it does not hold ξ is the table searched: the
    hint's neighbours, then the regions in order, until one holds ξ (else the least violated).
    Under ``vmap`` (``batched``, the default) only the lanes whose hint failed are searched, a
    group at a time (:func:`_locate_vmap`), so a batch pays for a search only for the lanes that
    left their region; unvmapped, the search sits behind a ``lax.cond`` on the hint.  With
    ``batched=False`` the search is the per-lane form (a ``while_loop`` behind a ``lax.cond``:
    under ``vmap`` every lane runs it), kept as a reference.  ``search_always`` checks every region
    at once (a reference for the tests).
    """
    xi = jnp.clip((p - table.centre) / table.half, -1.0, 1.0)
    if search_always:
        k = _full_search(table, xi, hint.dtype)
    elif batched:
        k = _locate_lanes(_Search(table.A, table.b, table.neighbours, table.A_pad, table.b_pad), xi, hint)
    else:
        in_hint = _in_region(table, xi, hint)
        k = jax.lax.cond(in_hint, lambda _: hint, lambda _: _walk(table, xi, hint, in_hint), None)
    return table.g[k] @ xi + table.g0[k], k


class JaxMPCState(NamedTuple):
    params: ThrottleParams
    table: JaxTable
    obs_phi: jax.Array
    obs_gamma: jax.Array
    obs_L: jax.Array
    xhat: jax.Array  # (θ̂, ω̂, d̂)
    v_prev: jax.Array
    r_prev: jax.Array  # last reference [rad] (set_params rebases the compensation there)
    region: jax.Array


class _Obs(NamedTuple):
    phi: Any
    gamma: Any
    L: Any


@dataclass(frozen=True, eq=False)
class ExplicitMPCJax:
    """The explicit MPC as a pure JAX law (base.py interface); build with :meth:`from_params`.

    ``eq=False`` keeps the law hashable by identity, so it can be a static argument of ``jit``.
    """

    law: ExplicitLaw
    settings: ExplicitSettings = field(default_factory=ExplicitSettings)
    name: str = "eMPC-jax"
    batched: bool = True  #: point location form: True for vmapped lanes, False for one lane (evaluate_jax)

    @classmethod
    def from_params(cls, params: ThrottleParams, settings: ExplicitSettings | None = None,
                    batched: bool = True):
        """The law for ``params`` (the table is memoised: a second call with the same values is free).

        ``batched=False`` for a single, unvmapped closed loop (see :func:`evaluate_jax`).
        """
        settings = ExplicitSettings() if settings is None else settings
        return cls(cached_explicit(params, settings), settings, batched=batched)

    def init(self, params: ThrottleParams, y0: Any, r0: Any) -> JaxMPCState:
        # The observer belongs to the linear part the table was built for (concrete numbers).
        obs = self._observer()
        return JaxMPCState(params, jax_table(self.law, self.settings), obs.phi, obs.gamma, obs.L,
                           jnp.stack([jnp.asarray(y0, dtype=float), jnp.asarray(0.0), jnp.asarray(0.0)]),
                           jnp.asarray(0.0), jnp.asarray(r0, dtype=float), jnp.asarray(0, dtype=jnp.int32))

    def _observer(self, params: ThrottleParams | None = None) -> _Obs:
        if params is None:
            ratios = self.law.ratios  # K/J, K_fv/J, travel
            params = ThrottleParams(J=1.0, K=float(ratios[0]), K_fv=float(ratios[1]), T_c=0.0,
                                    theta_lh_minus=0.1, theta_lh_plus=0.2, m_lh_minus=0.0,
                                    m_lh_plus=0.0, k_minus=0.0, k_plus=0.0, theta_min=0.0,
                                    theta_max=float(ratios[2]))
        o = build_observer(params, self.settings.mpc)
        return _Obs(jnp.asarray(o.phi), jnp.asarray(o.gamma), jnp.asarray(o.L))

    def step(self, state: JaxMPCState, r: Any, y: Any, target: Any = None, search_always: bool = False):
        """One period (r, y, target as :meth:`MPC.step <mpc_throttle.control.mpc.online.MPC.step>`)."""
        s = self.settings.mpc
        obs = _Obs(state.obs_phi, state.obs_gamma, state.obs_L)
        xhat = observe(obs, (state.xhat[0], state.xhat[1], state.xhat[2]), state.v_prev, y)
        tb = state.table
        pm = PreviewMap(float(s.preview_rate * s.dt), tb.pv_ramp, tb.pv_hold, tb.pv_matrix)
        p, u_c, _ = step_parameter(state.params, s, pm, xhat, state.v_prev, r, target, jnp)
        pv = jnp.stack([jnp.asarray(v, dtype=float) for v in p])
        w0, k = evaluate_jax(state.table, pv, state.region, search_always, self.batched)
        u = jnp.clip(w0 + p[P_C], -U_MAX, U_MAX)
        return state._replace(xhat=jnp.stack(xhat), v_prev=u - u_c, r_prev=jnp.asarray(r, dtype=float), region=k), u

    def set_params(self, state: JaxMPCState, params: ThrottleParams) -> JaxMPCState:
        """New parameters: compensation at once (traceable); outside ``jit``, a drift past the
        threshold rebuilds the table and observer (use :class:`.explicit.BackgroundRecompute` in a loop)."""
        xhat, v_prev = rebase_disturbance(state.params, params, self.settings.mpc,
                                          (state.xhat[0], state.xhat[1], state.xhat[2]), state.v_prev,
                                          state.r_prev, jnp)
        state = state._replace(params=params, xhat=jnp.stack(xhat), v_prev=jnp.asarray(v_prev))
        leaves = jax.tree_util.tree_leaves(params)
        concrete = all(isinstance(v, (float, int, np.ndarray, np.floating)) for v in leaves)
        built_for = state.table.ratios
        if concrete and not isinstance(built_for, jax.core.Tracer) and float(
                np.max(np.abs(linear_signature(params) / np.asarray(built_for) - 1.0))) > self.settings.drift_threshold:
            new = build_explicit(params, self.settings)
            obs = self._observer(params)
            state = state._replace(table=jax_table(new, self.settings), obs_phi=obs.phi, obs_gamma=obs.gamma,
                                   obs_L=obs.L, region=jnp.asarray(0, dtype=jnp.int32))
        return state
