"""Tune a controller family over a fleet by gradient (optax), and validate it on the exact plant.

:func:`build_batch` makes the tuning problem (the fleet members, the busiest window of each cycle,
the step moves); :func:`tune` runs optax's Adam on the cost of :mod:`.cost` with ``jax.grad``
through the smooth closed loop and keeps the best iterate; :func:`validate` runs the hand rule
and the tuned settings on the exact plant with the sensor chain (the kernel,
:func:`benchmarks.loop.closed_loop.run_loops`) and reports plain and settled RMS per member.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S, shape_reference
from mpc_throttle.model.params import ThrottleParams

from .cost import NORMED, CostSettings, TuneBatch, fleet_cost, hand_norms, member_terms
from .smooth_loop import SmoothLoop, pad_windows

__all__ = ["cycle_windows", "build_batch", "TuneResult", "tune", "loss_and_grad", "loss_value", "tune_nelder_mead",
           "validate", "ExactRunner", "Minibatch", "STEP_MOVES", "unit_norms"]

#: step moves of the cost (start, end) [°]: across limp-home, small, medium, large (step suite)
STEP_MOVES: tuple[tuple[float, float], ...] = ((5.0, 15.0), (9.0, 11.0), (20.0, 21.0), (30.0, 60.0), (10.0, 80.0))
STEP_PRE_S = 0.05  #: rest before a move [s]
STEP_AFTER_S = 0.45  #: time after it [s]


def cycle_windows(cycles: list[str], seconds: float | None, dt: float,
                  ref_rate_deg_s: float = DEFAULT_REF_RATE_DEG_S) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(shaped r, raw α_ref, lengths): the busiest ``seconds`` of each cycle (whole cycle: None),
    as (W, n) arrays padded by holding the last sample."""
    from benchmarks.vehicle.reference import reference_trace

    rs, as_ = [], []
    for name in cycles:
        a = np.asarray(reference_trace(name, rate_hz=1.0 / dt).alpha_ref, dtype=float)
        r = shape_reference(a, ref_rate_deg_s, dt)
        sl = _busiest(r, seconds, dt) if seconds is not None else slice(0, len(r))
        rs.append(r[sl])
        as_.append(a[sl])
    n = max(len(r) for r in rs)
    R = np.stack([np.r_[r, np.full(n - len(r), r[-1])] for r in rs])
    A = np.stack([np.r_[a, np.full(n - len(a), a[-1])] for a in as_])
    return R, A, [len(r) for r in rs]


def _busiest(r: np.ndarray, seconds: float, dt: float) -> slice:
    """:func:`benchmarks.loop.metrics.busiest_window` (the stretch of ``seconds`` in which the
    reference moves most, Σ|Δr|, first of the ties) by a running sum: O(n), where the convolution
    is O(n·window) (a 300 s window of a 30 min cycle at 500 Hz: 10¹¹ operations)."""
    win = min(max(int(round(seconds / dt)), 1), len(r))
    if len(r) <= win:
        return slice(0, win)
    c = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(r, prepend=r[0])))])
    k = int(np.argmax(c[win:] - c[:-win]))
    return slice(k, k + win)


def _step_data(s: SmoothLoop, moves: tuple[tuple[float, float], ...], after_s: float) -> dict[str, np.ndarray]:
    n_pre = int(round(STEP_PRE_S / s.dt))
    n = n_pre + int(round(after_s / s.dt))
    k = np.arange(n)
    r = np.stack([np.where(k < n_pre, a, b) for a, b in moves]) * math.pi / 180.0
    rp, mask = pad_windows(r, s.chunk)
    kk = np.arange(rp.shape[1])
    after = (kk >= n_pre)[None] * mask
    return {"step_r": rp, "step_mask": after, "step_t": np.maximum(kk - n_pre + 1, 0)[None] * s.dt * after,
            "step_end": np.array([b for _, b in moves]) * math.pi / 180.0,
            "step_dir": np.sign([b - a for a, b in moves]).astype(float),
            "step_theta0": np.array([a for a, _ in moves]) * math.pi / 180.0}


