"""The online estimator as pure JAX functions, for closed loops run under ``jax.lax.scan``.

A twin of :class:`identification.online.OnlineEstimator` (which stays plain NumPy because it runs
on the Pi): the same algorithm, sample for sample, written as an ``init`` state (a NamedTuple of
arrays) and a pure ``step(est, u, theta) -> (est, params, publish)`` without Python branching on
data, so it can be jitted, scanned over a whole drive cycle and vmapped over lanes.  The benchmark
loop (:mod:`benchmarks.loop.closed_loop`) takes any object with ``.init`` and ``.step``.

Per sample (u_k, θ_k), exactly as :meth:`OnlineEstimator.update`:

1. shift (u, θ) into a buffer of W + 2·span samples (W = 2M+1 kernel weights, span = max(2, M/2));
2. once the buffer is full, form the modulating-function row of the filtered throttle equation
   (R1) of :mod:`.regressors`, u_f = φᵀ·p with p = (J/K, K_fv/K, T_c/K, m_lh-/K, m_lh+/K, k-/K, k+/K),
   and keep it only if the plate slides one way through the whole window (every ±span central
   difference beyond ω_min), away from the end stops (0.3°) and clear of the prior limp-home band
   (± band_margin) — otherwise nothing changes, not even the forgetting;
3. regularised-forgetting RLS in information form (Gunnarsson 1996), left unprojected (the exact
   regularised least-squares solution): R_k = λR_{k−1} + (1−λ)R₀ + φφᵀ/σ²,
   p_k = p_{k−1} + R_k⁻¹φ·(y − φᵀp_{k−1})/σ²;
4. every ``publish_every_s``, if at least ``min_rows`` rows came in since the last offer, figures
   with variance diag(R⁻¹) < identified_ratio·P₀ move ``blend`` of the way to the estimate
   projected onto the physical box (all ≥ 0, J/K and K_fv/K ≥ 1e-6), at most
   ``max_step`` (relative) per offer; an offer that changes nothing (``np.allclose`` with
   rtol = 1e-9) is not made.  Published parameters keep the prior's K, limp-home edges and stops
   (``ThrottleParams.from_normalised``).

The constants (kernel weights, R₀, P₀, the gate's angles) are built by the NumPy estimator's own
constructors, so both start from bit-identical numbers.  One difference is unavoidable: a
non-finite sample, for which the NumPy estimator raises, cannot raise inside ``jit``; here it leaves
the state unchanged and publishes nothing (the sample is skipped, including the publication clock).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from mpc_throttle._jax import jax, jnp
from mpc_throttle.model.params import NormalisedParams, ThrottleParams
from mpc_throttle.model.timing import CONTROL_PERIOD_S

from .online import OnlineSettings, prior_vector, rls_init
from .regressors import Kernel

lu_factor, lu_solve = jax.scipy.linalg.lu_factor, jax.scipy.linalg.lu_solve

__all__ = ["JaxEstimator", "EstimatorState", "BlockRows", "jax_adaptation", "estimate", "estimate_std"]

#: Lower bounds of the read-out estimate (as ``identification.online``): J/K, K_fv/K > 0, the rest ≥ 0.
_LOWER = np.array([1e-6, 1e-6, 0.0, 0.0, 0.0, 0.0, 0.0])


class OnlineJaxError(ValueError):
    """Bad arguments for the JAX online estimator."""


class EstimatorState(NamedTuple):
    """State of the JAX online estimator (every field a JAX array).

    Attributes:
        theta: last W + 2·span measured angles [rad], oldest first.
        u: the duties [%] applied from those samples on, oldest first.
        count: samples taken so far (int64).
        p: RLS estimate of the normalised figures (order :data:`~identification.regressors.NAMES`),
            unprojected (read it out with :func:`estimate`).
        R: RLS information matrix R = P⁻¹ (7×7).
        rows: accepted regression rows so far.  rejected: full-buffer samples the gate refused.
        rows_at_publish: ``rows`` at the last offer that had enough data.
        since_publish: samples since the last publication instant.
        published: the normalised figures last published (the prior's at first).
    """

    theta: Any
    u: Any
    count: Any
    p: Any
    R: Any
    rows: Any
    rejected: Any
    rows_at_publish: Any
    since_publish: Any
    published: Any


class BlockRows(NamedTuple):
    """The regression rows of one publication block (leading axis: the block's samples, in order).

    ``phi`` (B, 7) and ``y`` (B,): the row and the filtered duty; ``accept`` (B,): the gate let it in
    (and the sample was finite).  Only accepted rows enter the RLS.
    """

    phi: Any
    y: Any
    accept: Any


class JaxEstimator(NamedTuple):
    """``init``: an :class:`EstimatorState`; ``step(est, u, theta) -> (est, ThrottleParams, publish)``.

    Same fields as ``benchmarks.loop.closed_loop.Adaptation`` (identification does not import the
    benchmarks).  ``params`` is the parameter set published so far (the new one when ``publish``).

    **Block form** (for loops that scan many samples).  Offers fall on the last sample of every
    block of ``period`` samples counted from the first one (``since_publish`` starts at 0 and an
    offer is due when it reaches ``period``).  Between offers nothing outside the estimator reads
    its estimate, so the RLS of a block can run after the block, on its accepted rows only:

        est, row = sample(est, u, theta)        # every sample: buffers, gate, regression row
        ...                                     # collect the ``period`` rows as BlockRows
        est, params, publish = close(est, rows) # after the block: RLS on the accepted rows, the offer

    ``period`` samples of ``sample`` then one ``close`` give the same state, parameters and
    ``publish`` as ``period`` samples of ``step`` (the same operations in the same order: bit for
    bit), because ``step`` publishes only at the last sample of a block.  The block form is cheaper
    where ``lax.cond`` turns into a select (under ``vmap``): ``step`` factorises the 7×7 R at every
    sample and forms diag(R⁻¹) at every sample, the block form once per accepted row and once per
    block.  One difference: ``step`` skips a non-finite sample including its publication clock
    (later offers shift by one sample), ``close`` offers at every block end regardless.
    """

    init: EstimatorState
    step: Callable[[EstimatorState, Any, Any], tuple[EstimatorState, ThrottleParams, Any]]
    period: int | None = None
    sample: Callable[[EstimatorState, Any, Any], tuple[EstimatorState, BlockRows]] | None = None
    close: Callable[[EstimatorState, BlockRows], tuple[EstimatorState, ThrottleParams, Any]] | None = None


def _spring_columns(th, lh_minus: float, lh_plus: float):
    """:func:`identification.regressors.spring_columns` in jnp, same operations, shape (W, 4)."""
    w = lh_plus - lh_minus
    up = th > lh_plus
    lo = th < lh_minus
    mid = ~(up | lo)
    sfrac = (th - lh_minus) / w
    zero = jnp.zeros_like(th)
    return jnp.stack([
        jnp.where(mid, -1.0 + sfrac, jnp.where(lo, -1.0, 0.0)),
        jnp.where(mid, sfrac, jnp.where(up, 1.0, 0.0)),
        jnp.where(lo, th - lh_minus, zero),
        jnp.where(up, th - lh_plus, zero),
    ], axis=-1)


def jax_adaptation(prior: ThrottleParams, dt: float = CONTROL_PERIOD_S,
                   settings: OnlineSettings | None = None) -> JaxEstimator:
    """The online estimator of :class:`~identification.online.OnlineEstimator` as (init, step).

    Args:
        prior: unbatched parameters to start from; its K, limp-home edges and end stops are kept.
        dt: sample period [s] of the loop calling ``step`` (used when ``settings`` is None).
        settings: :class:`~identification.online.OnlineSettings`; its ``dt`` must equal ``dt``.

    ``step(est, u, theta)`` takes the duty u [%] applied from this sample on and the angle θ [rad]
    measured now; it is pure and jit/scan/vmap-compatible.
    """
    if not isinstance(prior, ThrottleParams):
        raise OnlineJaxError(f"prior must be a ThrottleParams, got {type(prior).__name__}")
    if any(np.ndim(leaf) != 0 for leaf in jax.tree.leaves(prior)):
        raise OnlineJaxError("prior must be one throttle (scalar fields), got a batch: build one estimator per "
                             "prior, or vmap over lanes that share it")
    if settings is None:
        settings = OnlineSettings(dt=float(dt))
    elif not isinstance(settings, OnlineSettings):
        raise OnlineJaxError(f"settings must be an OnlineSettings, got {type(settings).__name__}")
    elif settings.dt != dt:
        raise OnlineJaxError(f"settings.dt = {settings.dt!r} s but dt = {dt!r} s: pass dt=settings.dt "
                             "(or settings with the loop's period)")
    s = settings

    # Constants, built exactly as OnlineEstimator.__init__ builds them.
    ker = Kernel.make(s.M, s.dt)
    W = ker.width
    sp = max(2, s.M // 2)
    nbuf = W + 2 * sp
    st0 = rls_init(prior_vector(prior), s.prior_rel_std)
    R0 = jnp.asarray(st0.R0)
    P0_limit = jnp.asarray(s.identified_ratio * np.diag(np.linalg.inv(st0.R0)))
    publish_every = max(int(round(s.publish_every_s / s.dt)), 1)
    lh_m, lh_p = float(prior.theta_lh_minus), float(prior.theta_lh_plus)
    band_lo, band_hi = lh_m - s.band_margin, lh_p + s.band_margin
    stop_margin = math.radians(0.3)
    stop_lo, stop_hi = float(prior.theta_min) + stop_margin, float(prior.theta_max) - stop_margin
    K = float(prior.K)
    angles = {k: float(getattr(prior, k)) for k in ("theta_lh_minus", "theta_lh_plus", "theta_min", "theta_max")}
    w0, w1, w2, wu = (jnp.asarray(x) for x in (ker.w0, ker.w1, ker.w2, ker.wu))
    d_scale = 2 * sp * s.dt
    lam, sig2 = s.forgetting, s.sigma_eq**2
    i64 = jnp.int64
    eye = jnp.eye(7)

    init = EstimatorState(
        theta=jnp.zeros(nbuf), u=jnp.zeros(nbuf), count=jnp.asarray(0, i64),
        p=jnp.asarray(st0.p), R=jnp.asarray(st0.R), rows=jnp.asarray(0, i64), rejected=jnp.asarray(0, i64),
        rows_at_publish=jnp.asarray(0, i64), since_publish=jnp.asarray(0, i64),
        published=jnp.asarray(prior_vector(prior)),
    )

    def params_of(v) -> ThrottleParams:
        n = NormalisedParams(*(v[i] for i in range(7)), **{k: jnp.asarray(a) for k, a in angles.items()})
        return ThrottleParams.from_normalised(n, K)

    def row(th, uu):
        # Direction gate: every ±span central difference over the window beyond ±ω_min.
        d = (th[2 * sp:] - th[:-2 * sp]) / d_scale
        pos = jnp.min(d) > s.omega_min
        neg = jnp.max(d) < -s.omega_min
        w = th[sp: sp + W]
        lo, hi = jnp.min(w), jnp.max(w)
        clear = (lo > stop_lo) & (hi < stop_hi) & ((hi < band_lo) | (lo > band_hi))
        sign = jnp.where(pos, 1.0, -1.0)
        phi = jnp.concatenate([jnp.stack([w2 @ w, w1 @ w, sign]), w0 @ _spring_columns(w, lh_m, lh_p)])
        return phi, wu @ uu[sp: sp + W], (pos | neg) & clear

    def factor(args):
        # One LU of the new R serves the RLS gain and, at an offer, the variances diag(R⁻¹):
        # lu_solve(lu_factor(R), b) is what jnp.linalg.solve(R, b) computes (and inv(R) is
        # solve(R, I)), bit for bit, so this is the NumPy estimator's update with one
        # factorisation instead of two (under vmap both branches of a cond run every sample).
        p, R, phi, y, accept = args
        R1 = jnp.where(accept, lam * R + (1.0 - lam) * R0 + jnp.outer(phi, phi) / sig2, R)
        lu = lu_factor(R1)
        e = y - phi @ p
        p1 = jnp.where(accept, p + lu_solve(lu, phi) * (e / sig2), p)
        return p1, R1, lu

    def no_factor(args):
        p, R = args[0], args[1]
        return p, R, (R, jnp.zeros(7, dtype=jnp.int32))

    def offer(args):
        lu, p, pub, rows, rows_at = args
        enough = rows - rows_at >= s.min_rows
        ok = jnp.diag(lu_solve(lu, eye)) < P0_limit  # diag(R⁻¹) < ratio·P₀
        target = jnp.where(ok, jnp.maximum(p, _LOWER), pub)
        limit = s.max_step * jnp.maximum(jnp.abs(pub), 1e-6)
        new = pub + jnp.clip(s.blend * (target - pub), -limit, limit)
        same = jnp.all(jnp.abs(new - pub) <= 1e-9 * jnp.abs(pub))  # np.allclose(new, pub, rtol=1e-9, atol=0)
        publish = enough & jnp.any(ok) & ~same
        return jnp.where(publish, new, pub), jnp.where(enough, rows, rows_at), publish

    def no_offer(args):
        _, _, pub, _, rows_at = args
        return pub, rows_at, jnp.asarray(False)

    def advance(est: EstimatorState, u, theta):
        # What step() and sample() share: the buffers, the regression row and its gate, the
        # counters and the publication clock.
        u = jnp.asarray(u, dtype=float)
        theta = jnp.asarray(theta, dtype=float)
        th = jnp.concatenate([est.theta[1:], theta[None]])
        uu = jnp.concatenate([est.u[1:], u[None]])
        count = est.count + 1
        full = count >= nbuf
        phi, y, good = row(th, uu)
        accept = full & good
        rows = est.rows + accept.astype(i64)
        rejected = est.rejected + (full & ~good).astype(i64)
        since = est.since_publish + 1
        due = since >= publish_every
        since = jnp.where(due, 0, since)
        finite = jnp.isfinite(u) & jnp.isfinite(theta)
        new = est._replace(theta=th, u=uu, count=count, rows=rows, rejected=rejected, since_publish=since)
        return new, phi, y, accept, due, finite

    def step(est: EstimatorState, u, theta):
        new, phi, y, accept, due, finite = advance(est, u, theta)
        p, R, lu = jax.lax.cond(accept | due, factor, no_factor, (est.p, est.R, phi, y, accept))
        pub, rows_at, publish = jax.lax.cond(due, offer, no_offer,
                                             (lu, p, est.published, new.rows, est.rows_at_publish))
        new = new._replace(p=p, R=R, rows_at_publish=rows_at, published=pub)
        new = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, est)
        return new, params_of(new.published), publish & finite

    def sample(est: EstimatorState, u, theta):
        # step() without the RLS update and the offer (both done by close).
        new, phi, y, accept, _, finite = advance(est, u, theta)
        new = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, est)
        return new, BlockRows(phi, y, accept & finite)

    def rls_row(p, R, phi, y):
        # factor() on an accepted row: the same operations, so the same numbers.
        R1 = lam * R + (1.0 - lam) * R0 + jnp.outer(phi, phi) / sig2
        lu = lu_factor(R1)
        e = y - phi @ p
        return p + lu_solve(lu, phi) * (e / sig2), R1

    def close(est: EstimatorState, rows: BlockRows):
        acc = jnp.asarray(rows.accept)
        order = jnp.argsort(~acc, stable=True)  # the accepted rows first, in their order
        n_acc = jnp.sum(acc.astype(i64))

        def body(c):
            i, p, R = c
            j = order[i]
            p, R = rls_row(p, R, rows.phi[j], rows.y[j])
            return i + 1, p, R

        _, p, R = jax.lax.while_loop(lambda c: c[0] < n_acc, body, (jnp.asarray(0, i64), est.p, est.R))
        pub, rows_at, publish = offer((lu_factor(R), p, est.published, est.rows, est.rows_at_publish))
        new = est._replace(p=p, R=R, published=pub, rows_at_publish=rows_at,
                           since_publish=jnp.zeros_like(est.since_publish))
        return new, params_of(pub), publish

    return JaxEstimator(init, step, publish_every, sample, close)


def estimate(est: EstimatorState) -> Any:
    """The current (unblended) estimate projected onto the physical box (as ``OnlineEstimator.estimate``)."""
    return jnp.maximum(est.p, _LOWER)


def estimate_std(est: EstimatorState) -> Any:
    """Standard deviations of the estimate, sqrt(diag(R⁻¹)) (as ``OnlineEstimator.std``), shape (7,)."""
    return jnp.sqrt(jnp.diag(jnp.linalg.inv(est.R)))


def _bench(duration_s: float = 20.0, lanes: int = 10, repeats: int = 5) -> None:
    """Print the cost per sample of ``step`` under jit + scan, one lane and vmapped over ``lanes``.

    Run ``python -m identification.online_jax``.  Traces: the identification experiment's closed
    loop on WLTC-like references (new throttle, seeded noise), so the gate accepts a realistic share.
    """
    import time

    from mpc_throttle.model.presets import preset

    from .experiment import simulate_closed_loop, wltc_like_reference

    p, dt = preset("new"), CONTROL_PERIOD_S
    refs = [wltc_like_reference(duration_s, dt, seed=s) for s in range(lanes)]
    logs = [simulate_closed_loop(p, r, dt, seed=100 + s) for s, r in enumerate(refs)]
    U = jnp.asarray(np.stack([lg.u_pct for lg in logs]))
    Y = jnp.asarray(np.stack([lg.theta_rad for lg in logs]))
    est = jax_adaptation(p, dt)

    def run(us, ys):
        def body(e, x):
            e, q, pub = est.step(e, x[0], x[1])
            return e, (pub, q.T_c)

        return jax.lax.scan(body, est.init, (us, ys))

    one, many = jax.jit(run), jax.jit(jax.vmap(run))
    n = U.shape[1]
    for label, f, args, k in (("1 lane", one, (U[0], Y[0]), 1), (f"vmap {lanes} lanes", many, (U, Y), lanes)):
        jax.block_until_ready(f(*args))  # compile
        best = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            best = min(best, time.perf_counter() - t0)
        print(f"{label:>14}: {1e6 * best / n:7.2f} µs per step ({1e6 * best / (n * k):6.2f} µs per lane-step), "
              f"{n} steps, best of {repeats}")


if __name__ == "__main__":
    _bench()
