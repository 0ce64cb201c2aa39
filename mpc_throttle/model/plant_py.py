"""The exact plant of :mod:`.plant` in plain Python floats, for the Pi's simulated hardware.

Same algorithm, line for line (see :mod:`.plant` for the reasoning): stick test, RK4 while
sliding, a stop at a velocity reversal, inelastic end stops.  No NumPy or JAX on this
path: one control period costs tens of microseconds in CPython, with no allocation beyond floats.
"""

from __future__ import annotations

import math

from .params import ThrottleParams
from .spring import spring_torque_scalar
from .timing import CONTROL_PERIOD_S

__all__ = ["PlantPy", "substep_py", "step_py"]

U_MAX = 100.0


def _sign(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def substep_py(p: ThrottleParams, theta: float, omega: float, u: float, h: float) -> tuple[float, float]:
    """One substep of length h [s] at (saturated) duty u [%]; returns (θ, ω)."""
    Ts = spring_torque_scalar
    Tu = p.K * u
    T_net0 = Tu - Ts(p, theta)
    if omega == 0.0 and abs(T_net0) <= p.T_c:
        return theta, 0.0
    s = _sign(omega) if omega != 0.0 else _sign(T_net0)
    T_fric = p.T_c * s
    J, K_fv = p.J, p.K_fv

    a1 = (Tu - Ts(p, theta) - K_fv * omega - T_fric) / J
    w2 = omega + 0.5 * h * a1
    a2 = (Tu - Ts(p, theta + 0.5 * h * omega) - K_fv * w2 - T_fric) / J
    w3 = omega + 0.5 * h * a2
    a3 = (Tu - Ts(p, theta + 0.5 * h * w2) - K_fv * w3 - T_fric) / J
    w4 = omega + h * a3
    a4 = (Tu - Ts(p, theta + h * w3) - K_fv * w4 - T_fric) / J
    theta1 = theta + h / 6.0 * (omega + 2.0 * w2 + 2.0 * w3 + w4)
    omega1 = omega + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)

    if omega != 0.0 and omega1 * s < 0.0 and p.T_c > 0.0:
        # stopped inside the substep: at the stop angle, at rest; the next stick test decides
        frac = omega / (omega - omega1)
        theta1 = theta + 0.5 * omega * frac * h
        omega1 = 0.0

    if theta1 >= p.theta_max:
        theta1 = p.theta_max
        if omega1 > 0.0:
            omega1 = 0.0
    elif theta1 <= p.theta_min:
        theta1 = p.theta_min
        if omega1 < 0.0:
            omega1 = 0.0
    return theta1, omega1


def step_py(
    p: ThrottleParams, theta: float, omega: float, u: float, dt: float = CONTROL_PERIOD_S, substeps: int = 10
) -> tuple[float, float]:
    """One control period dt [s] with u [%] held; returns (θ, ω)."""
    if not math.isfinite(u):
        raise ValueError(f"the duty u must be finite, got {u!r}")
    u = min(max(u, -U_MAX), U_MAX)
    h = dt / substeps
    for _ in range(substeps):
        theta, omega = substep_py(p, theta, omega, u, h)
    return theta, omega


class PlantPy:
    """A stateful plant for simulated hardware: ``advance(duration, u)`` moves it in time.

    Args:
        params: the throttle.
        theta0: initial angle [rad]; default the limp-home angle (where an unpowered plate rests).
        substep: plant substep [s] (default 0.2 ms, i.e. 5 kHz).
    """

    def __init__(self, params: ThrottleParams, theta0: float | None = None, substep: float = 2e-4):
        if not substep > 0:
            raise ValueError(f"substep must be > 0 s, got {substep!r}")
        self.params = params
        self.theta = float(params.theta_lh if theta0 is None else theta0)
        self.omega = 0.0
        self.h = float(substep)
        self.t = 0.0

    def advance(self, duration: float, u: float) -> float:
        """Hold duty u [%] for ``duration`` [s] (rounded to whole substeps); returns θ [rad]."""
        n = max(int(round(duration / self.h)), 0)
        u = min(max(float(u), -U_MAX), U_MAX)
        th, om, p, h = self.theta, self.omega, self.params, self.h
        for _ in range(n):
            th, om = substep_py(p, th, om, u, h)
        self.theta, self.omega = th, om
        self.t += n * h
        return th
