"""Each safety fault, injected into the loop on simulated hardware (virtual time): the motor
coasts within 2 cycles, the fault latches, and only an explicit command restarts it."""

import math

import pytest
from pi_faults import (
    DEG,
    K0,
    P_NEW,
    Harness,
    NaNAfter,
    RaisesAfter,
    check_coast_and_latch,
    glitch,
    i2c_fail,
)

from deploy_pi import protocol as P
from deploy_pi.loop import ControlLoop, LoopError, LoopSettings
from deploy_pi.safety import Fault, SafetyError, SafetySettings
from mpc_throttle import PID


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
    rep = check_coast_and_latch(h, Fault.SENSOR_DISAGREE, K0 + 1)
    assert "disagree" in rep.detail


def test_open_sensor():
    def inject(h, k):
        if k == K0 - 1:
            h.rig.sim.sensor_override[0] = 0.0  # wiper open, pulled down
    h = Harness(inject=inject)
    h.run(0.8)
    check_coast_and_latch(h, Fault.SENSOR1_RANGE, K0 + 1)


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
    check_coast_and_latch(h, Fault.STUCK, rep[0].cycle)
    assert h.monitor.reports[0].fault == Fault.STUCK  # detected before the slower tracking window


def test_free_plate_on_the_same_step_is_not_stuck():
    def inject(h, k):
        if k == K0 - 1:
            h.ref_deg = 70.0
    h = Harness(inject=inject)
    h.run(1.0)
    assert h.monitor.ok and abs(h.rig.sim.theta / DEG - 70.0) < 1.0


def test_nan_controller_output():
    h = Harness(law=NaNAfter(K0))
    h.run(0.8)
    check_coast_and_latch(h, Fault.OUTPUT, K0)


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
    h = Harness(inject=i2c_fail())
    h.run(0.6)
    check_coast_and_latch(h, Fault.ADC, K0)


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


def test_a_controller_that_raises_faults_instead_of_killing_the_loop():
    h = Harness(law=RaisesAfter(K0))
    h.run(0.8)
    rep = check_coast_and_latch(h, Fault.OUTPUT, K0)
    assert "FloatingPointError" in rep.detail and h.trace[-1][0] > K0 + 100  # the loop ran on


# ---------------------------------------------------------------- suspect samples (issue 13, point 1)
GLITCHES = ["open", "rail", "disagree"]


class HoldAt:
    """The PID, but at the given cycles it returns its previous output and keeps its state: the
    reference behaviour for a glitch ("hold the last good duty for the glitch's cycles")."""
    name = "pid-hold"

    def __init__(self, cycles):
        self.pid, self.cycles = PID(), set(cycles)

    def init(self, params, y0, r0):
        return (0, 0.0, self.pid.init_py(params, y0, r0))

    def step(self, state, r, y):
        n, u_last, s = state
        if n in self.cycles:
            return (n + 1, u_last, s), u_last
        s, u = self.pid.step_py(s, r, y)
        return (n + 1, u, s), u

    def set_params(self, state, params):
        return state


def _duties(h):
    return {k: u for k, _, _, u, *_ in h.trace}


@pytest.mark.parametrize("kind", GLITCHES)
def test_a_sensor_fault_never_puts_more_than_the_last_good_duty_on_the_motor(kind):
    h = Harness(inject=glitch(kind, K0, cycles=None), ref_deg=lambda t: 30.0 if t < 0.3 else 60.0)
    h.run(0.7)
    u = _duties(h)
    last_good = u[K0 - 1]
    assert abs(last_good) > 5.0  # the plate is moving to 60°: a real duty to hold
    assert all(abs(u[k]) <= abs(last_good) + 1e-9 for k in range(K0, K0 + 100)), \
        [u[k] for k in range(K0, K0 + 4)]
    assert all(u[k] == 0.0 for k in range(K0 + 1, K0 + 100))  # confirmed at the 2nd sample: coast


@pytest.mark.parametrize("kind", GLITCHES)
def test_a_one_cycle_glitch_at_rest_moves_the_plate_less_than_a_tenth_of_a_degree(kind):
    free = Harness()
    free.run(0.7)
    h = Harness(inject=glitch(kind, K0))
    h.run(0.7)
    assert h.monitor.ok  # one sample is not a fault
    u = _duties(h)
    assert u[K0] == pytest.approx(u[K0 - 1])  # the last good duty, held
    assert abs(h.rig.sim.plant.theta - free.rig.sim.plant.theta) < 0.1 * DEG


def _theta_trace(h):
    return [th for _, th in h.angles]


