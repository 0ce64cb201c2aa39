"""Cycle runs split in time: every lane cut into segments that run side by side as lanes of one scan.

Why: one control period of the vmapped loop costs XLA a fixed overhead (tens of µs) nearly
independent of the number of lanes, so the wall time of a matrix is set by the *longest* cycle
(FTP-75: 1.24 M periods), not by the work.  Cut every run into segments of ``seg`` periods and run
all segments of all lanes at once: the sequential depth falls from the longest cycle to one
segment plus its warm-up, and the lanes, nearly free, carry the work.

How: segment j of a lane covers the periods [j·seg, (j+1)·seg); it starts ``warm`` periods earlier,
from the loop at rest on the reference there (plant at rest at θ = r, the law's ``init``, as a run
starts), and only its periods from j·seg on are kept.  The reference, the drift weight, the preview
target and the sensor noise are the lane's own, sliced at their absolute period index, so every
segment sees exactly the inputs the unsplit run sees.  Segment 0 starts from the run's true start.

What it changes (measured, docs/benchmarks.md): the result is *not* bit for bit the unsplit run's.
A throttle loop with Coulomb friction, a stiction band and a quantised sensor does not forget its
state below the sensor's resolution: two runs of the same loop from different states keep differing
by about an ADC step in θ and by a fraction of the friction band in the integrator for tens of
seconds (until a saturation or an end stop merges them), although the start-up transient is gone
within about a second.  So the stitched run is another realisation of the same closed loop on the
same inputs; its figures agree with the unsplit run's as a second realisation would, within
3·√2 of their seed-to-seed standard deviation plus 1e-3 relative (tests/test_split.py).  The junction figures
(:class:`SplitInfo`) report, for every run, how far each segment's warm-up ended from the run
before it.  Runs whose state carries a long memory (an online estimator; laws that adapt by
themselves) are not split (:func:`splittable`); :func:`.closed_loop.run_loops` is the unsplit run.

Sizes: the warm-up is :data:`WARMUP_S`, 10 s.  The start-up transient of a loop started at rest
is gone within about 1 s (the step suite's settle times are 0.1–0.3 s), but its slowest state, the
integral action charging to the friction and spring error of an aged throttle, takes several
seconds (measured: the PID's integrator still 0.05 % off after 5 s); with a 2 s warm-up the
stitched PID run's u RMS was 1.9 % off the unsplit run's, with 10 s 0.12 %.  A segment is
:data:`MIN_SEG_WARMUPS` warm-ups long (50 s), so the warm-up costs a fifth of the work more; the
segment length is fixed (not sized to the run), so a lane's figures depend on that lane alone,
whatever else runs beside it (another cycle, a fleet shard of another size).  For the default
matrix (6.8 M lane-periods) that is 283 lanes, about the √(N·o/(W·c)) ≈ 300 that minimises
(N/L + W)·(o + c·L), the cost of N lane-periods over L lanes with W warm-up periods, o the
per-period overhead and c the per-lane cost (o/c ≈ 64 lanes, measured on the PID loop here).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmarks.loop.closed_loop import LoopInputs, LoopResult, run_loops
from benchmarks.loop.kernel import LoopSettings

__all__ = ["SplitSettings", "SplitInfo", "plan_segments", "run_split", "splittable", "WARMUP_S",
           "MIN_SEG_WARMUPS"]

#: warm-up before each segment [s] (see the module doc)
WARMUP_S = 10.0
#: a segment is at least this many warm-ups long
MIN_SEG_WARMUPS = 5


@dataclass(frozen=True)
class SplitSettings:
    """How to split: ``warmup_s`` [s] before each segment; ``segment_s`` [s] (None:
    :data:`MIN_SEG_WARMUPS` warm-ups; see the module doc)."""

    warmup_s: float = WARMUP_S
    segment_s: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.warmup_s) and self.warmup_s > 0):
            raise ValueError(f"warmup_s must be > 0 s, got {self.warmup_s!r}")
        if self.segment_s is not None and not (math.isfinite(self.segment_s) and self.segment_s >= self.warmup_s):
            raise ValueError(f"segment_s must be ≥ warmup_s ({self.warmup_s} s) or None, got {self.segment_s!r}")


@dataclass(frozen=True)
class SplitInfo:
    """What a split run did.

    Attributes:
        segment_s, warmup_s: segment and warm-up length [s].  lanes: segments run side by side.
        junctions: segment starts checked (one per segment after a lane's first).
        junction_theta_max_deg, junction_theta_rms_deg: largest and RMS |θ_j − θ_j−1| over the last
            half of each warm-up [°]: how far a segment started at rest still was from the run
            before it when its own periods began.
        junction_u_rms_pct: the same RMS for the duty u [%].
    """

    segment_s: float
    warmup_s: float
    lanes: int
    junctions: int
    junction_theta_max_deg: float
    junction_theta_rms_deg: float
    junction_u_rms_pct: float

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def splittable(name: str, adapt: Any, frozen: bool = False) -> bool:
    """A run of catalogue controller ``name`` may be split: no online estimator, and a law that does
    not adapt by itself (the entry's ``adaptive``, unless ``frozen``: its adaptation off): their
    states remember the whole run."""
    from mpc_throttle.control.catalog import controller

    return adapt is None and (frozen or not controller(name).adaptive)


def plan_segments(lengths: np.ndarray, dt: float, settings: SplitSettings) -> tuple[int, int]:
    """(segment, warm-up) lengths in periods (see the module doc); a segment is never longer than
    the longest lane."""
    warm = max(1, int(round(settings.warmup_s / dt)))
    seg = MIN_SEG_WARMUPS * warm if settings.segment_s is None else max(warm, int(round(settings.segment_s / dt)))
    return min(seg, int(np.max(lengths))), warm


def run_split(
    law: Any,
    p_ctrl: Any,
    p_a: Any,
    p_b: Any,
    inputs: LoopInputs,
    lengths: Any,
    settings: LoopSettings = LoopSettings(),
    split: SplitSettings = SplitSettings(),
    theta0: Any = None,
) -> tuple[LoopResult, SplitInfo]:
    """:func:`.closed_loop.run_loops` with every lane split in time (see the module doc).

    ``inputs`` as for ``run_loops`` (lanes, n); ``lengths``: each lane's own length (≤ n; the
    figures use that many periods); ``p_ctrl``, ``p_a``, ``p_b``: per lane (leading lane axis) or
    shared.  Returns the stitched (θ, y, u) of shape (lanes, n) (periods past a lane's length hold
    its last values) and the :class:`SplitInfo`; ``law_state`` is each lane's
    state at the end of its last segment.
    """
    import jax

    r = np.asarray(inputs.r, dtype=float)
    lanes, n = r.shape
    lengths = np.minimum(np.asarray(lengths, dtype=int), n)
    w = np.broadcast_to(np.asarray(inputs.w, dtype=float), (lanes, n))
    noise = np.broadcast_to(np.asarray(inputs.noise, dtype=float), (lanes, n, 2))
    target = None if inputs.target is None else np.broadcast_to(np.asarray(inputs.target, dtype=float), (lanes, n))
    th0 = r[:, 0] if theta0 is None else np.broadcast_to(np.asarray(theta0, dtype=float), (lanes,))
    seg, warm = plan_segments(lengths, settings.dt, split)
    T = seg + warm  # periods each segment runs

    # segments: (lane, first kept period, first run period)
    segs = [(i, j * seg, max(0, j * seg - warm)) for i in range(lanes) for j in range(-(-int(lengths[i]) // seg))]
    idx = np.array([a for _, _, a in segs])[:, None] + np.arange(T)[None, :]
    lane = np.array([i for i, _, _ in segs])
    idx = np.minimum(idx, n - 1)  # past the end: the last inputs held (as run_loops pads)
    sub = LoopInputs(r[lane[:, None], idx], w[lane[:, None], idx], noise[lane[:, None], idx],
                     None if target is None else target[lane[:, None], idx])
    theta_start = np.where([a == 0 for _, _, a in segs], th0[lane], sub.r[:, 0])

    def per_segment(p):
        if np.shape(jax.tree.leaves(p)[0]) == (lanes,):
            return jax.tree.map(lambda v: np.asarray(v)[lane], p)
        return p

    ls = LoopSettings(dt=settings.dt, substeps=settings.substeps, age_substeps=settings.age_substeps,
                      noise=settings.noise, ideal_sensor=settings.ideal_sensor, adc=settings.adc,
                      sensors=settings.sensors, chunk=T)
    res = run_loops(law, per_segment(p_ctrl), per_segment(p_a), per_segment(p_b), sub, ls, theta0=theta_start)

    theta = np.empty((lanes, n))
    y = np.empty((lanes, n))
    u = np.empty((lanes, n))
    d_th, d_u = [], []
    last = {}
    for s, (i, k0, a) in enumerate(segs):
        k1 = min(k0 + seg, n)
        lo = k0 - a
        theta[i, k0:k1] = res.theta[s, lo:lo + k1 - k0]
        y[i, k0:k1] = res.y[s, lo:lo + k1 - k0]
        u[i, k0:k1] = res.u[s, lo:lo + k1 - k0]
        if k0 > 0:  # the last half of the warm-up against the segment before, at the same periods
            prev, (_, _, a_prev) = s - 1, segs[s - 1]
            half = np.arange(k0 - warm // 2, k0)
            d_th.append(res.theta[s, half - a] - res.theta[prev, half - a_prev])
            d_u.append(res.u[s, half - a] - res.u[prev, half - a_prev])
        last[i] = s
    for i in range(lanes):  # past a lane's length (lanes padded to the longest): its last values held
        k1 = int(lengths[i])
        theta[i, k1:], y[i, k1:], u[i, k1:] = theta[i, k1 - 1], y[i, k1 - 1], u[i, k1 - 1]
    dth = np.concatenate(d_th) if d_th else np.zeros(0)
    du = np.concatenate(d_u) if d_u else np.zeros(0)
    ends = np.array([last[i] for i in range(lanes)])
    law_state = jax.tree.map(lambda a: np.asarray(a)[ends], res.law_state)
    info = SplitInfo(seg * settings.dt, warm * settings.dt, len(segs), len(d_th),
                     float(np.degrees(np.max(np.abs(dth)))) if dth.size else 0.0,
                     float(np.degrees(np.sqrt(np.mean(dth ** 2)))) if dth.size else 0.0,
                     float(np.sqrt(np.mean(du ** 2))) if du.size else 0.0)
    return LoopResult(theta, y, u, law_state=law_state), info
