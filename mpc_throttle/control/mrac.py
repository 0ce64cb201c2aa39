"""Model-reference adaptive control: the MIT rule adapts PID gains toward a reference model.

Spec §5.3 (Figure 14); Åström & Wittenmark, *Adaptive Control* 2nd ed., §5.2 (MIT rule),
§5.3 (normalisation), §5.4 (Lyapunov rule), §6.9 (projection).

**Reference model** = the loop the throttle *should* have: the nominal pole-placement PID of
:mod:`.tuning` around the compensated nominal plant K/(s·(J·s + K_fv)) (spec eq. 5),

    ż_m = r − y_m,   ÿ_m = (−K_fv·ẏ_m + K·(K_P°·(r − y_m) + K_I°·z_m − K_D°·ẏ_m))/J,

with its poles at −ω0 (triple) — integrated by RK4, three substeps per period (a test compares it
with the exact matrix exponential).  When the real throttle differs (aging: K −5 %, friction +25 %,
viscous ×2 …) the same gains give another loop; the MIT rule moves them until the plant follows
the model.

**Controller**: the :class:`.PID` of this package (compensation, PTOS for large errors,
anti-windup, bumpless gain changes) with gains (K_P, K_I, K_D) = (ρ_P·K_P°, ρ_I·K_I°, ρ_D·K_D°).

**MIT rule** (gradient of ½e², e = y − y_m).  For a PID on this plant the output sensitivities
are the signals e = r − y, z = ∫e and ẏ filtered by H(s) = K·s/(J·s³ + (K_fv + K·K_D)·s² +
K·K_P·s + K·K_I) (evaluated at the nominal gains, A&W eq. 5.8–5.10):

    ∂y/∂K_P = H·e,   ∂y/∂K_I = H·z,   ∂y/∂K_D = −H·ẏ
    dρ_j/dt = −γ·ε·φ_j/(1 + φᵀφ),    ε = e/e_s,   φ_j = K_j°·(∂y/∂K_j)/e_s

(normalised; e_s is an angle scale).  ``rule="lyapunov"`` replaces the filtered sensitivities by
the signals themselves (A&W §5.4), which needs no filters.  After every step each ρ_j is
**projected** onto [lo, hi] (default [0.5, 1.5]): no excitation pattern, or its absence, can drive
the gains out of that set.  The upper bound is a stability bound, not a convenience: the nominal
gains already use the loop's delay margin (:mod:`.tuning`, ω0·h ≤ 0.2 for the ZOH and the ADS1115
conversion age), and with the earlier set [0.25, 4] the MIT rule drove K_I up over a WLTC until the
loop limit-cycled (settled RMS 1.0° on `new`, against 0.027° with [0.5, 1.5]).
The adaptation waits while the PID is in its large-signal (PTOS) or
saturated mode (the gradient is not valid there) and inside the friction dead zone; meanwhile the
reference model is re-seeded with the measured state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from ..model.params import ThrottleParams
from .base import U_MAX
from .compensation import PY, Compensation
from .pid import PID, PIDState
from .tuning import PoleSpec, bandwidth, linear_band

__all__ = ["MRAC", "MRACState", "MRACError", "mit_update", "model_derivative", "model_step", "discretise"]


class MRACError(ValueError):
    """MRAC settings that cannot work."""


class MRACState(NamedTuple):
    """pid: the inner PID state; rho: gain ratios (ρ_P, ρ_I, ρ_D); xm: model (z_m, y_m, ẏ_m);
    sp, si, sd: sensitivity-filter states (3 each) for e, z, ẏ; mats: the one-period maps
    (M_m, N_m, M_f, N_f) of model and filters, x⁺ = M·x + N·w (from :func:`discretise`);
    nom: the nominal gains (K_P°, K_I°, K_D°) of the parameters in use."""

    pid: PIDState
    rho: tuple
    xm: tuple
    sp: tuple
    si: tuple
    sd: tuple
    mats: tuple
    nom: tuple

    @property
    def params(self) -> ThrottleParams:
        return self.pid.params


def mit_update(theta: tuple, e: Any, grad: tuple, gamma: tuple, h: float, normalised: bool = True,
               xp: Any = PY) -> tuple:
    """One Euler step of the MIT rule dθ_j/dt = −γ_j·e·φ_j (/(1 + φᵀφ) when normalised)."""
    n = 1.0 + sum(g * g for g in grad) if normalised else 1.0
    return tuple(t - h * gm * e * g / n for t, gm, g in zip(theta, gamma, grad))


def model_derivative(p: ThrottleParams, gains: tuple, x: tuple, r: Any) -> tuple:
    """d/dt of the reference model state (z_m, y_m, ẏ_m) for reference r (module docstring)."""
    kp, ki, kd = gains
    z, y, v = x
    acc = (-p.K_fv * v + p.K * (kp * (r - y) + ki * z - kd * v)) / p.J
    return (r - y, v, acc)


def model_step(p: ThrottleParams, gains: tuple, x: tuple, r: Any, h: float, substeps: int = 3) -> tuple:
    """The reference model over one period h [s] with r held (RK4, ``substeps`` per period: at
    ω0·h = 0.3 three keep it within 1e-4 of the exact ZOH solution)."""
    for _ in range(substeps):
        x = _rk4(lambda xx: model_derivative(p, gains, xx, r), x, h / substeps)
    return x


def _filter_derivative(p: ThrottleParams, gains: tuple, q: tuple, w: Any) -> tuple:
    """States (q, q', q'') of 1/(J s³ + (K_fv + K K_D) s² + K K_P s + K K_I), scaled by J."""
    kp, ki, kd = gains
    a2 = (p.K_fv + p.K * kd) / p.J
    a1 = p.K * kp / p.J
    a0 = p.K * ki / p.J
    return (q[1], q[2], w - a2 * q[2] - a1 * q[1] - a0 * q[0])


def discretise(p: ThrottleParams, gains: tuple, h: float, substeps: int = 3) -> tuple:
    """One-period linear maps (M_m, N_m, M_f, N_f) of the reference model and of the sensitivity
    filter: the RK4 map (``substeps`` per period) applied to the unit vectors, computed once per
    parameter set so that each control period costs two 3×3 products per system."""
    zero = 0.0 * p.K

    def cols(f: Any) -> tuple:
        def run(x: tuple, w: Any) -> tuple:
            for _ in range(substeps):
                x = _rk4(lambda xx: f(xx, w), x, h / substeps)
            return x

        basis = [tuple(1.0 + zero if i == j else zero for i in range(3)) for j in range(3)]
        M = [run(b, zero) for b in basis]  # columns
        N = run((zero, zero, zero), 1.0 + zero)
        return tuple(tuple(M[j][i] for j in range(3)) for i in range(3)), N

    Mm, Nm = cols(lambda x, w: model_derivative(p, gains, x, w))
    Mf, Nf = cols(lambda q, w: _filter_derivative(p, gains, q, w))
    return Mm, Nm, Mf, Nf


def _apply(M: tuple, N: tuple, x: tuple, w: Any) -> tuple:
    return tuple(M[i][0] * x[0] + M[i][1] * x[1] + M[i][2] * x[2] + N[i] * w for i in range(3))


def _rk4(f: Any, x: tuple, h: float) -> tuple:
    k1 = f(x)
    k2 = f(tuple(a + 0.5 * h * b for a, b in zip(x, k1)))
    k3 = f(tuple(a + 0.5 * h * b for a, b in zip(x, k2)))
    k4 = f(tuple(a + h * b for a, b in zip(x, k3)))
    return tuple(a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4))


