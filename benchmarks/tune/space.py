"""Tuned parameters in an unconstrained space, with the map to a controller's settings.

**PID** (:class:`mpc_throttle.control.pid.PID`), four parameters z = (z_P, z_I, z_D, z_N) ∈ ℝ⁴, and
with ``leads=True`` (``throttle-bench tune --leads``) six, z = (z_P, z_I, z_D, z_N, z_τP, z_τD) ∈ ℝ⁶:

    s_j = exp(L·tanh(z_j / L)),   j ∈ {P, I, D},  L = ln 4       the factor on the hand rule's gain
    N   = N⁰·exp(L_N·tanh(z_N / L_N)),  N⁰ = 10, L_N = ln 2.5     the derivative filter T_f = T_d/N
    τ_j = τ_max·tanh(z_τj),  j ∈ {P, D},  τ_max = 2·dt = 4 ms     the reference leads (ref_lead,
                                                                   rate_lead) of the 2-DOF law

so z = 0 is the hand rule (pole placement at ω0 of :mod:`mpc_throttle.control.tuning`, N = 10),
every gain stays positive, within a factor 4 of the pole placement (far enough to move every pole,
near enough that the linearised loop stays the loop the rule was derived for), and N stays in
[4, 25], around Åström & Hägglund's usual 8–20.  The leads are 0 at z = 0 (the hand rule has
none) and within ±τ_max, two control periods: the sample age (1.2 ms) and the ZOH's half period
(1 ms) are the loop's delays a lead has to make up; the plate's own lag behind a ramp's onset is
the acceleration it lacks, which no lead buys.  The leads are off by default: tuned on one fleet
and two cycles they did not hold held out (docs/tuning.md).  Near z = 0 the map is the logarithm
(ds/dz = s at z = 0), so a gradient step is a relative change of the gain.  The gains still follow
each throttle's J, K, K_fv through the pole placement: the tuner moves the factors, not numbers
of one throttle.

With ``trend=True`` (``throttle-bench tune --trend``), z = (z_τP, z_τD, z_g, z_φ) ∈ ℝ⁴: the PID
with the α_ref trend predictor (``PID(trend=…)``, :mod:`mpc_throttle.control.setpoint`), its
leads on the *predicted* reference and the predictor's two parameters, the gains and N at the
hand rule:

    τ_j = τ_max·tanh(z_τj + atanh(τ⁰_j/τ_max)),  τ⁰ = (0, TREND_RATE_LEAD_S = 2.2 ms)
    g = σ(z_g + logit g⁰),  φ = σ(z_φ + logit φ⁰),  g⁰ = φ⁰ = 0.8            σ the logistic

so z = 0 is the *hand rule with the trend* (τ_D the loop's delays: the reading's age 1.2 ms and
the ZOH's half period; the predictor's default gain and damping), g ∈ (0, 1) the rate estimate's
gain per ECU tick and φ ∈ (0, 1) the damping of the extrapolated increments.  The gains stay
the hand rule's: tuned, they bought −1 % held out and moved the step suite's 9→11 by a period
(+14 %); with the gains fixed the step suite, which gives the law no target, is the hand rule's.

**MPC** (:class:`benchmarks.tune.mpc_law.QPMPC`, the QP of :mod:`mpc_throttle.control.mpc.qp`),
six parameters, each a factor on the hand setting (:class:`~mpc_throttle.control.mpc.MPCSettings`
defaults):

    v = v⁰·exp(L·tanh(z/L)),  L = ln 10,   v ∈ {q_θ, q_ω, r_u, r_Δ, σ_ω, σ_d}

and with ``trend=True`` (``--trend``) eight: the QP's preview is the reference the α_ref trend
predictor expects (:class:`~benchmarks.tune.mpc_law.QPMPC` ``trend``), its gain and damping
g = σ(z_g + logit g⁰), φ = σ(z_φ + logit φ⁰) as for the PID (z = 0: the hand weights with the
predictor's defaults).  Every weight stays positive and within a decade of the hand setting (the DARE needs q_θ,
r_u > 0; the observer's gain depends on the ratios σ_ω/σ_θ and σ_d/σ_θ, σ_θ the sensor's noise,
fixed).  The weights' scale is free (the QP's solution is the same for all weights times a
constant), so q_θ and r_u together fix only their ratio: the tuner may move both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_throttle._jax import jax, jnp
from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["PIDSpace", "MPCSpace", "SPACES", "space"]

#: the trend predictor's (gain, damping) at z = 0 and their logits
_TREND0 = (0.8, 0.8)
_TREND_LOGIT0 = np.array([math.log(v / (1.0 - v)) for v in _TREND0])


def _bounded_log(z: Any, half_width: float) -> Any:
    """exp(L·tanh(z/L)): positive, = exp(z) to first order, within [e^-L, e^L]."""
    return jnp.exp(half_width * jnp.tanh(z / half_width))


def _bounded_log_inv(v: float, half_width: float) -> float:
    x = math.log(v) / half_width
    if not -1.0 < x < 1.0:
        raise ValueError(f"{v!r} is outside the map's range [{math.exp(-half_width):.3g}, {math.exp(half_width):.3g}]")
    return half_width * math.atanh(x)


@dataclass(frozen=True)
class PIDSpace:
    """The PID's tuned parameters (see the module docstring for the map)."""

    gain_half_width: float = math.log(4.0)
    n0: float = 10.0
    n_half_width: float = math.log(2.5)
    lead_max_s: float = 2 * CONTROL_PERIOD_S
    leads: bool = False
    trend: bool = False
    controller: str = "pid"

    @property
    def _leads(self) -> bool:
        return self.leads or self.trend

    @property
    def names(self) -> tuple[str, ...]:
        if self.trend:
            return ("z_ref_lead", "z_rate_lead", "z_trend_gain", "z_trend_damping")
        return ("z_P", "z_I", "z_D", "z_N") + (("z_ref_lead", "z_rate_lead") if self.leads else ())

    @property
    def size(self) -> int:
        return len(self.names)

    def _lead0(self) -> np.ndarray:
        """z-offset of the leads: atanh(τ⁰/τ_max) (0 without the trend)."""
        from mpc_throttle.control.pid import TREND_RATE_LEAD_S

        tau0 = np.array([0.0, TREND_RATE_LEAD_S if self.trend else 0.0])
        return np.arctanh(tau0 / self.lead_max_s)

    def zero(self) -> np.ndarray:
        """z of the hand rule."""
        return np.zeros(self.size)

    def settings(self, z: Any, dt: float = CONTROL_PERIOD_S) -> dict[str, Any]:
        """z → the PID's keyword settings (JAX values: differentiable); dt: the control period
        (the trend predictor counts the ECU's period in it)."""
        if self.trend:
            from mpc_throttle.control.setpoint import TrendSettings, ecu_periods

            lead = self.lead_max_s * jnp.tanh(z[0:2] + self._lead0())
            g, phi = jax.nn.sigmoid(z[2:4] + _TREND_LOGIT0)
            return {"ref_lead": lead[0], "rate_lead": lead[1],
                    "trend": TrendSettings(ecu_periods=ecu_periods(dt), gain=g, damping=phi)}
        s = _bounded_log(z[:3], self.gain_half_width)
        n = self.n0 * _bounded_log(z[3], self.n_half_width)
        out = {"gain_scale": (s[0], s[1], s[2]), "derivative_n": n}
        if self.leads:
            lead = self.lead_max_s * jnp.tanh(z[4:6])
            out.update(ref_lead=lead[0], rate_lead=lead[1])
        return out

    def settings_json(self, z: Any) -> dict[str, Any]:
        """z → plain-number settings for the tuning file (what ``PID(**settings)`` takes)."""
        st = self.settings(jnp.asarray(np.asarray(z, dtype=float)))
        if self.trend:
            return {"ref_lead": float(st["ref_lead"]), "rate_lead": float(st["rate_lead"]),
                    "trend": [float(st["trend"].gain), float(st["trend"].damping)]}
        out = {"gain_scale": [float(v) for v in st["gain_scale"]], "derivative_n": float(st["derivative_n"])}
        if self.leads:
            out.update(ref_lead=float(st["ref_lead"]), rate_lead=float(st["rate_lead"]))
        return out

    def from_settings(self, settings: dict[str, Any]) -> np.ndarray:
        """The inverse map (settings of a tuning file → z), for a warm start."""
        g = settings.get("gain_scale", (1.0, 1.0, 1.0))
        n = settings.get("derivative_n", self.n0)
        if self.trend:
            if [float(v) for v in g] != [1.0, 1.0, 1.0] or float(n) != self.n0:
                raise ValueError(f"the trend space keeps the hand rule's gains (gain_scale 1, derivative_n "
                                 f"{self.n0:g}); the settings have gain_scale {list(g)}, derivative_n {n}")
            z = []
        else:
            z = [*(_bounded_log_inv(float(v), self.gain_half_width) for v in g),
                 _bounded_log_inv(float(n) / self.n0, self.n_half_width)]
        lead0 = self._lead0()
        leads = [float(settings.get(k, self.lead_max_s * math.tanh(l0)))
                 for k, l0 in zip(("ref_lead", "rate_lead"), lead0)]
        if self._leads:
            z += [self._lead_inv(v) - l0 for v, l0 in zip(leads, lead0)]
        elif any(leads):
            raise ValueError(f"the settings have reference leads {leads} s, the space has none (use leads=True)")
        return np.array(z + _trend_inv(settings.get("trend"), self.trend))

    def _lead_inv(self, tau: float) -> float:
        x = tau / self.lead_max_s
        if not -1.0 < x < 1.0:
            raise ValueError(f"a lead of {tau!r} s is outside the map's range "
                             f"(-{self.lead_max_s:g}, {self.lead_max_s:g}) s")
        return math.atanh(x)

    def law(self, z: Any, dt: float) -> Any:
        """The JAX law for z (traced values allowed)."""
        from mpc_throttle.control.pid import PID

        return PID(dt=dt, **self.settings(z, dt))


