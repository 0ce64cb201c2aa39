"""Online identification of the whole identifiable set, limp-home edges included, for the running loop.

One algorithm, written once as pure functions on an array namespace ``xp`` (NumPy on the Pi,
``jax.numpy`` in the jitted, scanned and vmapped benchmark loop, :mod:`.online_jax`), with its
constants built once (:func:`build_constants`) and a thin stateful NumPy class
(:class:`OnlineEstimator`) for the Pi.  Both run the same functions, so they agree sample for sample
(a test checks it to round-off).

**The regression row** (modulating functions, :mod:`.regressors`; spec eq. 5–7 divided by K):

    y = wu·u = (J/K)·(w2·θ) + (K_fv/K)·(w1·θ) + (T_c/K)·sign(θ') + w0·T_s(θ; q)/K          (R1)

over a window of W = 2M+1 measured angles while the plate slides one way.  With the limp-home edges
q_a = θ_lh−, q_b = θ_lh+ in the parameter vector q (:data:`~mpc_throttle.model.params.IDENTIFIABLE`:
J/K, K_fv/K, T_c/K, m_lh−/K, m_lh+/K, k−/K, k+/K, θ_lh−, θ_lh+) the row is nonlinear in q: the
spring (spec eq. 6) is continuous and piecewise linear in θ with kinks at the edges, and its
derivatives with respect to the edges are

    θ < q_a:  ∂T_s/∂q_a = −k−          between: ∂T_s/∂q_a = k_lh·(θ − q_b)/(q_b − q_a),
                                                ∂T_s/∂q_b = −k_lh·(θ − q_a)/(q_b − q_a)
    θ > q_b:  ∂T_s/∂q_b = −k+          (k_lh = (m_lh+ + m_lh−)/(q_b − q_a), torques over K)

Every tip-out and fuel cut closes the plate through the band, so the kinks are seen in ordinary
driving.  Each accepted row is linearised at the current estimate (recursive Gauss–Newton, the
extended RLS of a prediction-error method): h(q) and H = ∂h/∂q.  The part of a row that does not
depend on q (the window, its filtered derivatives, the filtered duty, the gate) is formed per
sample (:func:`regression_row`) and applied by :func:`update_row`, so a loop may form a block's
rows first and apply them after the block (the block form of :mod:`.online_jax`, same numbers).
A Gauss–Newton step moves an edge correctly only while the kink does not pass a sample of the
window, so each row's edge step is capped at the window's mean sample spacing.

**Sensor age.**  The angle sampled at control instant k was converted τ = ``sensor_age_s`` earlier
(ADS1115 in continuous mode), so the duty is integrated against the kernel shifted by τ (exact for
ZOH; τ = 0 gives :class:`~.regressors.Kernel`'s ``wu``).  Without it the equation error of the
benchmark's loop is 3–4 times larger.

**Gates** (nothing changes when a row is refused: no forgetting, no covariance growth, so an hour
without excitation leaves the estimate and its uncertainty where they were):

1. motion: every ±span central difference over the buffer beyond ±ω_min with one sign (a stuck
   plate has any friction in [−T_c, T_c] and satisfies no regression).  A dropout that holds the
   angle is a plate at rest to this gate: it gives no rows at all;
2. end stops: the window stays ``stop_margin`` inside the travel;
3. innovation: z = e/√S with e = y − h(q) and S = s² + Hᵀ·R⁻¹·H (the innovation variance:
   equation noise plus parameter uncertainty).  Rows with |z| > ``innovation_gate`` are outliers
   (noise bursts, the jump at the end of a dropout) and refused; below that a Huber weight
   min(1, k/|z|) bounds each row's pull.  s is the *measured* equation-error scale, one per spring
   region of the row's window centre (below, inside, above the current band: inside it the steep
   band slope multiplies everything the rows leave out, and one scale would refuse the band's rows
   as outliers, measured 30 % at the true parameters, just where the edges are seen): it starts at
   σ_θ·‖(J/K)·w2 + (K_fv/K)·w1‖ from the angle noise σ_θ of the sensor chain and tracks the median
   of |z| over the moving rows (stochastic quantile tracking, log s += α·(1[|z| > 0.674] − ½)),
   which one outlier moves by α/2 whatever its size, so a burst neither enters the estimate nor
   widens the gate much;
4. a non-finite sample is a gap: the buffer restarts, and rows resume after a full buffer.

**RLS with regularised forgetting** (Gunnarsson 1996) in information form, R = P⁻¹ [1/unit²],
with the Huber weight w:

    R_k = λ·R_{k−1} + (1−λ)·R₀ + w·HHᵀ/s²,      q_k = q_{k−1} + R_k⁻¹·H·w·e/s²

R never falls below R₀ (the prior: ``prior_rel_std`` of each figure, ``prior_angle_std`` of the
edges), so unexcited directions cannot wind up.  After each row the edges are projected into the
travel with a band at least ``min_band`` wide.

**Uncertainty**: the sandwich covariance R⁻¹·(R₀ + G)·R⁻¹ (:func:`covariance`), G the forgotten
sum of g·gᵀ over publication blocks, g a block's score Σ w·H·e/s²: rows share their windows and
the model's leftovers are correlated over many rows, so R⁻¹ alone was 2–10 times too small.

**Publication** every ``publish_every_s``, if ``min_rows`` rows came in since the last offer:
figures whose variance (the sandwich's) fell below ``identified_ratio``·prior variance
(:func:`identified`: excitation per figure; an edge and the torque at it together, and only once
the spring slope beyond the edge is identified as well) move toward the estimate, the others
toward the prior (a figure the data no longer identify is not left where an earlier stretch put
it), each ``blend`` of the way (the estimate projected on the physical box), at most ``max_step``
relative (``max_angle_step`` for the edges) per offer.  The published uncertainty is the
sandwich's (:func:`std`); a figure not identified keeps the prior's value and says so
(:func:`identified`).  Published parameters keep the prior's K and end stops
(``ThrottleParams.with_vector``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from mpc_throttle.model.params import IDENTIFIABLE, ThrottleParams
from mpc_throttle.model.timing import CONTROL_PERIOD_S

from .regressors import NAMES, Kernel

__all__ = ["OnlineSettings", "OnlineConstants", "OnlineState", "Row", "build_constants", "init_state",
           "shift", "regression_row", "linearise", "count_rejected", "update_row", "close_block", "step",
           "estimate", "covariance", "std", "identified", "shifted_duty_weights",
           "OnlineEstimator", "OnlineError", "prior_vector", "default_angle_noise", "FIGURES"]

#: The order of the estimate vector q (alias of ``mpc_throttle.model.params.IDENTIFIABLE``).
FIGURES = IDENTIFIABLE
_NP = len(NAMES)  # the seven K-normalised torque figures
_NQ = len(FIGURES)
_IA, _IB = _NQ - 2, _NQ - 1  # indices of θ_lh− and θ_lh+ in q
_Z_MEDIAN = 0.6744897501960817  # median of |z| for z ~ N(0, 1)


class OnlineError(ValueError):
    """Bad settings or inputs for the online estimator."""


def default_angle_noise() -> float:
    """σ [rad] of the measured angle with the default sensor chain (two potentiometers averaged,
    each read by an ADS1115 at 860 SPS: noise and quantisation LSB²/12)."""
    from mpc_throttle.model.sensors import ADS1115, DEFAULT_SENSORS

    adc = ADS1115()
    g = abs(DEFAULT_SENSORS.first.gain_V_per_rad)
    per_sensor = math.sqrt(adc.noise_V**2 + adc.lsb_V**2 / 12.0) / g
    return per_sensor / math.sqrt(2.0)


@dataclass(frozen=True)
class OnlineSettings:
    """Settings of the online estimator (SI units; torques over K in %).

    Attributes:
        dt: sample period [s] of the loop feeding the estimator.
        M: kernel half-width [samples]; a row lags the data by M + span samples.
        forgetting: λ per accepted row [-]; memory ≈ 1/(1−λ) rows (2·10⁴ rows ≈ a WLTC's worth).
        prior_rel_std: prior standard deviation of each torque figure relative to its value [-].
        prior_angle_std: prior standard deviation of each limp-home edge [rad].
        omega_min: speed [rad/s] above which the plate counts as moving.
        angle_noise: σ of the measured angle [rad]; None = the default sensor chain
            (:func:`default_angle_noise`).  Sets the initial equation-error scale only.
        sensor_age_s: age of the angle sample at the control instant [s], at most (span − 1)·dt
            (span = max(2, M//2): 4 ms at the defaults).  0 = sampled at the instant (the Pi loop's
            simulated hardware, the identification experiments); an ADS1115 read in continuous mode
            at 860 SPS is ~1/860 s old, the benchmark loop's sample 1.2 ms.
        huber_k: Huber threshold on |z| [-] (2: 95 %+ efficiency on Gaussian rows).
        scale_rate: α of the log-scale quantile tracking per moving row [-].
        stop_margin: rows within this of an end stop are skipped [rad].
        min_band: narrowest limp-home band the estimate may take [rad].
        publish_every_s: time [s] between parameter offers.
        blend: fraction of the way to the estimate a published figure moves per offer [-].
        max_step: largest relative change of a published torque figure per offer [-].
        max_angle_step: largest change of a published limp-home edge per offer [rad].
        identified_ratio: a figure is published once its variance < ratio·prior variance [-].
        min_rows: accepted rows needed since the last offer before a new one is made.
    """

    dt: float = CONTROL_PERIOD_S
    M: int = 6
    forgetting: float = 0.99995
    prior_rel_std: float = 0.5
    prior_angle_std: float = math.radians(2.0)
    omega_min: float = 0.03
    angle_noise: float | None = None
    sensor_age_s: float = 0.0
    innovation_gate: float = 5.0
    huber_k: float = 2.0
    scale_rate: float = 0.002
    stop_margin: float = math.radians(0.3)
    min_band: float = math.radians(0.5)
    publish_every_s: float = 0.5
    blend: float = 0.3
    max_step: float = 0.1
    max_angle_step: float = math.radians(0.2)
    identified_ratio: float = 0.05
    min_rows: int = 20

    def __post_init__(self) -> None:
        def fin(x):
            return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

        checks = {
            "dt": fin(self.dt) and self.dt > 0, "M": isinstance(self.M, int) and self.M >= 3,
            "forgetting": fin(self.forgetting) and 0.0 < self.forgetting <= 1.0,
            "prior_rel_std": fin(self.prior_rel_std) and self.prior_rel_std > 0,
            "prior_angle_std": fin(self.prior_angle_std) and self.prior_angle_std > 0,
            "omega_min": fin(self.omega_min) and self.omega_min > 0,
            "angle_noise": self.angle_noise is None or (fin(self.angle_noise) and self.angle_noise > 0),
            "sensor_age_s": fin(self.sensor_age_s) and self.sensor_age_s >= 0.0,
            "innovation_gate": isinstance(self.innovation_gate, (int, float)) and self.innovation_gate > 1.0,
            "huber_k": fin(self.huber_k) and self.huber_k > 0,
            "scale_rate": fin(self.scale_rate) and 0.0 <= self.scale_rate < 1.0,
            "stop_margin": fin(self.stop_margin) and self.stop_margin >= 0,
            "min_band": fin(self.min_band) and self.min_band > 0,
            "publish_every_s": fin(self.publish_every_s) and self.publish_every_s > 0,
            "blend": fin(self.blend) and 0.0 < self.blend <= 1.0,
            "max_step": fin(self.max_step) and self.max_step > 0,
            "max_angle_step": fin(self.max_angle_step) and self.max_angle_step > 0,
            "identified_ratio": fin(self.identified_ratio) and 0.0 < self.identified_ratio <= 1.0,
            "min_rows": isinstance(self.min_rows, int) and self.min_rows >= 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise OnlineError(f"invalid online settings {bad}: see OnlineSettings' docstring for the ranges")


def prior_vector(p: ThrottleParams) -> np.ndarray:
    """The seven K-normalised torque figures of ``p`` (order :data:`~.regressors.NAMES`)."""
    return np.asarray(p.to_vector(NAMES), dtype=float)


class OnlineConstants(NamedTuple):
    """Everything the pure functions need that does not change while running (built once)."""

    M: int
    W: int
    span: int
    nbuf: int
    publish_every: int
    w0: np.ndarray
    w1: np.ndarray
    w2: np.ndarray
    wu: np.ndarray  # (span + W,): duties at buffer indices 0 … span+W−1 (sensor age shift)
    d_scale: float
    omega_min: float
    stop_lo: float
    stop_hi: float
    edge_lo: float
    edge_hi: float
    min_band: float
    R0: np.ndarray  # (9, 9) prior information
    P0diag: np.ndarray  # (9,) prior variances
    q0: np.ndarray  # (9,) prior
    lower: np.ndarray  # (9,) read-out box
    upper: np.ndarray
    step_limit_abs: np.ndarray  # (9,) absolute per-offer limit (angles), 0 for the torque figures
    log_s0: float
    lam: float
    innovation_gate: float
    huber: float
    alpha: float
    blend: float
    max_step: float
    identified_ratio: float
    min_rows: int
    prior: ThrottleParams


class OnlineState(NamedTuple):
    """State of the online estimator (arrays; a pytree under JAX).

    Attributes:
        theta: the last ``nbuf`` measured angles [rad], oldest first.  u: the duties [%] applied
            from those samples on.  count: valid samples in the buffer since the last gap.
        q: the estimate (order :data:`FIGURES`), unprojected torque figures.  R: information
            matrix (9×9).
        log_s: log of the measured equation-error scale s [%] of rows below, inside and above the
            limp-home band (3,).
        rows: accepted rows.  rejected: full-buffer samples the motion/stop gate refused.
        outliers: moving rows the innovation gate refused.  gaps: non-finite samples.
        rows_at_publish: ``rows`` at the last offer that had enough data.
        since_publish: samples since the last publication instant.
        published: the figures last published (the prior's at first).
        g: the score Σ w·H·e/s² of the rows accepted since the last publication instant (9,).
        G: Σ over past publication blocks of g·gᵀ, forgotten as R is (9×9): the measured
            covariance of the scores, for the sandwich covariance (:func:`covariance`).
    """

    theta: Any
    u: Any
    count: Any
    q: Any
    R: Any
    log_s: Any
    rows: Any
    rejected: Any
    outliers: Any
    gaps: Any
    rows_at_publish: Any
    since_publish: Any
    published: Any
    g: Any
    G: Any


class Row(NamedTuple):
    """What a sample contributes, independent of the estimate: the window of angles ``w`` [rad]
    (W,), its filtered second and first derivatives ``a2`` = w2·w, ``a1`` = w1·w, the sliding
    direction ``sign``, the filtered duty ``y`` [%], and ``ok``: it passed the motion and stop gates
    (and the buffer holds W + 2·span valid samples).  :func:`update_row` linearises it at the
    current estimate."""

    w: Any
    a2: Any
    a1: Any
    sign: Any
    y: Any
    ok: Any


def shifted_duty_weights(M: int, dt: float, tau: float, before: int = 1) -> np.ndarray:
    """ZOH duty weights of the kernel (1 − (s/T)²)⁴, T = (M+1)·dt, against angles sampled τ early.

    The angle at buffer index j is θ(t_j − τ); the duty of index i acts over [t_i, t_i + dt), i.e.
    at lags (l_i − τ − dt, l_i − τ] of the window centred on the angle sample's time.  Indices
    −before … 2M relative to the window (W + before weights); the kernel's support is covered for
    τ ≤ (before − 1)·dt.
    """
    T = (M + 1) * dt
    xg, wg = np.polynomial.legendre.leggauss(8)

    def g(x):
        z = 1.0 - (x / T) ** 2
        return np.where(np.abs(x) < T, z**4, 0.0)

    idx = np.arange(-before, 2 * M + 1)
    lag = (M - idx) * dt - tau  # upper end of each duty's lag interval
    wu = np.empty(idx.size)
    for j, b in enumerate(lag):
        a = max(b - dt, -T)
        bb = min(b, T)
        if bb <= a:
            wu[j] = 0.0
            continue
        x = 0.5 * (bb - a) * xg + 0.5 * (a + bb)
        wu[j] = 0.5 * (bb - a) * float(np.dot(wg, g(x)))
    return wu / wu.sum()


def build_constants(prior: ThrottleParams, settings: OnlineSettings = OnlineSettings()) -> OnlineConstants:
    """The estimator's constants for one prior throttle (scalar fields) and settings."""
    if not isinstance(prior, ThrottleParams):
        raise OnlineError(f"prior must be a ThrottleParams, got {type(prior).__name__}")
    if prior.batch_shape != ():
        raise OnlineError(f"prior must be one throttle (scalar fields), got a batch of shape {prior.batch_shape}: "
                          "build one estimator per prior, or vmap over lanes that share it")
    if not isinstance(settings, OnlineSettings):
        raise OnlineError(f"settings must be an OnlineSettings, got {type(settings).__name__}")
    s = settings
    ker = Kernel.make(s.M, s.dt)
    W = ker.width
    sp = max(2, s.M // 2)
    q0 = np.asarray(prior.to_vector(FIGURES), dtype=float)
    scale = np.r_[np.maximum(np.abs(q0[:_NP]), 1e-3) * s.prior_rel_std, s.prior_angle_std, s.prior_angle_std]
    R0 = np.diag(1.0 / scale**2)
    age = float(s.sensor_age_s)
    if age > (sp - 1) * s.dt * (1 + 1e-12):
        raise OnlineError(f"sensor_age_s = {age * 1e3:.3f} ms exceeds (span − 1)·dt = {(sp - 1) * s.dt * 1e3:.3f} ms, "
                          "the duty history the buffer keeps; raise M or shorten the sensor path")
    th_min, th_max = float(prior.theta_min), float(prior.theta_max)
    noise = default_angle_noise() if s.angle_noise is None else float(s.angle_noise)
    a = q0[0] * ker.w2 + q0[1] * ker.w1
    sigma_e0 = noise * float(np.linalg.norm(a))
    lower = np.r_[1e-6, 1e-6, np.zeros(_NP - 2), th_min + s.stop_margin, th_min + s.stop_margin + s.min_band]
    upper = np.r_[np.full(_NP, np.inf), th_max - s.stop_margin - s.min_band, th_max - s.stop_margin]
    step_abs = np.r_[np.zeros(_NP), s.max_angle_step, s.max_angle_step]
    return OnlineConstants(
        M=s.M, W=W, span=sp, nbuf=W + 2 * sp, publish_every=max(int(round(s.publish_every_s / s.dt)), 1),
        w0=ker.w0, w1=ker.w1, w2=ker.w2, wu=shifted_duty_weights(s.M, s.dt, age, before=sp), d_scale=2 * sp * s.dt,
        omega_min=s.omega_min, stop_lo=th_min + s.stop_margin, stop_hi=th_max - s.stop_margin,
        edge_lo=float(lower[_IA]), edge_hi=float(upper[_IB]), min_band=s.min_band, R0=R0,
        P0diag=np.diag(np.linalg.inv(R0)).copy(), q0=q0, lower=lower, upper=upper, step_limit_abs=step_abs,
        log_s0=math.log(sigma_e0), lam=s.forgetting, innovation_gate=float(s.innovation_gate), huber=s.huber_k,
        alpha=s.scale_rate,
        blend=s.blend, max_step=s.max_step, identified_ratio=s.identified_ratio, min_rows=s.min_rows,
        prior=prior,
    )


# ---------------------------------------------------------------------------------- pure functions
def init_state(c: OnlineConstants, xp: Any = np) -> OnlineState:
    """The state at the prior (empty buffer)."""
    i64 = xp.int64
    zero = xp.asarray(0, dtype=i64)
    return OnlineState(
        theta=xp.zeros(c.nbuf), u=xp.zeros(c.nbuf), count=zero, q=xp.asarray(c.q0),
        R=xp.asarray(c.R0), log_s=xp.full(3, c.log_s0),  rows=zero, rejected=zero, outliers=zero, gaps=zero,
        rows_at_publish=zero, since_publish=zero, published=xp.asarray(c.q0),
        g=xp.zeros(_NQ), G=xp.zeros((_NQ, _NQ)),
    )


def shift(c: OnlineConstants, st: OnlineState, u: Any, theta: Any, xp: Any = np) -> OnlineState:
    """Take the duty u [%] applied from this sample on and the angle θ [rad] measured now.

    A non-finite sample is a gap: the buffer is not shifted and its count restarts, so no row
    spans the gap.  The publication clock runs on regardless.
    """
    u = xp.asarray(u, dtype=float)
    theta = xp.asarray(theta, dtype=float)
    finite = xp.isfinite(u) & xp.isfinite(theta)
    th = xp.where(finite, xp.concatenate([st.theta[1:], xp.where(finite, theta, 0.0)[None]]), st.theta)
    uu = xp.where(finite, xp.concatenate([st.u[1:], xp.where(finite, u, 0.0)[None]]), st.u)
    count = xp.where(finite, st.count + 1, 0)
    return st._replace(theta=th, u=uu, count=count, gaps=st.gaps + (~finite).astype(st.gaps.dtype),
                       since_publish=st.since_publish + 1)


def _spring(w: Any, q: Any, xp: Any) -> tuple[Any, Any]:
    """T_s/K at the angles w [rad] and its derivatives by (m−, m+, k−, k+, q_a, q_b), shape (W, 6)."""
    mm, mp, km, kp, a, b = q[3], q[4], q[5], q[6], q[_IA], q[_IB]
    width = b - a
    lo = w < a
    up = w > b
    mid = ~(lo | up)
    sfrac = (w - a) / width
    klh = (mp + mm) / width
    zero = xp.zeros_like(w)
    cols = xp.stack([
        xp.where(mid, -1.0 + sfrac, xp.where(lo, -1.0, 0.0)),
        xp.where(mid, sfrac, xp.where(up, 1.0, 0.0)),
        xp.where(lo, w - a, zero),
        xp.where(up, w - b, zero),
        xp.where(lo, -km, xp.where(mid, klh * (w - b) / width, 0.0)),
        xp.where(up, -kp, xp.where(mid, -klh * (w - a) / width, 0.0)),
    ], axis=-1)
    ts = cols[:, 0] * mm + cols[:, 1] * mp + cols[:, 2] * km + cols[:, 3] * kp
    return ts, cols


def regression_row(c: OnlineConstants, st: OnlineState, xp: Any = np) -> Row:
    """The row of the sample M + span back, with its motion/stop gate."""
    sp, W = c.span, c.W
    th = st.theta
    d = (th[2 * sp:] - th[:-2 * sp]) / c.d_scale
    pos = xp.min(d) > c.omega_min
    neg = xp.max(d) < -c.omega_min
    w = th[sp: sp + W]
    clear = (xp.min(w) > c.stop_lo) & (xp.max(w) < c.stop_hi)
    sign = xp.where(pos, 1.0, -1.0)
    y = c.wu @ st.u[: sp + W]
    return Row(w, c.w2 @ w, c.w1 @ w, sign, y, (pos | neg) & clear & (st.count >= c.nbuf))


def linearise(c: OnlineConstants, row: Row, q: Any, xp: Any = np) -> tuple[Any, Any]:
    """(h, H): the row's model output h(q) [%] and its gradient H = ∂h/∂q (order :data:`FIGURES`)."""
    ts, cols = _spring(row.w, q, xp)
    H = xp.concatenate([xp.stack([row.a2, row.a1, row.sign]), c.w0 @ cols])
    h = q[0] * row.a2 + q[1] * row.a1 + q[2] * row.sign + c.w0 @ ts
    return h, H


def update_row(c: OnlineConstants, st: OnlineState, row: Row, xp: Any = np) -> OnlineState:
    """The innovation gate, the scale tracking and the RLS step for one row (no-op unless ``row.ok``)."""
    ok = row.ok
    h, H = linearise(c, row, st.q, xp)
    # the region of the row (window centre against the current edges): its own error scale
    centre = c.w0 @ row.w
    region = xp.where(centre < st.q[_IA], 0, xp.where(centre > st.q[_IB], 2, 1))
    onehot = xp.arange(3) == region
    log_s_row = xp.sum(xp.where(onehot, st.log_s, 0.0))
    s2 = xp.exp(2.0 * log_s_row)
    e = row.y - h
    S = s2 + H @ xp.linalg.solve(st.R, H)
    az = xp.abs(e) / xp.sqrt(S)
    inlier = ok & (az <= c.innovation_gate)
    w = xp.where(inlier, xp.minimum(1.0, c.huber / xp.maximum(az, 1e-300)), 0.0)
    R = xp.where(inlier, c.lam * st.R + (1.0 - c.lam) * c.R0 + (w / s2) * xp.outer(H, H), st.R)
    score = H * (w * e / s2)
    dq = xp.linalg.solve(R, score)
    # A Gauss–Newton step in an edge is valid while the kink does not pass a sample of the window:
    # cap it at the window's mean sample spacing.
    cap = xp.abs(row.w[-1] - row.w[0]) / (c.W - 1)
    dq = xp.concatenate([dq[:_IA], xp.clip(dq[_IA:], -cap, cap)])
    q = xp.where(inlier, st.q + dq, st.q)
    a = xp.clip(q[_IA], c.edge_lo, c.edge_hi - c.min_band)
    b = xp.clip(q[_IB], a + c.min_band, c.edge_hi)
    q = xp.concatenate([q[:_IA], xp.stack([a, b])])
    log_s = st.log_s + xp.where(ok & onehot, c.alpha * (xp.where(az > _Z_MEDIAN, 1.0, 0.0) - 0.5), 0.0)
    i64 = st.rows.dtype
    return st._replace(q=q, R=R, log_s=log_s, rows=st.rows + inlier.astype(i64),
                       outliers=st.outliers + (ok & ~inlier).astype(i64),
                       g=st.g + xp.where(inlier, score, 0.0), G=xp.where(inlier, c.lam * st.G, st.G))


def count_rejected(c: OnlineConstants, st: OnlineState, row: Row) -> OnlineState:
    """Count a full-buffer sample whose row the motion/stop gate refused."""
    full = st.count >= c.nbuf
    return st._replace(rejected=st.rejected + (full & ~row.ok).astype(st.rejected.dtype))


def identified(c: OnlineConstants, st: OnlineState, xp: Any = np) -> Any:
    """Which figures the data identify (order :data:`FIGURES`, booleans): those whose variance
    (:func:`covariance`) fell below ``identified_ratio``·prior variance, the edges with their rule.

    A kink is located by the slopes on both of its sides: an edge and the torque at it (which
    slides with the edge along the band's line: rows inside the band see only their combination)
    count as identified together, and only once the slope beyond the edge (k∓/K) is identified too.
    Measured on closed-loop WLTC data (docs/identification.md): where k−/K is not identified, a
    lower edge whose own variance is small is still often wrong (the plate idles at that edge).
    Only identified figures are published; the others keep the prior's value.
    """
    var = xp.diag(covariance(c, st, xp))
    ok = var < c.identified_ratio * c.P0diag
    lo = ok[3] & ok[_IA] & ok[5]
    hi = ok[4] & ok[_IB] & ok[6]
    return xp.stack([ok[0], ok[1], ok[2], lo, hi, ok[5], ok[6], lo, hi])


def close_block(c: OnlineConstants, st: OnlineState, xp: Any = np) -> tuple[OnlineState, Any]:
    """The publication instant: the offer (see the module docstring) and a restarted clock.
    Returns (state, published now)."""
    st = st._replace(G=st.G + xp.outer(st.g, st.g), g=xp.zeros_like(st.g))
    enough = st.rows - st.rows_at_publish >= c.min_rows
    ok = identified(c, st, xp)
    pub = st.published
    # what the data do not identify (any more) heads back to the prior: a published figure is the
    # identified estimate or the prior, never a value left from a stretch the data later disown
    target = xp.where(ok, xp.clip(st.q, c.lower, c.upper), c.q0)
    limit = xp.where(c.step_limit_abs > 0, c.step_limit_abs, c.max_step * xp.maximum(xp.abs(pub), 1e-6))
    new = pub + xp.clip(c.blend * (target - pub), -limit, limit)
    band_ok = new[_IB] - new[_IA] >= c.min_band * (1.0 - 1e-9)
    new = xp.where(band_ok, new, xp.concatenate([new[:_IA], pub[_IA:]]))
    same = xp.all(xp.abs(new - pub) <= 1e-9 * xp.abs(pub))
    publish = enough & xp.any(ok) & ~same
    return st._replace(
        published=xp.where(publish, new, pub), rows_at_publish=xp.where(enough, st.rows, st.rows_at_publish),
        since_publish=xp.zeros_like(st.since_publish)), publish


def step(c: OnlineConstants, st: OnlineState, u: Any, theta: Any, xp: Any = np) -> tuple[OnlineState, Any]:
    """One sample as pure function (every branch evaluated; the NumPy class skips the no-ops).

    Returns (state, published now).
    """
    st = shift(c, st, u, theta, xp)
    row = regression_row(c, st, xp)
    st = update_row(c, count_rejected(c, st, row), row, xp)
    due = st.since_publish >= c.publish_every
    closed, publish = close_block(c, st, xp)
    st = type(st)(*(xp.where(due, a, b) for a, b in zip(closed, st)))
    return st, due & publish


def estimate(c: OnlineConstants, st: OnlineState, xp: Any = np) -> Any:
    """The current (unblended) estimate projected onto the physical box, order :data:`FIGURES`."""
    return xp.clip(st.q, c.lower, c.upper)


def covariance(c: OnlineConstants, st: OnlineState, xp: Any = np) -> Any:
    """The sandwich covariance of the estimate, R⁻¹·(R₀ + G)·R⁻¹ (order :data:`FIGURES`).

    R⁻¹ alone is the covariance only if the rows' errors are independent with the measured scale s.
    They are not: neighbouring rows share most of their window, and what the model leaves out
    (quantisation, the exact plant's stiction events, a slowly varying torque) is correlated over
    many rows.  The scores of whole publication blocks (0.5 s, many correlation lengths of the
    window) are nearly independent, so their measured spread G = Σ g·gᵀ replaces the data part of
    R in the middle of the sandwich (batch means; Huber–White with blocks), forgotten as R is.  With
    independent rows of scale s, E[G] is that data part and the sandwich is R⁻¹; the prior keeps its
    own information R₀ (regularised forgetting holds R − R₀ to the data).
    """
    Ri = xp.linalg.inv(st.R)
    return Ri @ (c.R0 + st.G) @ Ri


def std(c: OnlineConstants, st: OnlineState, xp: Any = np) -> Any:
    """Standard deviations of the estimate, sqrt(diag(:func:`covariance`)), order :data:`FIGURES`."""
    return xp.sqrt(xp.diag(covariance(c, st, xp)))


def params_of(c: OnlineConstants, v: Any) -> ThrottleParams:
    """The prior with the figures of ``v`` (order :data:`FIGURES`): K and end stops kept."""
    return c.prior.with_vector(v, FIGURES)


# ---------------------------------------------------------------------------------- the Pi's class
class OnlineEstimator:
    """Stateful NumPy wrapper for a loop: ``params = est.update(u, theta)`` once per sample.

    Args:
        prior: the parameters to start from (its K and end stops are kept).
        settings: :class:`OnlineSettings`.

    ``update`` returns a new :class:`ThrottleParams` when one is offered (every ``publish_every_s``
    at most, and only with enough informative data), otherwise ``None``.  It runs the pure
    functions of this module with NumPy and skips the ones that would change nothing (a refused
    row, a sample between publications), so its numbers are those of :func:`step`.
    """

    def __init__(self, prior: ThrottleParams, settings: OnlineSettings = OnlineSettings()):
        self.settings = settings
        self.prior = prior
        self.constants = build_constants(prior, settings)
        self.state = init_state(self.constants, np)

    def update(self, u: float, theta: float) -> ThrottleParams | None:
        """Take the duty u [%] applied from this sample on and the angle θ [rad] measured now."""
        c = self.constants
        st = self._shift(float(u), float(theta))
        if st.count >= c.nbuf:
            if self._moving(st.theta):
                row = regression_row(c, st, np)
                if row.ok:
                    st = update_row(c, st, row, np)
                else:
                    st = st._replace(rejected=st.rejected + 1)
            else:
                st = st._replace(rejected=st.rejected + 1)
        out = None
        if st.since_publish >= c.publish_every:
            st, publish = close_block(c, st, np)
            if publish:
                out = params_of(c, st.published)
        self.state = st
        return out

    def _moving(self, th: np.ndarray) -> bool:
        """The motion gate of :func:`regression_row` alone (the same comparisons): most samples of a
        drive fail it, and they need no row."""
        c = self.constants
        d = (th[2 * c.span:] - th[:-2 * c.span]) / c.d_scale
        return bool(d.min() > c.omega_min or d.max() < -c.omega_min)

    def _shift(self, u: float, theta: float) -> OnlineState:
        """:func:`shift` in place (no arithmetic: the same values, without the array copies)."""
        st = self.state
        if not (math.isfinite(u) and math.isfinite(theta)):
            return st._replace(count=np.int64(0), gaps=st.gaps + 1, since_publish=st.since_publish + 1)
        th, uu = st.theta, st.u
        th[:-1] = th[1:]
        uu[:-1] = uu[1:]
        th[-1] = theta
        uu[-1] = u
        return st._replace(count=st.count + 1, since_publish=st.since_publish + 1)

    @property
    def estimate(self) -> dict[str, float]:
        """The current (unblended) estimate, figure name → value (order :data:`FIGURES`)."""
        return dict(zip(FIGURES, (float(x) for x in estimate(self.constants, self.state, np))))

    @property
    def std(self) -> dict[str, float]:
        """Standard deviations of the estimate (the measured equation-error scale inside)."""
        return dict(zip(FIGURES, (float(x) for x in std(self.constants, self.state, np))))

    @property
    def excitation(self) -> dict[str, float]:
        """Prior variance / current variance per figure [-]: 1 = nothing learnt; a figure is
        published once this exceeds 1/identified_ratio (20 by default)."""
        var = np.diag(covariance(self.constants, self.state, np))
        return dict(zip(FIGURES, (float(v) for v in self.constants.P0diag / var)))

    @property
    def identified(self) -> dict[str, bool]:
        """Figure name → identified by the data so far (:func:`identified`); the others are not
        published (the prior's value is kept)."""
        return dict(zip(FIGURES, (bool(v) for v in identified(self.constants, self.state, np))))

    @property
    def published(self) -> ThrottleParams:
        """The parameters last offered (the prior before the first offer)."""
        return params_of(self.constants, self.state.published)

    @property
    def rows(self) -> int:
        """Accepted regression rows so far."""
        return int(self.state.rows)

    @property
    def outliers(self) -> int:
        """Moving rows the innovation gate refused."""
        return int(self.state.outliers)

    @property
    def rejected(self) -> int:
        """Full-buffer samples the motion/stop gate refused."""
        return int(self.state.rejected)

    @property
    def noise_scale(self) -> tuple[float, float, float]:
        """The measured equation-error scales s [%] below, inside and above the limp-home band."""
        return tuple(float(v) for v in np.exp(self.state.log_s))