@dataclass(frozen=True)
class MRAC:
    """MIT-rule MRAC of the PID gains toward the nominal closed loop.

    Attributes:
        dt: control period [s].
        poles: the pole specification of the nominal PID (and so of the reference model).
        gamma: adaptation rate [1/s] of the gain ratios ρ.
        bounds: projection set (lo, hi) of every ratio ρ_j (dimensionless, lo ≤ 1 ≤ hi).
        rule: ``"mit"`` (model-filtered sensitivities) or ``"lyapunov"`` (the signals).
        e_scale: angle scale of the normalisation [rad].
        adapt: False freezes ρ = 1 (the nominal PID).
        comp, ptos_alpha: as in :class:`.PID`.
        name: label.
    """

    dt: float = 0.002
    poles: PoleSpec = PoleSpec()
    gamma: float = 5.0
    bounds: tuple[float, float] = (0.5, 1.5)
    rule: str = "mit"
    e_scale: float = math.radians(0.1)
    adapt: bool = True
    comp: Compensation = Compensation()
    ptos_alpha: float = 0.9
    name: str = "MRAC"
    _pid: PID = field(init=False, repr=False, compare=False, hash=False, default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if not (isinstance(self.dt, (int, float)) and 0 < self.dt < 0.1):
            raise MRACError(f"dt must be a control period in (0, 0.1) s, got {self.dt!r}")
        if not (math.isfinite(self.gamma) and self.gamma >= 0):
            raise MRACError(f"gamma must be ≥ 0 per second, got {self.gamma!r}")
        lo, hi = self.bounds
        if not (0 < lo <= 1 <= hi and math.isfinite(hi)):
            raise MRACError(f"bounds must be (lo, hi) with 0 < lo ≤ 1 ≤ hi, got {self.bounds!r}")
        if self.rule not in ("mit", "lyapunov"):
            raise MRACError(f"rule must be 'mit' or 'lyapunov', got {self.rule!r}")
        if not (math.isfinite(self.e_scale) and self.e_scale > 0):
            raise MRACError(f"e_scale must be > 0 rad, got {self.e_scale!r}")
        pid = PID(dt=self.dt, poles=self.poles, comp=self.comp, ptos_alpha=self.ptos_alpha, schedule=False,
                  name=self.name)
        object.__setattr__(self, "_pid", pid)

    def nominal(self, p: ThrottleParams, xp: Any = PY) -> tuple[Any, Any, Any]:
        """(K_P°, K_I°, K_D°): the nominal PID gains, which make the loop equal the model."""
        return self._pid.gains(p, xp)[2]

    # ------------------------------------------------------------------ interface
    def init(self, params: ThrottleParams, y0: Any, r0: Any, xp: Any = None) -> MRACState:
        xp = _jnp() if xp is None else xp
        pid = self._pid.init(params, y0, r0, xp=xp)
        zero = pid.integ
        one = 1.0 + zero
        z3 = (zero, zero, zero)
        nom = self.nominal(params, xp)
        mats = discretise(params, nom, self.dt)
        return MRACState(pid, (one, one, one), (zero, pid.y_prev, zero), z3, z3, z3, mats, nom)

    def init_py(self, params: ThrottleParams, y0: float, r0: float) -> MRACState:
        return self.init(params, y0, r0, xp=PY)

    def step(self, state: MRACState, r: Any, y: Any, xp: Any = None) -> tuple[MRACState, Any]:
        xp = _jnp() if xp is None else xp
        s, h = state, self.dt
        p = s.pid.params
        nom = s.nom
        kp0, ki0, kd0 = nom
        e = r - y

        # --- adaptation (uses the sensitivities and model propagated up to this sample)
        linear = xp.logical_and(xp.abs(e) <= linear_band(kp0, kd0, self._pid.braking_accel(p), xp),
                                xp.abs(s.pid.u_prev) < U_MAX)
        live = xp.logical_and(linear, xp.abs(e) > self.comp.friction.theta_d)
        eps = (y - s.xm[1]) / self.e_scale
        if self.rule == "mit":
            sens = (s.sp[1], s.si[1], -s.sd[1])  # H·e, H·z, −H·ẏ  (H = K·s/den: the q' state)
            grad = tuple(g * nj * p.K / p.J / self.e_scale for g, nj in zip(sens, nom))
        else:  # the signals themselves, scaled like H at ω0: (K/J)/ω0²
            z = s.pid.integ / xp.maximum(ki0 * s.rho[1], 1e-12)
            w0 = bandwidth(p, h, self.poles, xp)
            c = p.K / p.J / (w0 * w0 * self.e_scale)
            grad = (c * kp0 * e, c * ki0 * z, -c * kd0 * s.pid.yd)
        rho = s.rho
        if self.adapt:
            upd = mit_update(rho, eps, grad, (self.gamma,) * 3, h, True, xp)
            rho = tuple(xp.where(live, un, ro) for un, ro in zip(upd, rho))
        lo, hi = self.bounds
        rho = tuple(xp.clip(v, lo, hi) for v in rho)

        # --- the PID with the adapted gains (its bumpless transfer absorbs the gain change)
        g = (rho[0] * kp0, rho[1] * ki0, rho[2] * kd0)
        pid, u = self._pid.step(s.pid._replace(gains=(g, g, g)), r, y, xp=xp)

        # --- advance the model (re-seeded on the plant outside the linear mode) and the filters
        z_now = pid.integ / xp.maximum(g[1], 1e-12)
        xm = tuple(xp.where(linear, a, b) for a, b in zip(s.xm, (z_now, y, pid.yd)))
        Mm, Nm, Mf, Nf = s.mats
        xm = _apply(Mm, Nm, xm, r)
        sp = _apply(Mf, Nf, s.sp, e)
        si = _apply(Mf, Nf, s.si, z_now)
        sd = _apply(Mf, Nf, s.sd, pid.yd)
        # outside the linear mode the sensitivities restart from rest with the model
        sp, si, sd = (tuple(xp.where(linear, v, 0.0 * v) for v in f) for f in (sp, si, sd))
        return MRACState(pid, rho, xm, sp, si, sd, s.mats, nom), u

    def step_py(self, state: MRACState, r: float, y: float) -> tuple[MRACState, float]:
        return self.step(state, r, y, xp=PY)

    def set_params(self, state: MRACState, params: ThrottleParams, xp: Any = None) -> MRACState:
        """New parameters: compensation and nominal gains follow (bumpless, as in PID); the learnt
        ratios ρ are kept."""
        xp = _jnp() if xp is None else xp
        nom = self.nominal(params, xp)
        mats = discretise(params, nom, self.dt)
        return state._replace(pid=self._pid.set_params(state.pid, params, xp=xp), mats=mats, nom=nom)

    def set_params_py(self, state: MRACState, params: ThrottleParams) -> MRACState:
        return self.set_params(state, params, xp=PY)


def _jnp() -> Any:
    from .._jax import jnp

    return jnp
