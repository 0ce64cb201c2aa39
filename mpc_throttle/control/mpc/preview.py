"""Preview of the shaped reference over the horizon: the QP's preview forces π.

The throttle task limits its setpoint (:mod:`mpc_throttle.control.setpoint`):
r_{t+1} = r_t + clip(α − r_t, ±ρ·dt).  With the target α_ref held, the reference over the next
periods is known exactly, not guessed: a ramp at the limit toward α, reaching and holding it,

    R_k = r_{t+k} − r_t = clip(δ, −ρ·dt·k, ρ·dt·k),     δ = α − r_t,   k = 1 … N+1.

In the QP (:func:`.qp.build_qp`) the tracked state of step k becomes (r_t + R_k, (R_{k+1} − R_k)/dt),
which adds a term linear in R to the cost: q += Π·R with Π = ``form.preview`` (M × (N+1)).  The
parameter of the QP is the M-vector π = Π·R itself, the *preview forces* (one per move block):
the QP is affine in π for *any* preview, so the parametrisation is exact, and the same for every
back-end (online OSQP, explicit law, JAX, generated C, cvxpy).  Only the map δ ↦ π is nonlinear,
and it is evaluated outside the QP, like the compensation.

Evaluated without the N-term sum: with a = |δ|/(ρ·dt) and j = min(⌊a⌋, N+1), R_k = sgn(δ)·ρ·dt·k
for k ≤ j and R_k = δ for k > j, so

    π = sgn(δ)·ρ·dt·C_ramp[j] + δ·C_hold[j],   C_ramp[j] = Σ_{k≤j} k·Π_k,   C_hold[j] = Σ_{k>j} Π_k

(2·M products per period; :func:`preview_forces_dense` is the direct sum, for CasADi and tests).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from ...model.params import ThrottleParams
from ..compensation import PY
from .qp import MPCSettings, clip_reference, qp_parameter

__all__ = ["PreviewMap", "preview_map", "preview_reference", "preview_forces", "preview_forces_dense",
           "preview_forces_of", "step_parameter"]


class PreviewMap(NamedTuple):
    """What the parameter map needs to turn the distance to the target into the preview forces."""

    step: float  #: ρ·dt, the setpoint limit per period [rad]
    ramp: Any  #: (N+2, M) C_ramp [1/rad·rad]: rows j = 0…N+1
    hold: Any  #: (N+2, M) C_hold
    matrix: Any  #: (M, N+1) Π (form.preview)


def preview_map(matrix: Any, settings: MPCSettings, xp: Any = np) -> PreviewMap:
    """The tables of :func:`preview_forces` for the preview map Π = ``form.preview`` of a QP
    (``xp``: ``np``, ``jnp`` or :data:`PY`)."""
    Pi = np.asarray(matrix, dtype=float)
    m, n1 = Pi.shape
    k = np.arange(1, n1 + 1, dtype=float)
    ramp = np.zeros((n1 + 1, m))
    hold = np.zeros((n1 + 1, m))
    for j in range(n1 + 1):
        ramp[j] = Pi[:, :j] @ k[:j]
        hold[j] = Pi[:, j:].sum(axis=1)
    step = float(settings.preview_rate * settings.dt)
    if xp is PY:
        return PreviewMap(step, tuple(tuple(float(v) for v in row) for row in ramp),
                          tuple(tuple(float(v) for v in row) for row in hold), Pi)
    return PreviewMap(step, xp.asarray(ramp), xp.asarray(hold), xp.asarray(Pi))


def preview_reference(step: float, delta: Any, n: int) -> np.ndarray:
    """R_k = clip(δ, ±step·k), k = 1…n [rad]: the shaped reference ahead, relative to r_t."""
    k = np.arange(1, n + 1, dtype=float)
    return np.clip(np.asarray(delta, dtype=float), -step * k, step * k)


def preview_forces(pm: PreviewMap, delta: Any, xp: Any = PY) -> tuple[Any, ...]:
    """π(δ) for the distance δ = α − r [rad] to the target (floats with :data:`PY`, else arrays)."""
    if not hasattr(xp, "floor") and xp is not PY:  # a symbolic namespace (CasADi): the direct sum
        return preview_forces_dense(pm.matrix, pm.step, delta, xp)
    n1 = len(pm.ramp) - 1
    if xp is PY:
        a = abs(delta) / pm.step
        j = n1 if a >= n1 else int(math.floor(a))
        sr = pm.step if delta > 0.0 else (-pm.step if delta < 0.0 else 0.0)
        return tuple(sr * c1 + delta * c2 for c1, c2 in zip(pm.ramp[j], pm.hold[j]))  # noqa: B905
    a = xp.abs(delta) / pm.step
    j = xp.minimum(xp.floor(a), float(n1)).astype(int)
    pi = xp.sign(delta) * pm.step * pm.ramp[j] + delta * pm.hold[j]
    return tuple(pi[i] for i in range(pi.shape[-1]))


def preview_forces_dense(matrix: Any, step: float, delta: Any, xp: Any) -> tuple[Any, ...]:
    """π = Π·R(δ) summed term by term (any array namespace with ``clip``: CasADi, NumPy)."""
    m, n1 = len(matrix), len(matrix[0])
    R = [xp.clip(delta, -step * (k + 1), step * (k + 1)) for k in range(n1)]
    return tuple(sum(matrix[i][k] * R[k] for k in range(n1)) for i in range(m))


def preview_forces_of(matrix: Any, R: Any, xp: Any = PY) -> tuple[Any, ...]:
    """π = Π·R for any preview R = (R_1 … R_{N+1}) [rad] (a sequence; floats with :data:`PY`)."""
    if xp is PY:
        return tuple(sum(row[k] * R[k] for k in range(len(R))) for row in matrix)
    pi = matrix @ xp.stack(list(R))
    return tuple(pi[i] for i in range(pi.shape[0]))


def step_parameter(params: ThrottleParams, settings: MPCSettings, pm: PreviewMap | None, xhat: Any, v_prev: Any,
                   r: Any, target: Any = None, xp: Any = PY, ahead: Any = None,
                   kappa: tuple[Any, ...] = ()) -> tuple[tuple[Any, ...], Any, Any]:
    """(p, u_c, r_c) of one period: the QP parameter for the estimate x̂, the shaped reference r and
    the target α_ref it heads to (None: r itself, no ramp ahead), both clipped to the soft limits.
    ``ahead``: the shaped reference predicted for the next N+1 periods, r̂_{t+1} … r̂_{t+N+1} [rad]
    (the α_ref trend, :func:`mpc_throttle.control.setpoint.trend_preview`), previewed as
    π = Π·(r̂ − r) (the QP is affine in π for any preview); None (default): the held target's ramp.

    The one parameter map of every form (online, explicit, JAX; CasADi traces it for the C).
    ``kappa``: the kink offsets (:func:`.qp.kink_offsets`; empty: κ = 0).
    """
    r_c = clip_reference(params, settings, r, xp)
    pi: tuple[Any, ...] = ()
    delta: Any = 0.0 * r_c
    if settings.preview:
        t_c = r_c if target is None else clip_reference(params, settings, target, xp)
        if pm is None:
            raise ValueError("settings.preview needs the PreviewMap of the QP (preview_map(form, settings))")
        delta = t_c - r_c
        if ahead is None:
            pi = preview_forces(pm, delta, xp)
        else:
            pi = preview_forces_of(pm.matrix, [clip_reference(params, settings, a, xp) - r_c for a in ahead], xp)
    p, u_c = qp_parameter(params, settings, xhat, v_prev, r_c, xp, pi, delta, kappa)
    return p, u_c, r_c
