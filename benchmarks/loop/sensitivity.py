"""Sensitivity study (the spec's first aim, §1.1): how parameter drift degrades each controller.

Each physical parameter is swept alone over its aging and temperature range while the controller
keeps the calibration it was built with (``new`` by default), and the tracking figures of a fixed
reference are recorded.  The range of a parameter is spanned by the presets: from the smallest to
the largest of its ratios ``aged_350k``/``new``, ``hot``/``new``, ``cold``/``new`` (and 1), widened
by ``widen`` on both sides, so the study also shows what lies a little beyond the assumptions.
Angles (the limp-home edges) shift by an offset instead of a ratio.  All sweep points of one
controller run in one vmapped batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from benchmarks.loop.closed_loop import LoopInputs, LoopSettings, run_loops
from benchmarks.loop.metrics import tracking_metrics
from mpc_throttle.control.catalog import jax_law
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import preset

__all__ = ["SWEPT", "sweep_ranges", "SensitivityResult", "run_sensitivity", "plot_sensitivity"]

#: Parameters swept (the limp-home edges move together as one "limp-home shift").
SWEPT = ("T_c", "K_fv", "K", "J", "m_lh_plus", "m_lh_minus", "k_plus", "theta_lh")


def sweep_ranges(base: ThrottleParams, points: int = 7, widen: float = 0.25) -> dict[str, np.ndarray]:
    """Values of each swept parameter (for ``theta_lh``: the shift in rad of both edges)."""
    new = preset("new")
    out = {}
    for name in SWEPT:
        if name == "theta_lh":
            shifts = [0.0] + [float(preset(p).theta_lh - new.theta_lh) for p in ("aged_350k", "hot", "cold")]
            lo, hi = min(shifts), max(shifts)
            span = max(hi - lo, math.radians(0.5))
            out[name] = np.linspace(lo - widen * span, hi + widen * span, points)
            continue
        ratios = [1.0] + [float(getattr(preset(p), name) / getattr(new, name)) for p in ("aged_350k", "hot", "cold")]
        lo, hi = min(ratios), max(ratios)
        span = max(hi - lo, 0.05)
        r = np.linspace(max(lo - widen * span, 0.05), hi + widen * span, points)
        out[name] = float(getattr(base, name)) * r
    return out


def _variant(base: ThrottleParams, name: str, value: float) -> ThrottleParams:
    if name == "theta_lh":
        return base.replace(theta_lh_minus=base.theta_lh_minus + value, theta_lh_plus=base.theta_lh_plus + value)
    return base.replace(**{name: float(value)})


@dataclass
class SensitivityResult:
    values: dict[str, np.ndarray]  # parameter → swept values
    metrics: dict[str, dict[str, list[dict[str, float]]]]  # controller → parameter → per value

    def table(self, metric: str = "rms_deg") -> str:
        lines = []
        for ctrl, per in self.metrics.items():
            lines.append(f"{ctrl}: {metric} over each parameter's range (low → high)")
            for name, rows in per.items():
                v = self.values[name]
                shown = np.degrees(v) if name == "theta_lh" else v
                unit = "° shift" if name == "theta_lh" else ""
                vals = "  ".join(f"{r[metric]:.3f}" for r in rows)
                lines.append(f"  {name:>11} [{shown[0]:.4g} … {shown[-1]:.4g}{unit}]: {vals}")
        return "\n".join(lines)


def run_sensitivity(controllers: list[str], reference: np.ndarray, calibration: ThrottleParams,
                    points: int = 7, seed: int = 0, settings: LoopSettings = LoopSettings(),
                    progress=None) -> SensitivityResult:
    """Sweep every parameter in :data:`SWEPT` for every controller over one reference [rad]."""
    values = sweep_ranges(calibration, points)
    plants = [(name, i, _variant(calibration, name, v)) for name, vs in values.items() for i, v in enumerate(vs)]
    lanes = len(plants)
    n = len(reference)
    rng = np.random.default_rng(seed)
    noise = np.broadcast_to(rng.standard_normal((n, 2)), (lanes, n, 2))
    R = np.broadcast_to(reference, (lanes, n))
    P = ThrottleParams.stack([p for _, _, p in plants])
    C = ThrottleParams.stack([calibration] * lanes)
    metrics: dict[str, dict[str, list[dict[str, float]]]] = {}
    for ctrl in controllers:
        law = jax_law(ctrl, calibration, settings.dt)
        res = run_loops(law, C, P, P, LoopInputs(R, np.zeros((lanes, n)), noise), settings)
        per: dict[str, list[dict[str, float]]] = {name: [] for name in values}
        for j, (name, _, p) in enumerate(plants):
            per[name].append(tracking_metrics(reference, res.theta[j], res.u[j], p, settings.dt))
        metrics[ctrl] = per
        if progress is not None:
            progress(ctrl)
    return SensitivityResult(values, metrics)


def plot_sensitivity(res: SensitivityResult, path: str, calibration: ThrottleParams, metric: str = "rms_deg") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(res.values)
    cols = 4
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows), dpi=100, squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        v = res.values[name]
        if name == "theta_lh":
            x, label = np.degrees(v), "limp-home shift [°]"
        else:
            x, label = v / float(getattr(calibration, name)), f"{name} / calibration"
        for ctrl, per in res.metrics.items():
            ax.plot(x, [m[metric] for m in per[name]], "o-", ms=3, label=ctrl)
        ax.axvline(0.0 if name == "theta_lh" else 1.0, color="k", lw=0.6, ls=":")
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel(f"{metric}", fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Sensitivity of tracking to each parameter (controller keeps its calibration)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
