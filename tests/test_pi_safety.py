"""Each safety fault, injected into the loop on simulated hardware (virtual time): the motor
coasts within 2 cycles, the fault latches, and only an explicit command restarts it."""

import math

import pytest

from deploy_pi import protocol as P
from deploy_pi.link import PiLink, open_pty_pair
from deploy_pi.loop import ControlLoop, LoopError, LoopSettings
from deploy_pi.rig import sim_rig
from deploy_pi.safety import Fault, SafetyError, SafetyMonitor, SafetySettings
from deploy_pi.sim import VirtualClock
from mpc_throttle import PID
from mpc_throttle.model.presets import preset

P_NEW = preset("new")
DEG = math.pi / 180




class Harness:
    def __init__(self, law=None, ref_deg=30.0, safety=SafetySettings(link_timeout_s=None), link=False,
                 inject=None, mode="onboard"):
        self.clock = VirtualClock()
        self.rig = sim_rig(P_NEW, seed=5, clock=self.clock)
        self.monitor = SafetyMonitor(safety, P_NEW.theta_min, P_NEW.theta_max)
        self.host = None
        self.host_decoder, self.received = P.FrameDecoder(), []
        pi_link = None
        if link:
            self.host, pi_end, _ = open_pty_pair()
            pi_link = PiLink(pi_end)
        self.ref_deg = ref_deg
        self.inject = inject
        self.trace = []
        self.loop = ControlLoop(
            self.rig.io, self.rig.calibration, P_NEW, self.monitor,
            LoopSettings(spin_s=0.0, freeze_gc=False, mode=mode), law=PID() if law is None else law,
            reference=lambda t: self.ref_deg(t) * DEG if callable(self.ref_deg) else self.ref_deg * DEG,
            link=pi_link, on_cycle=self._on_cycle, clock=self.clock, sleep=self.clock.sleep)

    def _on_cycle(self, loop, k):
        g = self.rig.gpio
        self.trace.append((k, loop.coasting, int(self.monitor.latched), g.u, g.pins.get(17, 0), g.pins.get(18, 0),
                           g.pins.get(27, 0)))
        if self.host is not None:
            self.received += self.host_decoder.feed(self.host.read())
        if self.inject is not None:
            self.inject(self, k)

    def run(self, seconds):
        return self.loop.run(seconds)

    def first_coast_after(self, k0):
        for k, coasting, _latched, u, in1, _, in2 in self.trace:
            if k >= k0 and coasting:
                assert u == 0.0 and in1 == 0 and in2 == 0  # the bridge really lets go
                return k
        return None


K0 = 200  # injection cycle (0.4 s: the plate is at its reference by then)


def _check_coast_and_latch(h, fault, k_detect):
    k = h.first_coast_after(K0)
    assert k is not None and k - k_detect <= 1, f"coasted at {k}, fault at {k_detect}"
    assert h.monitor.latched & fault
    rep = [r for r in h.monitor.reports if r.fault & fault][0]
    assert rep.cycle - k_detect <= 1
    # latched: still coasting at the end although the cause may have gone
    assert all(c for kk, c, *_ in h.trace if kk >= k)
    return rep


def test_fault_free_run_holds_the_reference_and_never_coasts():
    h = Harness()
    h.run(1.0)
    assert h.monitor.ok and not any(c for k, c, *_ in h.trace if k > 0)
    assert abs(h.rig.sim.theta / DEG - 30.0) < 1.0


def test_sensor_disagreement():
    def inject(h, k):
        if k == K0 - 1:  # sensor 2 now reads 6° more than the plate
            pot = h.rig.sim.sensors.second
            h.rig.sim.sensor_override[1] = pot.volts(h.rig.sim.theta + 6 * DEG)
    h = Harness(inject=inject)
    h.run(0.8)
    rep = _check_coast_and_latch(h, Fault.SENSOR_DISAGREE, K0 + 1)
    assert "disagree" in rep.detail


