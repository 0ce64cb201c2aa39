"""Plot of one drive-cycle run: speed against the target band, gear, engine speed, manifold
pressure and the plate-angle reference α_ref against the throttle's limp-home region."""

from __future__ import annotations

import numpy as np

from benchmarks.vehicle.cycles import tolerance_band
from benchmarks.vehicle.drive_sim import DriveResult
from benchmarks.vehicle.engine import RPM

__all__ = ["plot_run"]


def plot_run(run: DriveResult, path: str, throttle=None, dpi: int = 110) -> None:
    """Write a five-panel PNG of ``run`` to ``path`` (matplotlib's Agg canvas, no display needed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = run.t
    s = run.signals
    fig = Figure(figsize=(12, 11))
    FigureCanvasAgg(fig)
    ax = fig.subplots(5, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1, 1.5, 1.5, 2]})

    lo, hi = tolerance_band(run.cycle, t)
    ax[0].fill_between(t, np.maximum(lo, 0) * 3.6, hi * 3.6, color="0.85", label="±2 km/h, ±1 s band")
    ax[0].plot(t, s["v_ref"] * 3.6, "k-", lw=0.8, label="target")
    ax[0].plot(t, s["speed"] * 3.6, "C3-", lw=0.8, label="vehicle")
    ax[0].set_ylabel("speed [km/h]")
    ax[0].legend(loc="upper left", fontsize=8)
    ax[0].set_title(f"{run.cycle.name}: {100 * run.band_fraction():.2f} % in band, "
                    f"speed RMS error {run.speed_rms_kmh():.2f} km/h")

    ax[1].step(t, s["gear"], where="post", color="C0", lw=0.8)
    ax[1].set_ylabel("gear")
    ax[1].set_yticks(range(0, run.settings.vehicle.n_gears + 1))

    ax[2].plot(t, s["omega_e"] / RPM, "C2-", lw=0.8)
    ax[2].set_ylabel("engine [rpm]")

    ax[3].plot(t, s["p_req"] / 1000, "k-", lw=0.6, label="demand")
    ax[3].plot(t, s["p_man"] / 1000, "C1-", lw=0.8, label="manifold")
    ax[3].set_ylabel("p_man [kPa]")
    ax[3].legend(loc="upper left", fontsize=8)

    if throttle is not None:
        ax[4].axhspan(np.degrees(throttle.theta_lh_minus), np.degrees(throttle.theta_lh_plus),
                      color="C9", alpha=0.3, label="limp-home region")
    ax[4].plot(t, np.degrees(s["alpha_ref"]), "C4-", lw=0.7, label="α_ref")
    ax[4].set_ylabel("plate angle [deg]")
    ax[4].set_xlabel("time [s]")
    ax[4].legend(loc="upper left", fontsize=8)
    for a in ax:
        a.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