def build_batch(members: list[ThrottleParams], calibration: ThrottleParams | None, r: np.ndarray, target: np.ndarray,
                lengths: list[int], s: SmoothLoop, step_moves: tuple[tuple[float, float], ...] = STEP_MOVES,
                step_after_s: float = STEP_AFTER_S) -> TuneBatch:
    """The tuning problem: members (true throttles), the calibration the law is built from
    (None: each member's own parameters), windows (W, n) and their real lengths, the step moves
    ((start, end) [°], each held ``step_after_s`` after a rest of STEP_PRE_S)."""
    M = len(members)
    if M == 0:
        raise ValueError("the tuning fleet is empty")
    from benchmarks.loop.metrics import settled_mask

    rp, mask = pad_windows(r, s.chunk)
    tp, _ = pad_windows(target, s.chunk)
    for i, n in enumerate(lengths):
        mask[i, n:] = 0.0
    settled = mask * np.stack([settled_mask(w, s.dt) for w in rp])
    pc = ThrottleParams.stack(members if calibration is None else [calibration] * M)
    pp = ThrottleParams.stack(members)
    cast = jax.tree.map(lambda a: jnp.asarray(a, dtype=float), (pc, pp))
    if not step_moves:
        raise ValueError("give at least one step move (start, end) [°]")
    st = _step_data(s, tuple(step_moves), float(step_after_s))
    return TuneBatch(cast[0], cast[1], jnp.asarray(rp), jnp.asarray(tp), jnp.asarray(mask), jnp.asarray(settled),
                     **{k: jnp.asarray(v) for k, v in st.items()})


