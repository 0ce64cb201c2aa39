"""The Python Pi loop shapes the target α_ref with the setpoint limit and passes it to the law.

On simulated hardware in virtual time: the reference each law step gets is the benchmarks'
recursion (checked against mpc_throttle.control.setpoint.shape_reference, the JAX scan the
benchmarks run) started at the plate; the target is α_ref itself; a refused target keeps the last
accepted one, no target holds the angle, and ``setpoint_limit`` off is the unshaped loop.
"""

import math

import numpy as np
import pytest

from deploy_pi import protocol as P
from deploy_pi.link import PiLink, open_pty_pair
from deploy_pi.loop import takes_target
from deploy_pi.runtime import LoopConfig, build_loop
from deploy_pi.safety import SafetySettings
from deploy_pi.sim import VirtualClock
from mpc_throttle import MPC, PID
from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S, shape_reference
from mpc_throttle.model.presets import preset

#: the Pi's online MPC (the catalogue's deployable form): the QP the C runtime solves, the target as its preview
MPC_PI = MPC(with_target=False)

P_NEW = preset("new")
DEG = math.pi / 180
STEP = math.radians(DEFAULT_REF_RATE_DEG_S) * 0.002


class Recorder:
    """A law that records what each step got: (r, y, target), and the state's (y0, r0)."""

    name = "recorder"

    def __init__(self, law=None, target=True):
        self.law = PID() if law is None else law
        self.steps, self.inits = [], []
        if not target:  # a law whose step has no target parameter
            self.step = lambda state, r, y: self._step(state, r, y, None)

    def init(self, params, y0, r0):
        self.inits.append((y0, r0))
        return (getattr(self.law, "init_py", None) or self.law.init)(params, y0, r0)

    def _step(self, state, r, y, target):
        self.steps.append((r, y, target))
        return (getattr(self.law, "step_py", None) or self.law.step)(state, r, y, target=target)

    def step(self, state, r, y, target=None):
        return self._step(state, r, y, target)

    def set_params(self, state, params):
        return state


def _run(law, reference, seconds, setpoint_limit=True, link=None, inject=None, seed=3):
    clock = VirtualClock()
    hook = None if inject is None else (lambda loop, k: inject(loop, k))
    rt = build_loop(LoopConfig(setpoint_limit=setpoint_limit, reference="none"), sim=True, seed=seed,
                    params=P_NEW, law=law, reference=reference, link=link,
                    safety=SafetySettings(link_timeout_s=None), spin_s=0.0, freeze_gc=False, armed=True,
                    clock=clock, sleep=clock.sleep, on_cycle=hook)
    stats = rt.loop.run(seconds)
    return rt, stats


def _alpha(t):
    """Seeded random levels every 0.15 s inside the travel (steps far beyond the limit's reach)."""
    rng = np.random.default_rng(int(t / 0.15) + 101)
    return float(rng.uniform(8.0, 80.0)) * DEG


@pytest.mark.parametrize("law", [PID(), MPC_PI], ids=["pid", "mpc"])
def test_the_law_gets_the_shaped_reference_and_the_target(law):
    rec = Recorder(law)
    rt, _ = _run(rec, _alpha, 0.9)
    assert rt.monitor.ok
    r, y, target = (np.array(c, dtype=float) for c in zip(*rec.steps))
    alpha = np.array([_alpha(k * 0.002) for k in range(len(r))])
    assert np.array_equal(target, alpha)  # the target is α_ref itself, every period
    y0, r0 = rec.inits[0]
    assert r0 == y0  # the law's state is built at the plate, and the limit starts there
    # the ADS1115s have no conversion before the first cycle (0 V, out of range): not an angle,
    # the coasted plate's rest is taken
    assert y0 == float(P_NEW.theta_lh)
    ref = shape_reference(np.r_[r0, alpha], DEFAULT_REF_RATE_DEG_S, 0.002)[1:]  # the benchmarks' scan
    assert np.abs(r - ref).max() <= 1e-12
    assert np.abs(np.diff(np.r_[r0, r])).max() <= STEP * (1 + 1e-12)  # 400 °/s, never faster
    # and it reaches each level it has time for (|Δ| ≤ limit·periods) and holds it to the next
    edges = np.r_[0, np.flatnonzero(np.diff(alpha)) + 1, len(alpha)]
    reached = 0
    for a, b in zip(edges[:-1], edges[1:]):
        start = r0 if a == 0 else r[a - 1]
        if abs(alpha[a] - start) <= STEP * (b - a - 1):
            reached += 1
            assert r[b - 1] == alpha[a]
    assert reached >= 3
    assert abs(rt.rig.sim.theta - alpha[-1]) < 1.0 * DEG  # the plate follows