def test_open_sensor():
    def inject(h, k):
        if k == K0 - 1:
            h.rig.sim.sensor_override[0] = 0.0  # wiper open, pulled down
    h = Harness(inject=inject)
    h.run(0.8)
    _check_coast_and_latch(h, Fault.SENSOR1_RANGE, K0 + 1)


def test_stuck_plate():
    def inject(h, k):
        if k == K0 - 1:
            h.rig.sim.stuck = True
            h.ref_deg = 70.0
    h = Harness(inject=inject)
    h.run(1.0)
    window = int(round(SafetySettings().stuck_time_s / 0.002))
    rep = [r for r in h.monitor.reports if r.fault & Fault.STUCK]
    assert rep and K0 <= rep[0].cycle <= K0 + window + 5
    _check_coast_and_latch(h, Fault.STUCK, rep[0].cycle)
    assert h.monitor.reports[0].fault == Fault.STUCK  # detected before the slower tracking window


def test_free_plate_on_the_same_step_is_not_stuck():
    def inject(h, k):
        if k == K0 - 1:
            h.ref_deg = 70.0
    h = Harness(inject=inject)
    h.run(1.0)
    assert h.monitor.ok and abs(h.rig.sim.theta / DEG - 70.0) < 1.0


class NaNAfter:
    name = "nan-after"

    def __init__(self, k0):
        self.pid, self.k0 = PID(), k0

    def init(self, params, y0, r0):
        return (0, self.pid.init_py(params, y0, r0))

    def step(self, state, r, y):
        n, s = state
        s, u = self.pid.step_py(s, r, y)
        return (n + 1, s), (math.nan if n >= self.k0 else u)

    def set_params(self, state, params):
        return state


def test_nan_controller_output():
    h = Harness(law=NaNAfter(K0))
    h.run(0.8)
    _check_coast_and_latch(h, Fault.OUTPUT, K0)


def test_overrun():
    def inject(h, k):
        if k == K0 - 1:
            h.clock.t += 0.010  # the cycle's work took 10 ms
    h = Harness(inject=inject)
    stats = h.run(0.8)
    rep = [r for r in h.monitor.reports if r.fault & Fault.OVERRUN][0]
    assert rep.cycle <= K0 + 6  # the next cycle that ran (the skipped releases are counted)
    assert stats.misses >= 4 and stats.skipped >= 3
    k = h.first_coast_after(K0)
    assert k == rep.cycle  # the first cycle after the stall already coasts


def test_link_loss_and_explicit_restart():
    def inject(h, k):
        if k < K0 - 1 or k > K0 + 150:
            h.host.write(P.encode_reference(k, 100 * 30.0 / 85.0))
        if k == K0 + 150:
            h.host.write(P.encode_command(0, P.Command.CLEAR_FAULTS))
    h = Harness(link=True, inject=inject, safety=SafetySettings(link_timeout_s=0.1))
    h.run(1.2)
    k_lost = K0 - 1 + 50  # last frame read at cycle K0-1, 100 ms later the timeout
    rep = [r for r in h.monitor.reports if r.fault & Fault.LINK][0]
    assert abs(rep.cycle - k_lost) <= 2
    k = h.first_coast_after(K0)
    assert k - rep.cycle <= 1
    # stays coasting (latched) while the host is back but has not cleared ...
    assert all(c for kk, c, *_ in h.trace if rep.cycle <= kk <= K0 + 150)
    # ... and drives again after the explicit CLEAR_FAULTS
    assert not h.trace[-1][1] and h.monitor.ok
    assert abs(h.rig.sim.theta / DEG - 30.0) < 1.5
    # the host was told: a FAULT frame with the LINK bit came back
    faults = [P.decode_payload(f) for f in h.received if f.type == P.MsgType.FAULT]
    assert any(bits & Fault.LINK and abs(cycle - rep.cycle) <= 1 for bits, cycle in faults)
    assert faults[-1][0] == 0  # and the clear
    telem = [P.decode_payload(f) for f in h.received if f.type == P.MsgType.TELEMETRY]
    assert len(telem) > 500 and h.host_decoder.stats.crc_errors == 0
    assert telem[-1][0] == pytest.approx(100 * 30.0 / 85.0, abs=2.0)  # angle % of travel


