"""The static map u(θ) of spec Figure 4/11: the hysteresis band of a slowly driven throttle.

At rest (ω = 0) the plate moves up only once K·u exceeds T_s(θ) + T_c and down only once K·u falls
below T_s(θ) − T_c (eq. 6–7), so a slow triangular sweep of u traces

    ramp up:   u(θ) = (T_s(θ) + T_c)/K        ramp down:   u(θ) = (T_s(θ) − T_c)/K

a band 2·T_c/K wide around T_s(θ)/K, with the steep limp-home step between θ_lh- and θ_lh+.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .params import ThrottleParams
from .spring import spring_torque
from .timing import CONTROL_PERIOD_S

__all__ = ["static_map", "triangle_sweep", "simulate_sweep", "plot_static_map"]


def static_map(p: ThrottleParams, theta: Any) -> tuple[np.ndarray, np.ndarray]:
    """(u_up, u_down) [%] that hold the plate at θ [rad] on the rising and falling branch."""
    ts = spring_torque(p, np.asarray(theta, dtype=float))
    return (ts + p.T_c) / p.K, (ts - p.T_c) / p.K


def triangle_sweep(amplitude: float = 40.0, period: float = 20.0, periods: float = 2.0,
                   dt: float = CONTROL_PERIOD_S, offset: float = 0.0) -> np.ndarray:
    """A triangular duty sweep [%]: from offset−amplitude up to offset+amplitude and back.

    Starts at the bottom so the first half period is a ramp up.
    """
    if not (amplitude > 0 and period > 0 and periods > 0 and dt > 0):
        raise ValueError("amplitude, period, periods and dt must all be > 0")
    t = np.arange(int(round(periods * period / dt))) * dt
    phase = (t / period) % 1.0
    tri = np.where(phase < 0.5, 4.0 * phase - 1.0, 3.0 - 4.0 * phase)
    return offset + amplitude * tri


def simulate_sweep(p: ThrottleParams, u: np.ndarray, dt: float = CONTROL_PERIOD_S, substeps: int = 10):
    """Angles [rad] of the exact plant driven open loop by ``u``, from rest at limp-home."""
    from .plant import simulate_jit

    xs = simulate_jit(p, (p.theta_lh, 0.0), np.asarray(u, dtype=float), dt=dt, substeps=substeps)
    return np.asarray(xs.theta)


def plot_static_map(p: ThrottleParams, path: str, *, title: str = "throttle",
                    amplitude: float = 40.0, period: float = 20.0) -> None:
    """Plot the analytic band over a simulated triangular sweep of u to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    u = triangle_sweep(amplitude, period, 2.0)
    theta = simulate_sweep(p, u)
    grid = np.linspace(p.theta_min, p.theta_max, 800)
    up, down = static_map(p, grid)

    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=110)
    ax.plot(u, np.degrees(theta), color="0.6", lw=0.8, label="simulated sweep (exact plant)")
    ax.plot(up, np.degrees(grid), color="C3", lw=1.6, label="ramp up: (T_s(θ)+T_c)/K")
    ax.plot(down, np.degrees(grid), color="C0", lw=1.6, label="ramp down: (T_s(θ)−T_c)/K")
    for th in (p.theta_lh_minus, p.theta_lh_plus):
        ax.axhline(np.degrees(th), color="k", ls=":", lw=0.8)
    ax.set_xlabel("duty u [%]")
    ax.set_ylabel("plate angle θ [°]")
    ax.set_title(f"Static map of '{title}' (spec Fig. 4): band 2·T_c/K = {2 * p.T_c / p.K:.1f} %, "
                 f"limp-home {np.degrees(p.theta_lh_minus):.1f}–{np.degrees(p.theta_lh_plus):.1f}°",
                 fontsize=9)
    ax.set_xlim(-amplitude * 1.05, amplitude * 1.05)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