def _trend_inv(tr: Any, enabled: bool) -> list[float]:
    """The z entries of a tuning's "trend" (g, φ): the logit map's inverse, offset by the start
    point ([] for a space without the trend; ValueError for a value outside the map or a trend
    the space does not have)."""
    if not enabled:
        if tr is not None:
            raise ValueError(f"the settings have a trend predictor {tr}, the space has none (use trend=True)")
        return []
    g_phi = [float(v) for v in (tr if tr is not None else _TREND0)][:2]
    if not all(0.0 < v < 1.0 for v in g_phi):
        raise ValueError(f"the trend's gain and damping {g_phi} are outside the map's range (0, 1)")
    return [math.log(v / (1.0 - v)) - l0 for v, l0 in zip(g_phi, _TREND_LOGIT0)]


@dataclass(frozen=True)
class MPCSpace:
    """The MPC's tuned settings, z ∈ ℝ⁶ (see the module docstring for the map)."""

    half_width: float = math.log(10.0)
    controller: str = "mpc"
    trend: bool = False

    @property
    def names(self) -> tuple[str, ...]:
        return (("z_q_theta", "z_q_omega", "z_r_u", "z_r_du", "z_sigma_omega", "z_sigma_d")
                + (("z_trend_gain", "z_trend_damping") if self.trend else ()))

    @property
    def size(self) -> int:
        return len(self.names)

    def hand(self) -> dict[str, float]:
        """The hand settings (:class:`mpc_throttle.control.mpc.MPCSettings` defaults)."""
        from mpc_throttle.control.mpc import MPCSettings

        from .mpc_law import WEIGHTS

        d = MPCSettings()
        return {k: float(getattr(d, k)) for k in WEIGHTS}

    def zero(self) -> np.ndarray:
        return np.zeros(self.size)

    def settings(self, z: Any) -> dict[str, Any]:
        """z → the weights (and with ``trend`` the predictor's "trend": (g, φ))."""
        s = _bounded_log(z[:6], self.half_width)
        out = {k: v0 * s[i] for i, (k, v0) in enumerate(self.hand().items())}
        if self.trend:
            g, phi = jax.nn.sigmoid(z[6:8] + _TREND_LOGIT0)
            out["trend"] = (g, phi)
        return out

    def settings_json(self, z: Any) -> dict[str, Any]:
        st = self.settings(jnp.asarray(np.asarray(z, dtype=float)))
        return {k: ([float(x) for x in v] if k == "trend" else float(v)) for k, v in st.items()}

    def from_settings(self, settings: dict[str, Any]) -> np.ndarray:
        h = self.hand()
        z = [_bounded_log_inv(float(settings.get(k, v0)) / v0, self.half_width) for k, v0 in h.items()]
        return np.array(z + _trend_inv(settings.get("trend"), self.trend))

    def law(self, z: Any, dt: float) -> Any:
        from mpc_throttle.control.mpc import MPCSettings
        from mpc_throttle.control.setpoint import TrendSettings, ecu_periods

        from .mpc_law import QPMPC

        st = self.settings(z)
        tr = st.pop("trend", None)
        trend = None if tr is None else TrendSettings(ecu_periods=ecu_periods(dt), gain=tr[0], damping=tr[1])
        return QPMPC(st, MPCSettings(dt=dt), trend=trend)


SPACES = {"pid": PIDSpace(), "mpc": MPCSpace()}


def space(controller: str, leads: bool = False, trend: bool = False) -> PIDSpace | MPCSpace:
    """The tuned space of a controller family (``pid``, ``mpc``); ``leads``: the PID's space with its
    reference leads (six parameters); ``trend``: with the α_ref trend predictor (PID: its leads
    and the predictor's gain and damping, four parameters; MPC: the weights and those two, eight)."""
    name = str(controller).strip().lower()
    sp = SPACES.get(name)
    if sp is None:
        raise ValueError(f"no tuned space for controller {controller!r}; the tuner has {', '.join(SPACES)}")
    if trend:
        return PIDSpace(trend=True) if name == "pid" else MPCSpace(trend=True)
    if leads:
        if name != "pid":
            raise ValueError(f"reference leads are a PID setting; controller {controller!r} has none")
        return PIDSpace(leads=True)
    return sp
