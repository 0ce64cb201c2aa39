"""Identify a throttle from a logged CSV (time_s, u_pct, theta_deg) with batch least squares.

    python examples/identify_from_csv.py [log.csv]

Without an argument it first writes a log: the ``aged_350k`` throttle simulated in closed loop on
a WLTC-like reference with the ADS1115's noise (what ``deploy-pi`` logs on a real rig).  Then it
identifies the K-normalised figures starting from the ``new`` preset and prints them with the truth.
"""

import sys
import tempfile
from pathlib import Path

from identification.batch_ls import fit_batch_ls
from identification.experiment import simulate_closed_loop, wltc_like_reference
from identification.logs import read_log
from mpc_throttle.model.presets import preset


def main(path: str | None = None) -> dict[str, float]:
    truth = preset("aged_350k")
    if path is None:
        path = str(Path(tempfile.mkdtemp(prefix="ident_example_")) / "log.csv")
        simulate_closed_loop(truth, wltc_like_reference(30.0, seed=1), seed=2).write(path)
        print(f"wrote a simulated log to {path}")
    result = fit_batch_ls(read_log(path), prior=preset("new"))
    print(result.describe())
    n, t = result.params.normalised(), truth.normalised()
    figures = {"T_c/K": (n.T_c_K, t.T_c_K), "K_fv/K": (n.K_fv_K, t.K_fv_K), "m_lh+/K": (n.m_lh_plus_K, t.m_lh_plus_K)}
    for k, (got, want) in figures.items():
        print(f"{k:8s} identified {got:.4g}, truth {want:.4g}")
    return {k: v[0] / v[1] for k, v in figures.items()}


if __name__ == "__main__":
    main(*sys.argv[1:2])
