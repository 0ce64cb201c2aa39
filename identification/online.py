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
window, so each row's edge step is capped at the window's mean sample spacing.  An edge further
off than that is found by the global kink search (:func:`kink_search`): the moving rows near each
edge are buffered before the innovation gate, and where the gate refuses too many of them the
rows' robust loss is profiled over candidate edge angles (linear least squares in the torque
figures for each) and the edge re-centred at the minimum; the gate then judges the rows around
the re-centred model.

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
the model's leftovers are correlated over many rows, so R⁻¹ alone was 2–10 times too small; plus
the loss's systematic share b·bᵀ, b = R⁻¹·d the step plain least squares would take on the same
rows (the skewed row errors bias the Huber estimate by about as much).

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
           "search_due", "judged", "kink_search",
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
        kink_rows: moving rows kept per limp-home edge for the kink search (:func:`kink_search`).
        kink_range: the search looks for each edge within ± this of its current estimate [rad]
            (3°: twice the spread of the limp-home edges between units and with age,
            ±1.5° around the nominal in :mod:`mpc_throttle.model.fleet`).
        kink_step: the coarse grid of the search [rad]; the fine grid is a tenth of it.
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
    kink_rows: int = 256
    kink_range: float = math.radians(3.0)
    kink_step: float = math.radians(0.25)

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
            "kink_rows": isinstance(self.kink_rows, int) and self.kink_rows >= 16,
            "kink_range": fin(self.kink_range) and self.kink_range > 0,
            "kink_step": fin(self.kink_step) and 0 < self.kink_step <= self.kink_range,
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
    kink_rows: int
    kink_range: float
    kink_coarse: np.ndarray  # offsets [rad] of the coarse grid around the current edge (0 included)
    kink_fine: np.ndarray  # offsets [rad] of the fine grid around the coarse minimum (0 included)
    kink_gain: float  # robust-loss decrease a re-centred edge must bring [-]
    kink_trigger: int  # new rows in an edge's buffer that start a search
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
        kb_w, kb_a2, kb_a1, kb_sign, kb_y: the kink search's buffers (one per edge, lower first:
            (2, kink_rows, W) and (2, kink_rows)), the last moving rows near each edge, taken before
            the innovation gate.  kb_n: rows ever put in each (2,); kb_new: since the last judgement,
            kb_out: of those, the ones the innovation gate refused; recentred: searches that moved
            the edge (2,).
        d: Σ w_LS·H·e/s² − Σ w·H·e/s² over the accepted rows (w_LS = 1), forgotten as R is (9,):
            the score the Huber weights took away; R⁻¹·d is how far plain least squares on the
            same rows would move the estimate (:func:`covariance`).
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
    d: Any
    kb_w: Any
    kb_a2: Any
    kb_a1: Any
    kb_sign: Any
    kb_y: Any
    kb_n: Any
    kb_new: Any
    kb_out: Any
    recentred: Any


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
    nc = int(math.floor(s.kink_range / s.kink_step + 1e-9))
    coarse = s.kink_step * np.arange(-nc, nc + 1, dtype=float)
    fine = 0.1 * s.kink_step * np.arange(-10, 11, dtype=float)
    return OnlineConstants(
        M=s.M, W=W, span=sp, nbuf=W + 2 * sp, publish_every=max(int(round(s.publish_every_s / s.dt)), 1),
        w0=ker.w0, w1=ker.w1, w2=ker.w2, wu=shifted_duty_weights(s.M, s.dt, age, before=sp), d_scale=2 * sp * s.dt,
        omega_min=s.omega_min, stop_lo=th_min + s.stop_margin, stop_hi=th_max - s.stop_margin,
        edge_lo=float(lower[_IA]), edge_hi=float(upper[_IB]), min_band=s.min_band, R0=R0,
        P0diag=np.diag(np.linalg.inv(R0)).copy(), q0=q0, lower=lower, upper=upper, step_limit_abs=step_abs,
        log_s0=math.log(sigma_e0), lam=s.forgetting, innovation_gate=float(s.innovation_gate), huber=s.huber_k,
        alpha=s.scale_rate,
        blend=s.blend, max_step=s.max_step, identified_ratio=s.identified_ratio, min_rows=s.min_rows,
        kink_rows=s.kink_rows, kink_range=s.kink_range, kink_coarse=coarse, kink_fine=fine,
        kink_gain=0.5 * float(s.innovation_gate) ** 2 * W, kink_trigger=s.kink_rows // 2,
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
        g=xp.zeros(_NQ), G=xp.zeros((_NQ, _NQ)), d=xp.zeros(_NQ),
        kb_w=xp.zeros((2, c.kink_rows, c.W)), kb_a2=xp.zeros((2, c.kink_rows)), kb_a1=xp.zeros((2, c.kink_rows)),
        kb_sign=xp.zeros((2, c.kink_rows)), kb_y=xp.zeros((2, c.kink_rows)), kb_n=xp.zeros(2, dtype=i64),
        kb_new=xp.zeros(2, dtype=i64), kb_out=xp.zeros(2, dtype=i64),
        recentred=xp.zeros(2, dtype=i64),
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
    # the kink search's buffers take the moving row before the innovation gate judges it
    near = ok & (xp.abs(centre - st.q[_IA:]) <= c.kink_range)  # (2,): lower, upper edge
    slot = (xp.arange(c.kink_rows) == (st.kb_n % c.kink_rows)[:, None]) & near[:, None]  # (2, NR)
    return st._replace(q=q, R=R, log_s=log_s, rows=st.rows + inlier.astype(i64),
                       outliers=st.outliers + (ok & ~inlier).astype(i64),
                       g=st.g + xp.where(inlier, score, 0.0), G=xp.where(inlier, c.lam * st.G, st.G),
                       d=xp.where(inlier, c.lam * st.d + H * ((1.0 - w) * e / s2), st.d),
                       kb_w=xp.where(slot[..., None], row.w, st.kb_w), kb_a2=xp.where(slot, row.a2, st.kb_a2),
                       kb_a1=xp.where(slot, row.a1, st.kb_a1), kb_sign=xp.where(slot, row.sign, st.kb_sign),
                       kb_y=xp.where(slot, row.y, st.kb_y), kb_n=st.kb_n + near.astype(i64),
                       kb_new=st.kb_new + near.astype(i64), kb_out=st.kb_out + (near & ~inlier).astype(i64))


# the figures each edge's search moves: (torque at the edge, spring slope beyond it, edge), q indices
_SIDES = ((3, 5, _IA), (4, 6, _IB))


def search_due(c: OnlineConstants, st: OnlineState, xp: Any = np) -> Any:
    """Which edges (2,) need a search: their buffer took ``kink_trigger`` new rows since the last
    judgement and the innovation gate refused more than twice the share of them that it refused of
    all the drive's moving rows (a model that fits its edge's rows needs no search; the drive's
    share measures the rows' own tails: braking, bursts)."""
    drive = st.outliers * st.kb_new  # kb_out / kb_new > 2·outliers / (rows + outliers), no division
    return (st.kb_new >= c.kink_trigger) & (st.kb_out * (st.rows + st.outliers) > 2 * drive)


def judged(c: OnlineConstants, st: OnlineState, xp: Any = np) -> OnlineState:
    """Restart the counts of the edges judged at this publication instant (searched or not)."""
    done = st.kb_new >= c.kink_trigger
    return st._replace(kb_new=xp.where(done, 0, st.kb_new), kb_out=xp.where(done, 0, st.kb_out))


def _profile(c: OnlineConstants, st: OnlineState, e: int, cand: Any, A0: Any, s: Any, xp: Any):
    """The robust profile of edge ``e`` (0 lower, 1 upper) at the candidate angles ``cand`` (Nc,).

    For each candidate the row model (R1) is linear in the seven torque figures p; they are solved
    by Huber IRLS (three reweightings from the current estimate) on the edge's buffered rows, with
    the current information ``A0`` about p as a Gaussian penalty around the current estimate.
    Returns (objective (Nc,), p (Nc, 7), residuals (Nc, NR) [%], the rows' mask (NR,)).
    """
    mask = (xp.arange(c.kink_rows) < st.kb_n[e]).astype(float)
    w = st.kb_w[e][None]  # (1, NR, W)
    a = cand[:, None, None] if e == 0 else st.q[_IA]
    b = st.q[_IB] if e == 0 else cand[:, None, None]
    lo, up = w < a, w > b
    mid = ~(lo | up)
    sfrac = (w - a) / (b - a)
    cols = [xp.where(mid, -1.0 + sfrac, xp.where(lo, -1.0, 0.0)), xp.where(mid, sfrac, xp.where(up, 1.0, 0.0)),
            xp.where(lo, w - a, 0.0), xp.where(up, w - b, 0.0)]
    nc = cand.shape[0]
    ones = xp.ones((nc, c.kink_rows))
    Phi = xp.stack([ones * st.kb_a2[e], ones * st.kb_a1[e], ones * st.kb_sign[e]]
                   + [xp.broadcast_to(col @ c.w0, (nc, c.kink_rows)) for col in cols], axis=-1)  # (Nc, NR, 7)
    y = st.kb_y[e]
    q7 = st.q[:_NP]
    b0 = A0 @ q7
    p = xp.broadcast_to(q7, (nc, _NP))
    for _ in range(3):
        r = y - xp.einsum("cni,ci->cn", Phi, p)
        wgt = mask * xp.minimum(1.0, c.huber / xp.maximum(xp.abs(r / s), 1e-300))
        A = A0 + xp.einsum("cn,cni,cnj->cij", wgt, Phi, Phi) / s**2
        rhs = b0 + xp.einsum("cn,cni,n->ci", wgt, Phi, y) / s**2
        p = xp.linalg.solve(A, rhs[..., None])[..., 0]
    r = y - xp.einsum("cni,ci->cn", Phi, p)
    az = xp.abs(r / s)
    rho = xp.where(az <= c.huber, 0.5 * az**2, c.huber * az - 0.5 * c.huber**2)
    dp = p - q7
    obj = xp.sum(mask * rho, axis=-1) + 0.5 * xp.einsum("ci,ij,cj->c", dp, A0, dp)
    return obj, p, r, mask


def _search_edge(c: OnlineConstants, st: OnlineState, e: int, xp: Any) -> OnlineState:
    im, ik, ie = _SIDES[e]
    due = search_due(c, st, xp)[e]
    s = xp.exp(xp.min(st.log_s))
    # what the drive says about the torque figures, except the torque at this edge: it slides with the
    # edge along the band's line, and what R knows of it was linearised at the edge as it was (the
    # slopes beyond the edges are seen away from them, wherever they are)
    keep = xp.asarray([0.0 if i == im else 1.0 for i in range(_NP)])
    r0 = xp.diag(c.R0)[:_NP]
    A0 = st.R[:_NP, :_NP] * keep[:, None] * keep[None, :] + xp.diag((1.0 - keep) * r0)
    lo_b = c.edge_lo if e == 0 else st.q[_IA] + c.min_band
    hi_b = st.q[_IB] - c.min_band if e == 0 else c.edge_hi
    here = st.q[ie]
    cand = xp.clip(here + c.kink_coarse, lo_b, hi_b)
    obj, _, _, _ = _profile(c, st, e, cand, A0, s, xp)
    now = obj[c.kink_coarse.size // 2]  # offset 0: the edge where it is
    centre = cand[xp.argmin(obj)]
    cand = xp.clip(centre + c.kink_fine, lo_b, hi_b)
    obj, p, r, mask = _profile(c, st, e, cand, A0, s, xp)
    j = xp.argmin(obj)
    best, gain = cand[j], now - obj[j]
    move = due & (gain > c.kink_gain) & (xp.abs(best - here) > 0.05 * (c.kink_fine[1] - c.kink_fine[0]))
    # re-centre: the edge and the torque at it at the profile's minimum.  R keeps what the drive
    # taught; the recursion refines from there.
    sel = xp.asarray([i in (im, ie) for i in range(_NQ)])
    q = xp.where(sel, xp.concatenate([p[j], xp.stack([best, best])]), st.q)
    # the equation-error scales, measured on the buffered rows at the re-centred model, where they are
    # smaller than the tracked ones (which grew while the rows missed the model)
    a_new = best if e == 0 else st.q[_IA]
    b_new = st.q[_IB] if e == 0 else best
    centres = st.kb_w[e] @ c.w0
    region = xp.where(centres < a_new, 0, xp.where(centres > b_new, 2, 1))
    log_s = st.log_s
    for k in range(3):
        inr = (mask > 0) & (region == k)
        n = xp.sum(inr.astype(st.kb_n.dtype))
        srt = xp.sort(xp.where(inr, xp.abs(r[j]), xp.inf))
        med = srt[xp.minimum(n // 2, c.kink_rows - 1)]
        meas = xp.log(xp.maximum(med, 1e-300) / _Z_MEDIAN)
        log_s = xp.where((xp.arange(3) == k) & (n >= 16), xp.minimum(meas, log_s), log_s)
    i64 = st.kb_n.dtype
    one = (xp.arange(2) == e)
    return st._replace(
        q=xp.where(move, q, st.q), log_s=xp.where(move, log_s, st.log_s),
        recentred=st.recentred + (one & move).astype(i64))


def kink_search(c: OnlineConstants, st: OnlineState, xp: Any = np) -> OnlineState:
    """The global search for the limp-home edges (the spring's kinks) on the buffered rows.

    The recursive Gauss–Newton step cannot carry an edge across samples of the window, and rows
    between a wrong edge and the true one miss the model by the band's slope times the distance
    (≈ 6.5 % of duty per degree for ``new``), far beyond the innovation gate: they are refused,
    and the edge stays where it was.  So, for each edge whose buffer took ``kink_trigger`` new
    moving rows (taken before the gate) and refused too many of them (:func:`search_due`), the
    rows' robust loss is profiled over candidate edge
    angles (a coarse grid ± ``kink_range`` around the current edge, then a fine one around its
    minimum), the seven torque figures solved for each candidate (:func:`_profile`).  The edge is
    re-centred at the minimum when that lowers the loss by more than ``kink_gain`` = gate²·W/2:
    the likelihood-ratio statistic 2·Δloss of one added parameter beyond the innovation gate's
    level (gate² for one independent row) for W rows, which is about how many consecutive rows
    share each one's window.  The recursion then gates its rows around the re-centred model.
    """
    for e in (0, 1, 0, 1):  # twice round: each edge's band line depends on where the other is
        st = _search_edge(c, st, e, xp)
    return st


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


def step(c: OnlineConstants, st: OnlineState, u: Any, theta: Any, xp: Any = np,
         run_if: Any = None) -> tuple[OnlineState, Any]:
    """One sample as pure function (every branch evaluated; the NumPy class skips the no-ops).

    ``run_if(pred, f, state)``: f(state) where pred, else state (default: both evaluated and
    selected; the JAX binding passes one that skips f when no lane needs it).
    Returns (state, published now).
    """
    if run_if is None:
        def run_if(pred, f, x):
            fx = f(x)
            return type(x)(*(xp.where(pred, a, b) for a, b in zip(fx, x)))
    st = shift(c, st, u, theta, xp)
    row = regression_row(c, st, xp)
    st = update_row(c, count_rejected(c, st, row), row, xp)
    due = st.since_publish >= c.publish_every
    st = run_if(due & xp.any(search_due(c, st, xp)), lambda x: kink_search(c, x, xp), st)
    closed, publish = close_block(c, judged(c, st, xp), xp)
    st = type(st)(*(xp.where(due, a, b) for a, b in zip(closed, st)))
    return st, due & publish


def estimate(c: OnlineConstants, st: OnlineState, xp: Any = np) -> Any:
    """The current (unblended) estimate projected onto the physical box, order :data:`FIGURES`."""
    return xp.clip(st.q, c.lower, c.upper)


def covariance(c: OnlineConstants, st: OnlineState, xp: Any = np, systematic: bool = True) -> Any:
    """The covariance of the estimate: the sandwich R⁻¹·(R₀ + G)·R⁻¹ plus, with ``systematic``, the
    loss's share b·bᵀ, b = R⁻¹·d (order :data:`FIGURES`).

    R⁻¹ alone is the covariance only if the rows' errors are independent with the measured scale s.
    They are not: neighbouring rows share most of their window, and what the model leaves out
    (quantisation, the exact plant's stiction events, a slowly varying torque) is correlated over
    many rows.  The scores of whole publication blocks (0.5 s, many correlation lengths of the
    window) are nearly independent, so their measured spread G = Σ g·gᵀ replaces the data part of
    R in the middle of the sandwich (batch means; Huber–White with blocks), forgotten as R is.  With
    independent rows of scale s, E[G] is that data part and the sandwich is R⁻¹; the prior keeps its
    own information R₀ (regularised forgetting holds R − R₀ to the data).

    The sandwich measures spread, not bias, and the estimate has one that every block shares: the
    rows' errors at the true parameters are skewed and heavy-tailed (the kernel's rectangle rule on
    a plate whose acceleration jumps with each duty step, hard braking; docs/identification.md), and
    the Huber weights turn the skew into an offset of the estimate.  Its size is measured by what
    the weights take away: b = R⁻¹·d is how far plain least squares on the same accepted rows would
    move the estimate (one Newton step; d in :class:`OnlineState`).  With symmetric errors both
    losses estimate the same parameters and b is spread of the order of the sandwich's; with skewed
    ones the two disagree by about the bias either has.  b·bᵀ is added as a systematic covariance.
    """
    Ri = xp.linalg.inv(st.R)
    cov = Ri @ (c.R0 + st.G) @ Ri
    if systematic:
        b = Ri @ st.d
        cov = cov + b[:, None] * b[None, :]
    return cov


def std(c: OnlineConstants, st: OnlineState, xp: Any = np, systematic: bool = True) -> Any:
    """Standard deviations of the estimate, sqrt(diag(:func:`covariance`)), order :data:`FIGURES`."""
    return xp.sqrt(xp.diag(covariance(c, st, xp, systematic)))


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
            if np.any(search_due(c, st, np)):
                st = kink_search(c, st, np)
            st, publish = close_block(c, judged(c, st, np), np)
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