@pytest.mark.parametrize("kind", GLITCHES)
def test_a_one_cycle_glitch_during_a_move_departs_no_more_than_holding_the_last_duty(kind):
    """During a step, the trajectory with a one-cycle glitch departs from the glitch-free run by no
    more than the run that holds the last good duty for that cycle."""
    def ref(t):
        return 30.0 if t < 0.39 else 55.0

    def run(law=None, inject=None):
        h = Harness(law=law, ref_deg=ref, inject=inject)
        h.angles = []
        inner = h._on_cycle

        def on_cycle(loop, k):
            inner(loop, k)
            h.angles.append((k, h.rig.sim.plant.theta))
        h.loop.on_cycle = on_cycle
        h.run(0.8)
        return h

    free, hold = run(), run(law=HoldAt([K0]))
    glitched = run(inject=glitch(kind, K0))
    assert glitched.monitor.ok
    dev_hold = max(abs(a - b) for a, b in zip(_theta_trace(hold), _theta_trace(free)))
    dev_glitch = max(abs(a - b) for a, b in zip(_theta_trace(glitched), _theta_trace(free)))
    assert dev_glitch <= dev_hold + 1e-4 * DEG, (math.degrees(dev_glitch), math.degrees(dev_hold))
    u = _duties(glitched)
    assert u[K0] == pytest.approx(u[K0 - 1])  # the last good duty, held


def test_clear_faults_while_a_sensor_is_still_bad_never_drives():
    def inject(h, k):
        glitch("open", K0, cycles=None)(h, k)
        if k in (K0 + 50, K0 + 100, K0 + 150):
            h.host.write(P.encode_command(k, P.Command.CLEAR_FAULTS))
        h.host.write(P.encode_reference(k, 100 * 30.0 / 85.0))
    h = Harness(link=True, inject=inject, safety=SafetySettings(link_timeout_s=0.1))
    h.loop.armed = False
    h.host.write(P.encode_command(0, P.Command.CLEAR_FAULTS))
    h.run(0.9)
    u = _duties(h)
    assert abs(u[K0 - 1]) < 100.0 and any(u[k] != 0.0 for k in range(K0 - 50, K0))
    assert all(u[k] == 0.0 for k in range(K0 + 1, max(u) + 1)), [k for k in u if k > K0 and u[k]]
    assert h.monitor.latched & Fault.SENSOR1_RANGE