class Minibatch:
    """Stochastic minibatches of a tuning problem: each draw takes ``members`` throttles of the
    fleet (without replacement) and, from every cycle window, a random stretch of ``seconds``.
    A stretch starts with the plate at rest on the reference (the loop's own start, a warm start
    by the reference), and its first ``burn_in_s`` are left out of the cost (the start transient
    of a plate put at rest on a moving reference is the start's, not the law's).  Shapes are the
    same at every draw: one compile serves the whole run."""

    def __init__(self, full: TuneBatch, lengths: list[int], s: SmoothLoop, members: int, seconds: float,
                 seed: int = 0, burn_in_s: float = 0.2):
        M = int(np.shape(jax.tree.leaves(full.p_plant)[0])[0])
        n_sub = -(-int(round(seconds / s.dt)) // s.chunk) * s.chunk
        n_min = min(lengths)
        if not (1 <= members <= M):
            raise ValueError(f"a minibatch takes 1…{M} members of the fleet, got {members!r}")
        if n_sub > n_min:
            raise ValueError(f"a minibatch stretch of {seconds:g} s is longer than the shortest window "
                             f"({n_min * s.dt:g} s)")
        if not 0 <= burn_in_s < 0.5 * n_sub * s.dt:
            raise ValueError(f"burn_in_s must be in [0, half the stretch), got {burn_in_s!r}")
        self.full, self.lengths, self.members, self.n_sub = full, list(lengths), int(members), n_sub
        self.rng = np.random.default_rng(seed)
        self.burn = int(round(burn_in_s / s.dt))
        self._np = {k: np.asarray(getattr(full, k)) for k in ("r", "target", "mask", "settled")}

    def draw(self) -> TuneBatch:
        M = int(np.shape(jax.tree.leaves(self.full.p_plant)[0])[0])
        idx = np.sort(self.rng.choice(M, self.members, replace=False))
        starts = [int(self.rng.integers(0, n - self.n_sub + 1)) for n in self.lengths]
        cut = {k: np.stack([a[w, k0:k0 + self.n_sub] for w, k0 in enumerate(starts)]) for k, a in self._np.items()}
        cut["mask"][:, :self.burn] = 0.0
        cut["settled"] = cut["settled"] * cut["mask"]
        sub = jax.tree.map(lambda a: a[jnp.asarray(idx)], (self.full.p_ctrl, self.full.p_plant))
        return self.full._replace(p_ctrl=sub[0], p_plant=sub[1], **{k: jnp.asarray(v) for k, v in cut.items()})


@dataclass
class TuneResult:
    """z: the best iterate; history: the cost at each iterate (z₀ first); wall_s: per iterate
    (elapsed since the start, compile included); terms_hand/terms_tuned: per-member raw terms."""

    z: np.ndarray
    history: list[float]
    wall_s: list[float]
    terms_hand: dict[str, np.ndarray]
    terms_tuned: dict[str, np.ndarray]
    norms: dict[str, float]
    settings: dict[str, Any] = field(default_factory=dict)
    #: (wall time [s], best z so far) after each evaluation
    path: list[tuple[float, np.ndarray]] = field(default_factory=list)


def tune(space: Any, batch: TuneBatch | Minibatch, s: SmoothLoop = SmoothLoop(),
         cs: CostSettings = CostSettings(), iters: int = 30, lr: float = 0.05, z0: np.ndarray | None = None,
         progress: Callable[[int, float], None] | None = None, budget_s: float | None = None,
         norm_draws: int = 4) -> TuneResult:
    """Adam (optax) on the fleet cost, gradient by ``jax.grad`` through the smooth loop; stops
    after ``iters`` steps or when ``budget_s`` of wall time (compile included) is spent.

    On a whole :class:`TuneBatch` the result is the best iterate.  On a :class:`Minibatch` every
    step draws a new minibatch (stochastic gradient); the norms are the hand rule's means over
    ``norm_draws`` draws, the history holds each step's minibatch cost (noisy), and the result is
    the average of the iterates over the last half of the run (Polyak–Ruppert averaging: the
    noise of the last iterate averages out, the mean converges at the optimal rate)."""
    import optax

    if not (isinstance(iters, int) and iters >= 0):
        raise ValueError(f"iters must be a non-negative integer, got {iters!r}")
    stochastic = isinstance(batch, Minibatch)
    draw = batch.draw if stochastic else (lambda: batch)
    n_moves = int((batch.full if stochastic else batch).step_end.shape[0])
    vg = loss_and_grad(space, s, cs)
    z = jnp.asarray(space.zero() if z0 is None else z0, dtype=float)
    t0 = time.perf_counter()
    # the hand rule with unit norms gives the norms: one compile serves every call
    hand = [jax.tree.map(np.asarray, vg(jnp.asarray(space.zero()), draw(), unit_norms(n_moves))[0][1][1])
            for _ in range(max(1, norm_draws) if stochastic else 1)]
    terms_hand = {k: np.concatenate([h[k] for h in hand]) for k in hand[0]}
    norms = hand_norms(terms_hand)
    nj = _jnorms(norms)
    opt = optax.adam(lr)
    state = opt.init(z)
    history, wall, path, zs = [], [], [], []
    best_z, best_v, best_terms = np.asarray(z), math.inf, terms_hand
    for it in range(iters + 1):
        (v, (_, terms)), g = vg(z, draw(), nj)
        v = float(v)
        history.append(v)
        wall.append(time.perf_counter() - t0)
        zs.append(np.asarray(z))
        if progress is not None:
            progress(it, v)
        if stochastic:
            best_z, best_terms = np.mean(zs[len(zs) // 2:], axis=0), terms
        elif math.isfinite(v) and v < best_v:
            best_v, best_z, best_terms = v, np.asarray(z), terms
        path.append((wall[-1], best_z))
        if it == iters or not np.all(np.isfinite(np.asarray(g))) or (budget_s is not None and wall[-1] > budget_s):
            break
        upd, state = opt.update(g, state, z)
        z = optax.apply_updates(z, upd)
    terms_tuned = jax.tree.map(np.asarray, best_terms)
    return TuneResult(best_z, history, wall, terms_hand, terms_tuned, norms, space.settings_json(best_z), path)


def unit_norms(n_moves: int) -> dict[str, Any]:
    """Norms of 1 (the raw terms), shaped as :func:`.cost.hand_norms`'s (per move for the step
    terms), so that the call that measures the hand rule and the tuning's calls share one compile."""
    return {k: jnp.ones(n_moves) if k in ("settle", "overshoot") else jnp.asarray(np.float64(1.0)) for k in NORMED}


def _jnorms(norms: dict[str, Any]) -> dict[str, Any]:
    return {k: jnp.asarray(np.asarray(v, dtype=np.float64)) for k, v in norms.items()}


def loss_and_grad(space: Any, s: SmoothLoop = SmoothLoop(), cs: CostSettings = CostSettings()):
    """``f(z, batch, norms) -> ((cost, (J_i, terms)), dcost/dz)``, jitted: ``jax.value_and_grad``
    through the smooth closed loop (norms: the hand tuning's term means, :func:`.cost.hand_norms`)."""

    def loss(z, b, norms):
        terms = member_terms(space.law(z, s.dt), b, s, cs)
        c, j = fleet_cost(terms, norms, cs)
        return c, (j, terms)

    return jax.jit(jax.value_and_grad(loss, has_aux=True))


class ExactRunner:
    """The exact plant with the sensor chain (the kernel's :func:`~benchmarks.loop.kernel.control_period`
    and :func:`~benchmarks.loop.kernel.run_chunked`) for a family's law, with the tuned z an
    *argument* of the compiled chunk (the scan's ``consts``), not a constant folded into it: the
    hand rule and every tuned iterate run on one compile per batch shape."""

    def __init__(self, space: Any, dt: float, chunk: int = 5000):
        from benchmarks.loop.kernel import LoopSettings

        self.space, self.dt = space, float(dt)
        self.loop = LoopSettings(dt=self.dt, chunk=chunk)
        self._compiled: dict[tuple, dict] = {}
        self._init = jax.jit(jax.vmap(self._init_lane, in_axes=(None, 0, 0, 0)))

    def _init_lane(self, z, pc, pt, r0):
        from mpc_throttle.model.plant import PlantState, pack

        law = self.space.law(z, self.dt)
        x0 = PlantState(jnp.asarray(r0, dtype=float), jnp.asarray(0.0))
        return (x0, law.init(pc, r0, r0), jnp.asarray(r0, dtype=float), pack(pt))

    def __call__(self, z: Any, p_ctrl: ThrottleParams, p_true: ThrottleParams, r: np.ndarray, target: np.ndarray,
                 noise: np.ndarray) -> np.ndarray:
        """θ (lanes, n) [rad] of every lane (p_ctrl, p_true batched per lane; r, target (lanes, n);
        noise (lanes, n, 2) standard normal, common to every z)."""
        from benchmarks.loop.kernel import control_period, run_chunked

        z = jnp.asarray(np.asarray(z, dtype=float))
        carry = self._init(z, p_ctrl, p_true, jnp.asarray(r[:, 0]))
        sp, dt, loop = self.space, self.dt, self.loop

        def body(c, xs, zc):
            x, cs, y, prm = c
            rk, nz, tk = xs
            period = control_period(sp.law(zc, dt), loop)
            cs, _, x1, y1, _u, _ = period(cs, jnp.asarray(0.0), x, y, prm, rk, nz, tk)
            return (x1, cs, y1, prm), x.theta

        key = (r.shape, min(loop.chunk, r.shape[1]))
        comp = self._compiled.setdefault(key, {})
        _, theta = run_chunked(body, carry, (r, noise, target), z, chunk=min(loop.chunk, r.shape[1]),
                               compiled=comp)
        return np.asarray(theta)


def validate(settings: dict[str, Any], members: list[ThrottleParams], calibration: ThrottleParams | None,
             r: np.ndarray, target: np.ndarray, lengths: list[int], seed: int, dt: float,
             space: Any = None, runner: ExactRunner | None = None) -> dict[str, dict[str, Any]]:
    """Each named tuning (z of ``space``, or a settings dict its ``from_settings`` inverts; {}:
    the hand rule) on the exact plant with the sensor chain over every member × window: per member
    the plain and settled RMS [°] over all its windows, with the median and worst member.  The
    noise is seeded by ``seed`` and the same for every tuning (common random numbers)."""
    from benchmarks.loop.metrics import settled_mask

    from .space import space as space_of

    sp = space_of("pid") if space is None else space
    run = ExactRunner(sp, dt) if runner is None else runner
    M, W = len(members), r.shape[0]
    lanes = [(i, w) for i in range(M) for w in range(W)]
    R = np.stack([r[w] for _, w in lanes])
    A = np.stack([target[w] for _, w in lanes])
    noise = np.random.default_rng(seed).standard_normal((len(lanes), r.shape[1], 2))
    cast = lambda p: jax.tree.map(lambda a: jnp.asarray(a, dtype=float), p)  # noqa: E731
    p_true = cast(ThrottleParams.stack([members[i] for i, _ in lanes]))
    p_c = p_true if calibration is None else cast(ThrottleParams.stack([calibration] * len(lanes)))
    masks = [settled_mask(R[j, :lengths[w]], dt) for j, (_, w) in enumerate(lanes)]
    out: dict[str, dict[str, Any]] = {}
    for name, st in settings.items():
        z = st if isinstance(st, np.ndarray) else (sp.from_settings(st) if st else sp.zero())
        theta = run(z, p_c, p_true, R, A, noise)
        e2, n_all, es2, ns = np.zeros(M), np.zeros(M), np.zeros(M), np.zeros(M)
        for j, (i, w) in enumerate(lanes):
            n = lengths[w]
            e = np.degrees(theta[j, :n] - R[j, :n])
            e2[i] += np.sum(e ** 2)
            n_all[i] += n
            es2[i] += np.sum(e[masks[j]] ** 2)
            ns[i] += np.count_nonzero(masks[j])
        rms = np.sqrt(e2 / n_all)
        rms_s = np.sqrt(es2 / np.maximum(ns, 1))
        out[name] = {"rms_deg": rms, "rms_settled_deg": rms_s,
                     "median_rms_deg": float(np.median(rms)), "worst_rms_deg": float(np.max(rms)),
                     "median_settled_deg": float(np.median(rms_s)), "worst_settled_deg": float(np.max(rms_s))}
    return out


class _Budget(Exception):
    """The derivative-free baseline's wall-time budget is spent."""


def loss_value(space: Any, s: SmoothLoop = SmoothLoop(), cs: CostSettings = CostSettings()):
    """``f(z, batch, norms) -> cost``, jitted, without the gradient (what a derivative-free method pays)."""

    def loss(z, b, norms):
        return fleet_cost(member_terms(space.law(z, s.dt), b, s, cs), norms, cs)[0]

    return jax.jit(loss)


def tune_nelder_mead(space: Any, batch: TuneBatch | Minibatch, s: SmoothLoop = SmoothLoop(),
                     cs: CostSettings = CostSettings(), budget_s: float = 60.0, max_evals: int = 10_000,
                     norms: dict[str, float] | None = None) -> TuneResult:
    """The derivative-free baseline: scipy's Nelder–Mead on the same cost from the same start
    (z = 0, initial simplex steps 0.1 in z: a 10 % change of each gain), stopped when ``budget_s``
    of wall time (compile included, as for :func:`tune`) or ``max_evals`` is spent.  ``history``
    holds the best cost so far after each evaluation."""
    from scipy.optimize import minimize

    if isinstance(batch, Minibatch):  # a derivative-free search needs one deterministic function: one draw
        batch = batch.draw()
    f = loss_value(space, s, cs)
    t0 = time.perf_counter()
    if norms is None:
        terms_hand = jax.tree.map(np.asarray, jax.jit(lambda z, b: member_terms(space.law(z, s.dt), b, s, cs))(
            jnp.asarray(space.zero()), batch))
        norms = hand_norms(terms_hand)
    else:
        terms_hand = {}
    nj = _jnorms(norms)
    history, wall, path = [], [], []
    best = [math.inf, space.zero()]

    def obj(z):
        if wall and (wall[-1] > budget_s or len(history) >= max_evals):
            raise _Budget
        v = float(f(jnp.asarray(z, dtype=float), batch, nj))
        if math.isfinite(v) and v < best[0]:
            best[0], best[1] = v, np.array(z, dtype=float)
        history.append(best[0])
        wall.append(time.perf_counter() - t0)
        path.append((wall[-1], best[1]))
        return v if math.isfinite(v) else 1e30

    z0 = space.zero()
    simplex = np.vstack([z0] + [z0 + 0.1 * np.eye(space.size)[i] for i in range(space.size)])
    try:
        minimize(obj, z0, method="Nelder-Mead", options={"initial_simplex": simplex, "maxfev": max_evals,
                                                         "xatol": 1e-4, "fatol": 1e-6})
    except _Budget:
        pass
    return TuneResult(best[1], history, wall, terms_hand, {}, norms, space.settings_json(best[1]), path)
