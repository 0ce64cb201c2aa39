"""Cycle runs split in time (benchmarks.loop.split) against the unsplit run.

The stitched run is not the serial run bit for bit (a loop with stiction and a quantised sensor
keeps an ADC step of memory, see the module doc); what must hold:

* the first segment of every lane *is* the serial run (same start, same inputs), bit for bit;
* every figure agrees with the serial run's as a second realisation of the same loop would: within
  3·√2 of the seed-to-seed standard deviation (the spread of the difference of two realisations)
  measured here on the serial runs, plus 1e-3 relative for what the warm-up leaves of the
  integrator's start (the u RMS, nearly noise-free, showed 1.2e-3 with the 10 s warm-up);
* laws with long memory are not split.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.loop.closed_loop import LoopInputs, LoopSettings, run_loops
from benchmarks.loop.metrics import tracking_metrics
from benchmarks.loop.runner import BenchConfig, _references
from benchmarks.loop.split import SplitSettings, plan_segments, run_split, splittable
from mpc_throttle.control.catalog import jax_law
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import load_throttle
from mpc_throttle.model.timing import CONTROL_PERIOD_S

KEYS = ("rms_deg", "rms_settled_deg", "p99_deg", "effort_rms_pct", "reversals_per_s", "outside_0p5_pct")
SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def lanes():
    # two cycles of different lengths (padding), two throttles, cut to keep the test short
    refs, raw = _references(BenchConfig(cycles=("us06", "hwfet"), max_seconds=240.0))
    refs["hwfet"], raw["hwfet"] = refs["hwfet"][:-20000], raw["hwfet"][:-20000]  # 200 s against 240 s
    ths = {"new": load_throttle("new"), "aged_350k": load_throttle("aged_350k")}
    keys = [(c, t) for c in refs for t in ths]
    n = max(len(refs[c]) for c in refs)

    def pad(a):
        return np.r_[a, np.full(n - len(a), a[-1])]

    R = np.stack([pad(refs[c]) for c, _ in keys])
    A = np.stack([pad(raw[c]) for c, _ in keys])
    L = np.array([len(refs[c]) for c, _ in keys])
    P = ThrottleParams.stack([ths[t] for _, t in keys])
    return keys, ths, R, A, L, P


def _figures(res, keys, ths, R, L):
    return np.array([[tracking_metrics(R[i, :L[i]], res.theta[i, :L[i]], res.u[i, :L[i]], ths[t],
                                       CONTROL_PERIOD_S)[k] for k in KEYS] for i, (_, t) in enumerate(keys)])


@pytest.mark.parametrize("name", ["pid", "mpc"])
def test_split_agrees_with_the_serial_run(lanes, name):
    keys, ths, R, A, L, P = lanes
    calib = load_throttle("new")
    law = jax_law(name, calib)
    split = SplitSettings(segment_s=50.0)  # 5 segments in the longest lane, 4 junctions
    serial, stitched = {}, {}
    for seed in SEEDS:
        N = np.random.default_rng(seed).standard_normal((len(keys), R.shape[1], 2))
        inputs = LoopInputs(R, np.zeros_like(R), N, A)
        ser = run_loops(law, calib, P, P, inputs, LoopSettings())
        serial[seed] = _figures(ser, keys, ths, R, L)
        if seed < 2:
            res, info = run_split(law, calib, P, P, inputs, L, LoopSettings(), split)
            stitched[seed] = _figures(res, keys, ths, R, L)
            seg = int(round(info.segment_s / CONTROL_PERIOD_S))
            np.testing.assert_array_equal(res.theta[:, :seg], ser.theta[:, :seg])  # segment 0: the serial run
            np.testing.assert_array_equal(res.u[:, :seg], ser.u[:, :seg])
            assert info.junctions == sum(-(-int(m) // seg) - 1 for m in L)
            assert 0 < info.junction_theta_rms_deg < 0.05  # the warm-up ends near the run before
    sigma = np.stack(list(serial.values())).std(axis=0, ddof=1)
    for seed, fig in stitched.items():
        tol = 3 * np.sqrt(2) * sigma + 1e-3 * np.abs(serial[seed])
        bad = np.abs(fig - serial[seed]) > tol
        assert not bad.any(), (f"{name}, seed {seed}: split against serial off in "
                               f"{[(keys[i], KEYS[j]) for i, j in zip(*np.nonzero(bad))]}: "
                               f"{fig[bad]} vs {serial[seed][bad]} (tolerance {tol[bad]})")


def test_long_memory_is_not_split():
    assert splittable("pid", None) and splittable("mpc", None) and splittable("empc", None)
    assert not splittable("str", None) and not splittable("mrac", None)  # they adapt by themselves
    assert not splittable("pid", object())  # an online estimator in the loop
    assert splittable("str", None, frozen=True)  # the fleet's fixed and oracle ways: adaptation off


def test_plan():
    dt = CONTROL_PERIOD_S
    warm = round(SplitSettings().warmup_s / dt)
    # the segment length is the lane's alone: the same whatever else runs
    for lengths in ([1_238_500, 900_000, 382_500], 64 * [900_000], [600_000]):
        assert plan_segments(np.array(lengths).ravel(), dt, SplitSettings()) == (5 * warm, warm)
    assert plan_segments(np.array([20_000]), dt, SplitSettings())[0] == 20_000  # a short run: one segment
    assert plan_segments(np.array([50_000]), dt, SplitSettings(segment_s=30.0)) == (15_000, warm)
    with pytest.raises(ValueError, match="segment_s"):
        SplitSettings(segment_s=1.0)