def test_a_refused_local_target_keeps_the_last_accepted_one():
    """20°, then 60° for 20 ms, then outside the travel: the law keeps heading to 60° (the target
    stays, r ramps to it at the limit and holds), each refused sample is counted."""
    def alpha(t):
        return (20.0 if t < 0.3 else 60.0 if t < 0.32 else (math.nan if t < 0.4 else 300.0)) * DEG

    rec = Recorder()
    rt, stats = _run(rec, alpha, 0.8)
    assert rt.monitor.ok
    r, _y, target = (np.array(c, dtype=float) for c in zip(*rec.steps))
    k0 = int(round(0.3 / 0.002))
    assert np.all(target[k0:] == 60.0 * DEG)
    assert np.all(np.diff(r[k0:]) >= 0) and r[-1] == 60.0 * DEG
    assert stats.refused_references == len(r) - int(round(0.32 / 0.002))
    assert abs(rt.rig.sim.theta / DEG - 60.0) < 1.0


def test_a_refused_host_target_keeps_the_last_accepted_one():
    """A REFERENCE frame outside [0, 100] % after a good one: the target stays the good one."""
    host, pi_end, _ = open_pty_pair()
    good = 100 * (50.0 * DEG - P_NEW.theta_min) / (P_NEW.theta_max - P_NEW.theta_min)

    def inject(loop, k):
        host.write(P.encode_reference(k, good if k < 100 else 150.0))

    rec = Recorder()
    try:
        rt, stats = _run(rec, None, 0.6, link=PiLink(pi_end), inject=inject)
    finally:
        host.close()
    r, _y, target = (np.array(c, dtype=float) for c in zip(*rec.steps))
    sel = np.isfinite(target)
    assert sel[-1] and np.allclose(target[sel], 50.0 * DEG, atol=1e-6)  # f32 on the wire
    assert stats.refused_references > 100 and abs(r[-1] - target[-1]) == 0.0
    assert abs(rt.rig.sim.theta / DEG - 50.0) < 1.0


def test_without_a_target_the_law_holds_the_angle():
    rec = Recorder()
    rt, _ = _run(rec, None, 0.3)
    assert rt.monitor.ok
    assert all(r == y and target is None for r, y, target in rec.steps)
    assert rt.loop.ref.r == rec.steps[-1][1]  # the limit's state follows the plate, for a later target


def test_without_the_setpoint_limit_the_reference_is_applied_as_it_comes():
    rec = Recorder()
    _run(rec, _alpha, 0.4, setpoint_limit=False)
    assert rec.inits[0][1] == _alpha(0.0)
    assert all(r == _alpha(k * 0.002) and target is None for k, (r, _y, target) in enumerate(rec.steps))


def test_a_law_without_a_target_parameter_runs_without_one():
    rec = Recorder(target=False)
    assert not takes_target(rec) and takes_target(PID()) and takes_target(MPC_PI)
    rt, _ = _run(rec, _alpha, 0.3)
    assert rt.monitor.ok and all(target is None for *_, target in rec.steps)
    assert np.abs(np.diff([r for r, *_ in rec.steps])).max() <= STEP * (1 + 1e-12)  # still shaped


def test_a_pid_with_the_trend_predictor_gets_its_target_in_the_loop():
    """PID(trend=…) predicts from the targets it is given each period: in the Python loop it runs
    without a fault and the plate follows (the C runtime refuses to generate it)."""
    from mpc_throttle.control.setpoint import TrendSettings, ecu_periods

    rec = Recorder(PID(trend=TrendSettings(ecu_periods=ecu_periods(0.002))))
    rt, _ = _run(rec, _alpha, 0.9)
    assert rt.monitor.ok and all(target is not None for *_, target in rec.steps)
    assert abs(rt.rig.sim.theta - _alpha(0.898)) < 1.0 * DEG


def test_the_pi_mpc_solves_the_qp_of_the_c_runtime():
    """The catalogue's deployable MPC and the generated library's law solve the QP without the
    target's hull (the one the C runtime's prep solves), with the target as the preview: with a
    target, their step is that of MPC(with_target=False), not the target QP of the benchmarks."""
    from deploy_pi.compiled import GeneratedMPC
    from mpc_throttle.control.catalog import pi_law

    assert pi_law("mpc") == MPC_PI and GeneratedMPC.__init__.__defaults__[-1] is None
    law = pi_law("mpc")
    s = law.init(P_NEW, 0.2, 0.2)
    assert s.t_settings is None and s.t_form is None
    s_bench = MPC().init(P_NEW, 0.2, 0.2)
    assert s_bench.t_settings is not None  # the benchmarks' online MPC has the target QP