# ---------------------------------------------------------------- reference range (point 2)
@pytest.mark.parametrize("pct", [150.0, 1e6, -1e6, -20.0, math.nan, math.inf])
def test_a_reference_outside_the_travel_is_refused_counted_and_reported(pct):
    def inject(h, k):
        if k == 1:
            h.host.write(P.encode_command(0, P.Command.CLEAR_FAULTS))
        bad = K0 <= k < K0 + 300
        h.host.write(P.encode_reference(k, pct if bad else 100 * 30.0 / 85.0))
    h = Harness(link=True, inject=inject, safety=SafetySettings(link_timeout_s=0.1))
    h.loop.armed = False
    h.run(1.2)
    assert h.monitor.ok and h.loop.refused_references == 300  # one per frame
    telem = [P.decode_payload(f) for f in h.received if f.type == P.MsgType.TELEMETRY]
    refused = [st & (1 << 12) != 0 for _, _, st in telem]
    assert sum(refused) >= 290 and not refused[-1]  # reported while refused, cleared after
    angles = [a * 85.0 / 100 for a, _, _ in telem[K0 // 2:]]  # degrees
    assert max(abs(a - 30.0) for a in angles) < 1.0  # the previous reference stays: far from a stop
    assert all(abs(u) < 100.0 for k, _c, _l, u, *_ in h.trace if k > K0)


def test_an_out_of_range_local_reference_is_refused():
    h = Harness(ref_deg=lambda t: 30.0 if t < 0.4 else 300.0)
    h.run(1.0)
    assert h.monitor.ok and abs(h.rig.sim.theta / DEG - 30.0) < 1.0
    assert h.loop.refused_references == 300


# ---------------------------------------------------------------- every exception faults (point 3)
class Misbehaves(NaNAfter):
    def __init__(self, k0, what):
        super().__init__(k0)
        self.what = what

    def step(self, state, r, y):
        n, s = state
        if n >= self.k0:
            if self.what is None:
                return (n + 1, s), None
            raise self.what("law broke")
        s, u = self.pid.step_py(s, r, y)
        return (n + 1, s), u


@pytest.mark.parametrize("what", [TypeError, IndexError, KeyError, AttributeError, ZeroDivisionError, None])
def test_any_law_exception_or_a_none_output_latches_an_output_fault(what):
    h = Harness(law=Misbehaves(K0, what), link=True, safety=SafetySettings(link_timeout_s=None))
    stats = h.run(0.8)
    rep = check_coast_and_latch(h, Fault.OUTPUT, K0)
    assert (what.__name__ if what else "None") in rep.detail
    assert stats.cycles == 400 and stats.faults & Fault.OUTPUT  # the loop ran on and says so
    faults = [P.decode_payload(f) for f in h.received if f.type == P.MsgType.FAULT]
    assert any(bits & Fault.OUTPUT for bits, _ in faults)


def test_a_short_i2c_read_is_an_adc_fault():
    def inject(h, k):
        if k == K0 - 1:
            h.rig.bus.read_i2c_block_data = lambda *a, **kw: [0x12]  # 1 byte instead of 2
    h = Harness(inject=inject)
    stats = h.run(0.6)
    rep = check_coast_and_latch(h, Fault.ADC, K0)
    assert "ValueError" in rep.detail and stats.cycles == 300


def test_an_exception_elsewhere_in_the_cycle_latches_internal():
    class BrokenRing:
        dropped = 0

        def __init__(self, gpio):
            self.gpio, self.duty = gpio, {}

        def push(self, t, u, y):
            k = int(round(t / 0.002))
            self.duty[k] = self.gpio.u  # what the motor has after the cycle's output stage
            if k >= K0:
                raise AttributeError("ring gone")

    h = Harness(link=True, safety=SafetySettings(link_timeout_s=None))
    ring = h.loop.log = BrokenRing(h.rig.gpio)
    stats = h.run(0.8)
    rep = [r for r in h.monitor.reports if r.fault & Fault.INTERNAL][0]
    assert rep.cycle == K0 and "AttributeError: ring gone" in rep.detail and "push" in rep.detail
    assert ring.duty[K0 - 1] != 0.0 and all(ring.duty[k] == 0.0 for k in range(K0 + 1, 400))
    assert h.rig.gpio.u == 0.0 and h.loop.coasting
    assert stats.cycles == 400 and stats.faults & Fault.INTERNAL
    assert stats.first_coast_cycle == K0
    h.received += h.host_decoder.feed(h.host.read())
    faults = [P.decode_payload(f) for f in h.received if f.type == P.MsgType.FAULT]
    assert any(bits & Fault.INTERNAL for bits, _ in faults)


# ---------------------------------------------------------------- fault reports (point 4)
def test_a_nan_sensor_is_reported_as_a_sensor_fault():
    def inject(h, k):
        if k == K0 - 1:
            read = h.rig.io.read
            h.rig.io.read = lambda: (math.nan, read()[1])  # a driver that returns NaN for sensor 1
    h = Harness(inject=inject)
    h.run(0.6)
    assert h.monitor.reports[0].fault == Fault.SENSOR1_RANGE and "nan V" in h.monitor.reports[0].detail
    assert len(h.monitor.reports) == 1


def test_only_the_primary_fault_latches_while_coasting():
    """An open sensor during a hold at 70°: the plate coasts back to limp-home, 60° from its
    reference, for longer than the tracking window — that is the consequence, not a new fault."""
    def inject(h, k):
        if k == K0 - 1:
            h.ref_deg = 70.0
        if k == K0 + 200:
            h.rig.sim.sensor_override[0] = 0.0
    h = Harness(inject=inject)
    h.run(2.0)
    assert [r.fault for r in h.monitor.reports] == [Fault.SENSOR1_RANGE]
    assert abs(h.rig.sim.theta / DEG - math.degrees(P_NEW.theta_lh)) < 2.5


def test_one_i2c_nack_is_retried_in_the_cycle_two_latch():
    h = Harness(inject=i2c_fail(1))
    stats = h.run(0.6)
    assert h.monitor.ok and stats.adc_retries == 1
    h = Harness(inject=i2c_fail(2))
    h.run(0.6)
    check_coast_and_latch(h, Fault.ADC, K0)


# ---------------------------------------------------------------- slow drift (point 6)
def test_slow_drift_of_one_potentiometer_is_caught_by_the_low_pass_check():
    """Sensor 2 drifts at 0.1 °/s.  The low-pass (τ) of θ1 − θ2 lags a ramp by v·τ, so it crosses
    drift_rad at t = drift_rad/v + τ after the drift starts, with the plate (the mean) half the
    disagreement off — long before the 3° fast threshold (30 s, 1.5°)."""
    v = 0.1 * DEG
    s = SafetySettings(link_timeout_s=None)
    t_start = 0.4

    def inject(h, k):
        t = (k + 1) * 0.002
        if t >= t_start:
            sim = h.rig.sim
            sim.sensor_override[1] = sim.sensors.second.volts(sim.theta + v * (t - t_start))
    h = Harness(inject=inject, safety=s)
    h.run(t_start + 20.0)
    rep = h.monitor.reports[0]
    assert rep.fault == Fault.SENSOR_DRIFT
    expected = t_start + s.drift_rad / v + s.drift_time_s
    assert rep.time_s == pytest.approx(expected, abs=0.3)
    offset = v * (rep.time_s - t_start) / 2
    assert offset < s.disagree_rad / 2 and math.degrees(offset) < 0.85


def test_the_drift_check_does_not_trip_on_fast_full_travel_steps():
    levels = [5.0, 80.0, 10.0, 75.0, 20.0, 60.0]
    h = Harness(ref_deg=lambda t: levels[int(t / 0.5) % len(levels)])
    h.run(6.0)
    assert h.monitor.ok, h.monitor.reports
    assert abs(h.monitor._drift) < SafetySettings().drift_rad / 3
