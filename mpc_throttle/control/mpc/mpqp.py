"""The multi-parametric solution of the throttle QP (:mod:`.qp`): the region table of the explicit law.

The QP  min ½z'Hz + (F p + f)'z  s.t. G z ≤ W + S p  is a multi-parametric QP in the parameter
p = (e₀, ω₀, w₋₁, c, r).  For a fixed optimal active set 𝒜 (rows with G_𝒜 of full row rank) the
KKT conditions are linear in p (Bemporad, Morari, Dua & Pistikopoulos, Automatica 38(1), 2002):

    λ_𝒜(p) = −(G_𝒜 H⁻¹ G_𝒜')⁻¹ (W_𝒜 + S_𝒜 p + G_𝒜 H⁻¹ (F p + f))
    z(p)   = −H⁻¹ (F p + f + G_𝒜' λ_𝒜(p))

valid on the *critical region*  {p : λ_𝒜(p) ≥ 0,  G_ℐ z(p) ≤ W_ℐ + S_ℐ p}  (a polytope).  The
regions are found by exploration: solve the QP at a point with DAQP (an active-set solver, so its
working set is linearly independent), build that region, drop its redundant rows by LP, then step
just across every facet and repeat where no region covers the new point (the geometric
facet-crossing of Tøndel, Johansen & Bemporad, 2003).  A dense sample of the box then checks for
gaps and fills any it finds.  Everything is done in box-normalised coordinates ξ = (p − p̄)/Δp ∈
[−1, 1]⁵ so that the LPs and steps are well scaled.

The table keeps only what the loop needs: per region, its facets (A ξ ≤ b), the first move
w₀ = g·ξ + g₀ (the applied input is u = w₀ + c) and its neighbours across the facets, for the point
location of :mod:`.explicit` (NumPy), :mod:`.jax_form` and :mod:`mpc_throttle.codegen.explicit_c`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np
from scipy.optimize import linprog

from ...model.params import ThrottleParams
from .qp import N_BASE, P_R, MPCError, MPCSettings, QPForm, build_qp

__all__ = ["ExplicitLaw", "ExplicitSettings", "build_explicit", "cached_explicit", "parameter_box",
           "linear_signature", "linear_drift", "chebyshev_ball", "REGION_TOL"]

_ACTIVE_TOL = 1e-10
#: Region membership tolerance in box coordinates ξ (NumPy, JAX and C point location alike).
REGION_TOL = 1e-9


@dataclass(frozen=True)
class ExplicitSettings:
    """Settings of the explicit law.

    Attributes:
        mpc: the QP (the same settings as the online law; its OSQP fields are unused here).  The
            table solves it without the no-overshoot hull (``no_overshoot`` is turned off here:
            the slice a⁻ = θ_min + m − r, a⁺ = θ_max − m − r of the online law's QP, its angle
            limits; two more dimensions and the hull's rows active through every move's approach
            would multiply the regions).
        omega_max: half-width of the box in ω₀ [rad/s] (the plate's top speed is ≈ 30 rad/s).
        c_max: half-width of the box in c = u_c − d̂ [%] (spring + friction compensation).
        w_max: half-width of the box in w₋₁ [%].
        drift_threshold: relative change of K/J or K_fv/J (or of the travel) above which the
            table is recomputed (:func:`linear_drift`).
        n_check: samples of the dense gap check after the exploration.
        seed: seed of the sampling (the law is deterministic for a given seed).
        max_regions: stop (and raise) when the exploration exceeds this many regions.
    """

    mpc: MPCSettings = field(default_factory=MPCSettings)
    omega_max: float = 40.0
    c_max: float = 50.0
    w_max: float = 150.0
    drift_threshold: float = 0.05
    n_check: int = 20000
    seed: int = 0
    max_regions: int = 5000

    def __post_init__(self) -> None:
        if not isinstance(self.mpc, MPCSettings):
            raise MPCError(f"mpc must be an MPCSettings, got {type(self.mpc).__name__}")
        if self.mpc.no_overshoot:  # the table's QP (see above)
            object.__setattr__(self, "mpc", replace(self.mpc, no_overshoot=False))
        for name in ("omega_max", "c_max", "w_max", "drift_threshold"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise MPCError(f"{name} must be a finite number > 0, got {v!r}")


def parameter_box(params: ThrottleParams, es: ExplicitSettings,
                  form: QPForm | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(centre p̄, half-width Δp) of the parameter box the law covers.

    With the preview, the box in each preview force π_j is the largest |π_j(δ)| over every
    distance to the target inside the soft limits (π is piecewise linear in δ, so the largest
    value is at a breakpoint ±ρ·dt·k or at the ends), with a 10⁻⁶ margin.
    """
    lo = float(params.theta_min) + es.mpc.angle_margin
    hi = float(params.theta_max) - es.mpc.angle_margin
    travel = float(params.theta_max - params.theta_min)
    centre = [0.0, 0.0, 0.0, 0.0, 0.5 * (lo + hi)]
    half = [travel, es.omega_max, es.w_max, es.c_max, 0.5 * (hi - lo)]
    if es.mpc.preview:
        form = build_qp(params, es.mpc) if form is None else form
        span = hi - lo
        step = es.mpc.preview_rate * es.mpc.dt
        n1 = form.preview.shape[1]
        d = np.concatenate([step * np.arange(1, n1 + 1), [span]])
        d = np.concatenate([d[d <= span], -d[d <= span]])
        R = np.clip(d[:, None], -step * np.arange(1, n1 + 1), step * np.arange(1, n1 + 1))
        pi_max = np.max(np.abs(R @ form.preview.T), axis=0) * (1.0 + 1e-6) + 1e-12
        centre += [0.0] * len(pi_max)
        half += list(pi_max)
    return np.array(centre), np.array(half)


class _Reachable:
    """The parameters a running loop can produce, in box coordinates: any (e₀, ω₀, w₋₁, c, r) of
    the box, and preview forces π(δ) on the curve of :mod:`.preview` for a target α inside the
    soft limits (δ = α − r).  The law must be exact there; with the preview the box holds far
    more (π off the curve) than the loop ever sees, so sampling and exploration stay on it."""

    def __init__(self, params: ThrottleParams, es: ExplicitSettings, form: QPForm, centre, half):
        self.preview = es.mpc.preview
        self.centre, self.half = centre, half
        self.lo = float(params.theta_min) + es.mpc.angle_margin
        self.hi = float(params.theta_max) - es.mpc.angle_margin
        self.Pi = form.preview
        self.step = es.mpc.preview_rate * es.mpc.dt
        self.k = np.arange(1, self.Pi.shape[1] + 1)

    def _xi_pi(self, delta: np.ndarray) -> np.ndarray:
        R = np.clip(delta[:, None], -self.step * self.k, self.step * self.k)
        return (R @ self.Pi.T) / self.half[N_BASE:]

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        base = rng.uniform(-1.0, 1.0, size=(n, N_BASE))
        if not self.preview:
            return base
        r = self.centre[P_R] + self.half[P_R] * base[:, P_R]
        # half the samples hold the target (δ = 0: the common case), half head to one at random
        delta = np.where(rng.uniform(size=n) < 0.5, 0.0, rng.uniform(self.lo - r, self.hi - r))
        return np.hstack([base, self._xi_pi(delta)])

    def project(self, xi: np.ndarray) -> np.ndarray:
        """The reachable point nearest to ξ in its preview part (the rest kept, clipped to the box)."""
        out = np.clip(xi, -1.0, 1.0)
        if not self.preview:
            return out
        r = self.centre[P_R] + self.half[P_R] * out[P_R]
        grid = np.linspace(self.lo - r, self.hi - r, 801)
        cand = self._xi_pi(np.concatenate([grid, [0.0]]))
        best = int(np.argmin(np.sum((cand - out[N_BASE:]) ** 2, axis=1)))
        out[N_BASE:] = cand[best]
        return out


class ExplicitLaw(NamedTuple):
    """The piecewise-affine first move over critical regions, in box coordinates ξ.

    Region i is {ξ : A[i] ξ ≤ b[i]} (rows padded with 0 ≤ 1); there w₀ = g[i]·ξ + g0[i].
    Point location order (Python, JAX and C alike): the hint's ``neighbours`` row (the hint first),
    then all regions in order, else the least violated region.
    """

    A: np.ndarray  # (R, m, NP)
    b: np.ndarray  # (R, m)
    g: np.ndarray  # (R, NP)
    g0: np.ndarray  # (R,)
    centre: np.ndarray
    half: np.ndarray
    ratios: np.ndarray  # (K/J, K_fv/J, travel) the table was built for
    active_sets: tuple[tuple[int, ...], ...]
    neighbours: np.ndarray  # (R, K) int: region i itself, then the regions across its facets (padded with i)
    preview: np.ndarray  # (M, N+1) the preview map Π of the QP the table solves (its parameter map's)

    @property
    def n_regions(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_par(self) -> int:
        """Length of the QP parameter vector p."""
        return int(self.A.shape[2])


def _normalised_form(form: QPForm, centre: np.ndarray, half: np.ndarray):
    D = np.diag(half)
    F = form.F @ D
    f = form.f + form.F @ centre
    S = form.S @ D
    W = form.W + form.S @ centre
    return form.H, F, f, form.G, W, S


def _region(Hi, F, f, G, W, S, act: tuple[int, ...]):
    """(A, b, z-gain, z-offset) of the critical region of active set ``act`` (in ξ)."""
    m = G.shape[0]
    ina = [i for i in range(m) if i not in act]
    if act:
        Ga = G[list(act)]
        M = Ga @ Hi @ Ga.T
        Minv = np.linalg.inv(M)
        Lp = -Minv @ (S[list(act)] + Ga @ Hi @ F)
        lc = -Minv @ (W[list(act)] + Ga @ Hi @ f)
        Zp = -Hi @ (F + Ga.T @ Lp)
        zc = -Hi @ (f + Ga.T @ lc)
        A_l, b_l = -Lp, lc
    else:
        Zp, zc = -Hi @ F, -Hi @ f
        A_l, b_l = np.zeros((0, F.shape[1])), np.zeros(0)
    Gi = G[ina]
    A_i = Gi @ Zp - S[ina]
    b_i = W[ina] - Gi @ zc
    A = np.vstack([A_l, A_i, np.eye(F.shape[1]), -np.eye(F.shape[1])])
    b = np.concatenate([b_l, b_i, np.ones(F.shape[1]), np.ones(F.shape[1])])
    nrm = np.linalg.norm(A, axis=1)
    keep = nrm > 1e-12
    A, b = A[keep] / nrm[keep, None], b[keep] / nrm[keep]
    return A, b, Zp, zc


def _lp_max(c, A, b, bounds_lo=None, bounds_hi=None):
    """max c'x s.t. A x ≤ b (and simple bounds) by DAQP (a zero Hessian, proximal LP); SciPy's HiGHS
    is the fallback.  DAQP is ~100× cheaper per LP here, which is what makes the build fast."""
    import daqp

    n = A.shape[1]
    lo = np.full(n, -1e30) if bounds_lo is None else bounds_lo
    hi = np.full(n, 1e30) if bounds_hi is None else bounds_hi
    A_all = np.vstack([np.eye(n), A])
    bu = np.concatenate([hi, b])
    bl = np.concatenate([lo, np.full(len(b), -1e30)])
    x, _f, flag, _info = daqp.solve(np.zeros((n, n)), -np.asarray(c, dtype=float), A_all, bu, bl,
                                    np.zeros(len(bu), dtype=np.intc))
    if flag >= 1:
        return np.asarray(x)
    res = linprog(-np.asarray(c), A_ub=A, b_ub=b, bounds=list(zip(  # noqa: B905 (equal lengths by construction)
        [None if v <= -1e29 else v for v in lo], [None if v >= 1e29 else v for v in hi])), method="highs")
    return res.x if res.status == 0 else None


def chebyshev_ball(A, b, eq: int | None = None):
    """Centre and radius of the largest ball in {A x ≤ b} (on facet ``eq`` if given); rows of A
    have unit norm."""
    n = A.shape[1]
    rows = [i for i in range(A.shape[0]) if i != eq]
    Ab = np.hstack([A[rows], np.ones((len(rows), 1))])
    bb = b[rows]
    if eq is not None:
        Ab = np.vstack([Ab, np.hstack([A[eq], 0.0]), np.hstack([-A[eq], 0.0])])
        bb = np.concatenate([bb, [b[eq], -b[eq] + 1e-12]])
    c = np.zeros(n + 1)
    c[-1] = 1.0
    lo = np.concatenate([np.full(n, -2.0), [0.0]])
    hi = np.concatenate([np.full(n, 2.0), [1.0]])
    x = _lp_max(c, Ab, bb, lo, hi)
    if x is None:
        return None, -1.0
    return x[:n], float(x[-1])


def _irredundant(A, b):
    """Rows of {A x ≤ b} that are facets (LP test: relax the row, see if it can be exceeded).

    Rows with ‖a‖₁ ≤ b cannot cut the box [−1, 1]ⁿ and are dropped without an LP.
    """
    box = np.all(np.isclose(np.abs(A), 0.0) | np.isclose(np.abs(A), 1.0), axis=1) & (
        np.count_nonzero(np.abs(A) > 1e-12, axis=1) == 1)
    cand = [i for i in range(A.shape[0]) if box[i] or np.sum(np.abs(A[i])) > b[i] + 1e-12]
    A, b = A[cand], b[cand]
    keep = []
    for i in range(A.shape[0]):
        b_relax = b.copy()
        b_relax[i] += 1.0
        x = _lp_max(A[i], A, b_relax)
        if x is not None and A[i] @ x > b[i] + 1e-9:
            keep.append(i)
    return A[keep], b[keep]


def _solve_daqp(H, q, G, bu):
    import daqp

    x, _fval, flag, info = daqp.solve(H, q, G, bu, np.full(len(bu), -1e30), np.zeros(len(bu), dtype=np.intc))
    if flag < 1:
        raise MPCError(f"DAQP failed on the explicit-law QP (exit flag {flag}); the QP should be "
                       "feasible for every parameter (soft angle limits): check the settings")
    lam = np.asarray(info["lam"])
    return x, tuple(int(i) for i in np.nonzero(np.abs(lam) > _ACTIVE_TOL)[0])


def build_explicit(params: ThrottleParams, es: ExplicitSettings = ExplicitSettings()) -> ExplicitLaw:
    """Explore the critical regions of the throttle QP over the parameter box (see module doc)."""
    form = build_qp(params, es.mpc)
    centre, half = parameter_box(params, es, form)
    NP = form.n_par
    reach = _Reachable(params, es, form, centre, half)
    H, F, f, G, W, S = _normalised_form(form, centre, half)
    Hi = np.linalg.inv(H)
    rng = np.random.default_rng(es.seed)
    regions: list[tuple[np.ndarray, np.ndarray, np.ndarray, float, tuple[int, ...]]] = []
    facet_points: list[list[np.ndarray]] = []  # per region: points just across each facet
    seen: set[tuple[int, ...]] = set()

    stack: list[Any] = [np.zeros((0, NP)), np.zeros(0), np.zeros(0, dtype=int), 0]  # rows of all regions

    def covered(xi):
        """ξ lies in some region (every region's rows in one product)."""
        if stack[3] != len(regions):
            stack[:] = [np.vstack([A for A, *_ in regions]), np.concatenate([b for _, b, *_ in regions]),
                        np.cumsum([0] + [len(b) for _, b, *_ in regions])[:-1], len(regions)]
        ok = (stack[0] @ xi <= stack[1] + REGION_TOL).astype(np.int64)
        n_rows = np.diff(np.append(stack[2], len(ok)))
        return bool(np.any(np.add.reduceat(ok, stack[2]) == n_rows))

    hits: list[int] = []  # samples found in each region so far (the order of the check)

    def covered_many(X):
        """Which rows of X lie in some region (each region checks only the rows still uncovered)."""
        out = np.zeros(len(X), dtype=bool)
        rest = np.arange(len(X))
        hits.extend([0] * (len(regions) - len(hits)))
        for i in np.argsort(-np.asarray(hits), kind="stable"):  # the largest regions first
            if not len(rest):
                break
            A, b = regions[i][0], regions[i][1]
            inside = np.all(X[rest] @ A.T <= b + REGION_TOL, axis=1)
            hits[i] += int(np.count_nonzero(inside))
            out[rest[inside]] = True
            rest = rest[~inside]
        return out

    def add_at(xi) -> list[np.ndarray]:
        _, act = _solve_daqp(H, F @ xi + f, G, W + S @ xi)
        if act in seen:
            return []
        seen.add(act)
        A, b, Zp, zc = _region(Hi, F, f, G, W, S, act)
        _, radius = chebyshev_ball(A, b)
        if radius < 1e-7:
            return []  # lower-dimensional (degenerate) region: its neighbours cover it
        A, b = _irredundant(A, b)
        regions.append((A, b, Zp[0], float(zc[0]), act))
        if len(regions) > es.max_regions:
            raise MPCError(f"the explicit law exceeds {es.max_regions} regions; shorten the horizon, "
                           "use fewer move blocks or angle_steps, or raise max_regions")
        steps: list[np.ndarray] = []  # where to explore next: across each facet, on the reachable set
        across: list[np.ndarray] = []
        facet_points.append(across)
        for i in range(A.shape[0]):
            if np.count_nonzero(np.abs(A[i]) > 1e-12) == 1 and abs(abs(b[i]) - np.max(np.abs(A[i]))) < 1e-9:
                continue  # a face of the box
            xc, r = chebyshev_ball(A, b, eq=i)
            if xc is not None and r > 1e-8:
                across.append(xc + min(1e-5, 0.5 * r) * A[i])
                steps.append(reach.project(across[-1]))
        return steps

    queue = [np.zeros(NP), *reach.sample(rng, 20)]
    while True:
        while queue:
            xi = queue.pop()
            if np.any(np.abs(xi) > 1.0) or covered(xi):
                continue
            queue.extend(add_at(xi))
        # dense check for gaps; fill any uncovered sample
        sample = reach.sample(rng, es.n_check)
        gaps = list(sample[~covered_many(sample)])
        if not gaps:
            break
        queue.extend(gaps)  # each is skipped once an earlier one's region covers it
        before = len(regions)
        while queue:
            xi = queue.pop()
            if not covered(xi):
                queue.extend(add_at(xi))
        if len(regions) == before:
            break  # only numerically thin slivers remain; point location takes the nearest
    m_max = max(A.shape[0] for A, *_ in regions)
    R = len(regions)
    A_all = np.zeros((R, m_max, NP))
    b_all = np.ones((R, m_max))
    for k, (A, b, _, _, _) in enumerate(regions):
        A_all[k, :A.shape[0]] = A
        b_all[k, :A.shape[0]] = b
    ratios = linear_signature(params)
    nb_lists = []
    for k, pts in enumerate(facet_points):
        pts = [x for x in pts if np.all(np.abs(x) <= 1.0)]
        found = [k]
        if pts:
            X = np.array(pts)
            V = np.max(np.einsum("rmn,sn->srm", A_all, X) - b_all[None], axis=2)  # (points, R)
            for row in V:
                inside = np.nonzero(row <= REGION_TOL)[0]
                if len(inside) and int(inside[0]) not in found:
                    found.append(int(inside[0]))
        nb_lists.append(found)
    K = max(len(n) for n in nb_lists)
    neighbours = np.array([n + [n[0]] * (K - len(n)) for n in nb_lists], dtype=np.int32)
    return ExplicitLaw(A_all, b_all, np.array([r[2] for r in regions]), np.array([r[3] for r in regions]),
                       centre, half, ratios, tuple(r[4] for r in regions), neighbours, form.preview)


@functools.lru_cache(maxsize=8)
def _cached(params: ThrottleParams, es: ExplicitSettings) -> ExplicitLaw:
    return build_explicit(params, es)


def cached_explicit(params: ThrottleParams, es: ExplicitSettings | None = None) -> ExplicitLaw:
    """:func:`build_explicit`, memoised on (params, settings) (both are frozen values)."""
    return _cached(params, ExplicitSettings() if es is None else es)


def linear_signature(params: ThrottleParams) -> np.ndarray:
    """(K/J, K_fv/J, θ_max − θ_min): what the table depends on besides the settings."""
    return np.array([float(params.K / params.J), float(params.K_fv / params.J),
                     float(params.theta_max - params.theta_min)])


def linear_drift(law: ExplicitLaw, params: ThrottleParams) -> float:
    """Largest relative change of K/J, K_fv/J and the travel since the table was built."""
    return float(np.max(np.abs(linear_signature(params) / law.ratios - 1.0)))