def test_settings_errors():
    with pytest.raises(SafetyError, match="debounce"):
        SafetySettings(debounce=0)
    with pytest.raises(LoopError, match="needs a serial link"):
        h = Harness()
        ControlLoop(h.rig.io, h.rig.calibration, P_NEW, h.monitor, LoopSettings(mode="remote"))


def test_remote_io_stale_pwm_is_not_held():
    """Remote I/O: a host stall longer than command_timeout_s drops the duty to 0 (not held at
    its last value), before the link fault latches."""
    def inject(h, k):
        if k == 1:
            h.host.write(P.encode_command(0, P.Command.MODE_REMOTE_IO) + P.encode_command(1, P.Command.CLEAR_FAULTS))
        if 2 <= k < K0:
            h.host.write(P.encode_pwm(k, 45.0))
    h = Harness(link=True, inject=inject, safety=SafetySettings(link_timeout_s=0.1), mode="onboard")
    h.run(0.8)
    u_at = {k: u for k, _, _, u, *_ in h.trace}
    assert u_at[K0 - 1] == pytest.approx(45.0)
    assert u_at[K0 + 3] == pytest.approx(45.0) or u_at[K0 + 3] == 0.0
    assert all(u_at[k] == 0.0 for k in range(K0 + 7, K0 + 45))  # 10 ms later: no duty, still armed
    assert not any(c for k, c, *_ in h.trace if K0 + 7 <= k < K0 + 45)
    rep = [r for r in h.monitor.reports if r.fault & Fault.LINK][0]
    assert K0 + 45 <= rep.cycle <= K0 + 55 and h.trace[-1][1]  # then the link fault latches


def test_i2c_failure():
    def inject(h, k):
        if k == K0 - 1:
            def fail(*a, **kw):
                raise OSError(121, "Remote I/O error")
            h.rig.bus.read_i2c_block_data = fail
    h = Harness(inject=inject)
    h.run(0.6)
    _check_coast_and_latch(h, Fault.ADC, K0)


def test_parameter_updates_over_the_link():
    def inject(h, k):
        if k == 1:
            h.host.write(P.encode_command(0, P.Command.CLEAR_FAULTS))
        if 2 <= k:
            h.host.write(P.encode_reference(k, 100 * 30.0 / 85.0))
        if k == 100:
            h.host.write(P.encode_param(1, 3, 0.30))  # index 3 = T_c [N·m]
        if k == 150:
            h.host.write(P.encode_param(2, 3, -1.0))  # not a friction torque: refused
    h = Harness(link=True, inject=inject, safety=SafetySettings(link_timeout_s=0.1))
    h.loop.armed = False
    h.run(0.5)
    assert h.loop.params.T_c == pytest.approx(0.30, rel=1e-6)  # float32 on the wire
    assert h.loop.runner.state.params.T_c == pytest.approx(0.30, rel=1e-6)  # the controller has it
    assert h.monitor.ok and abs(h.rig.sim.theta / DEG - 30.0) < 1.0
    beats = [P.decode_payload(f)[0] for f in h.received if f.type == P.MsgType.PI_HEARTBEAT]
    assert beats[:1] == [0]


class RaisesAfter(NaNAfter):
    def step(self, state, r, y):
        n, s = state
        if n >= self.k0:
            raise FloatingPointError("QP solver diverged")
        s, u = self.pid.step_py(s, r, y)
        return (n + 1, s), u


def test_a_controller_that_raises_faults_instead_of_killing_the_loop():
    h = Harness(law=RaisesAfter(K0))
    h.run(0.8)
    rep = _check_coast_and_latch(h, Fault.OUTPUT, K0)
    assert "FloatingPointError" in rep.detail and h.trace[-1][0] > K0 + 100  # the loop ran on
