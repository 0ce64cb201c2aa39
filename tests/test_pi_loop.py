"""The loop in real time on simulated hardware: 10 s at 500 Hz with the PID holding references.

The machine running the suite is shared and noisy, so the assertions are about behaviour (the
plate holds each reference, every cycle is accounted for, the log is complete); deadline misses
are counted and printed, and the strict jitter figures are left to benchmarks/bench_loop.py.
"""

import math

import numpy as np

from deploy_pi.loop import ControlLoop
from deploy_pi.rig import sim_rig
from deploy_pi.runtime import LoopConfig, build_loop
from deploy_pi.safety import SafetyMonitor, SafetySettings
from deploy_pi.sim import VirtualClock
from identification.logs import read_log
from mpc_throttle.model.presets import preset

STEPS_DEG = [(0.0, 20.0), (2.0, 45.0), (4.0, 75.0), (6.0, 30.0), (8.0, 10.5)]


def reference(t):
    r = STEPS_DEG[0][1]
    for t0, v in STEPS_DEG:
        if t >= t0:
            r = v
    return math.radians(r)


def test_ten_seconds_at_500_hz_holding_references(tmp_path):
    p = preset("new")
    # overrun relaxed for a shared machine (a stall there must not stop the test's controller)
    cfg = LoopConfig(controller="pid", rt_priority=40, overrun_ms=500.0, log=str(tmp_path / "run.csv"))
    rt = build_loop(cfg, sim=True, seed=11, params=p, reference=reference)
    rig, monitor, ring = rt.rig, rt.monitor, rt.ring
    stats = rt.run(10.0, comments=("preset new",))
    s = stats.summary()
    print(f"\n[{stats.realtime}] cycles {stats.cycles} + skipped {stats.skipped}, misses {stats.misses}, "
          f"jitter p99 {s['jitter_p99_us']:.0f} µs, compute median {s['compute_median_us']:.0f} µs")
    assert stats.cycles + stats.skipped == 5000
    assert monitor.ok, monitor.reports

    log = read_log(tmp_path / "run.csv")
    assert len(log) == stats.cycles and ring.dropped == 0
    assert np.all(np.diff(log.time_s) > 0) and log.time_s[-1] < 10.0
    assert np.all(np.abs(log.u_pct) <= 100.0)
    for t0, r_deg in STEPS_DEG:  # the last 0.5 s of each step: on the reference
        sel = (log.time_s > t0 + 1.5) & (log.time_s < t0 + 2.0)
        err = np.abs(np.degrees(log.theta_rad[sel]) - r_deg)  # robust to a stall of the machine
        assert sel.sum() > 100 and np.median(err) < 0.5 and np.mean(err < 1.0) > 0.95, (r_deg, np.max(err))
    assert abs(math.degrees(rig.sim.theta) - 10.5) < 1.0  # the plant itself, not only the sensors




def test_online_estimator_in_the_loop_moves_the_pid_towards_the_aged_throttle():
    """On-board control with the online estimator (virtual time): the Pi starts with the new
    throttle's parameters on an aged one and the published friction moves to the aged value."""
    from identification.experiment import wltc_like_reference
    from identification.online import OnlineEstimator

    true, prior = preset("aged_350k"), preset("new")
    clock = VirtualClock()
    ref = wltc_like_reference(30.0, seed=1)
    rt = build_loop(LoopConfig(controller="pid", estimator=True), sim=True, seed=3, params=prior, sim_params=true,
                    reference=lambda t: float(ref[min(int(round(t / 0.002)), ref.size - 1)]),
                    spin_s=0.0, freeze_gc=False, clock=clock, sleep=clock.sleep)
    monitor, loop = rt.monitor, rt.loop
    assert isinstance(loop.estimator, OnlineEstimator)
    loop.run(30.0)
    assert monitor.ok and loop.param_updates > 5
    tc = lambda p: float(p.T_c / p.K)
    # the prior was 35 % low on T_c/K; the published value closes most of that gap
    assert abs(tc(loop.params) - tc(true)) < 0.4 * abs(tc(prior) - tc(true)), (tc(prior), tc(loop.params), tc(true))


def test_estimator_needs_a_cheap_set_params():
    import pytest

    from deploy_pi.loop import LoopError
    from identification.online import OnlineEstimator
    from mpc_throttle import MPC

    MPC_PI = MPC(with_target=False)  # the Pi's online MPC (the catalogue's deployable form)

    p = preset("new")
    rig = sim_rig(p)
    with pytest.raises(LoopError, match="set_params_py"):
        ControlLoop(rig.io, rig.calibration, p, SafetyMonitor(SafetySettings(), p.theta_min, p.theta_max),
                    law=MPC_PI, estimator=OnlineEstimator(p))
