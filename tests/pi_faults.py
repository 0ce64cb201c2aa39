"""The Python loop on simulated hardware with fault injections, shared by the safety tests of both
loops: the Harness (virtual time, a trace of every cycle), the injection cycle K0, the misbehaving
laws and the injections themselves (sensor glitches, I2C failures)."""

import math

from deploy_pi import protocol as P
from deploy_pi.link import PiLink, open_pty_pair
from deploy_pi.runtime import LoopConfig, build_loop
from deploy_pi.safety import SafetySettings
from deploy_pi.sim import VirtualClock
from mpc_throttle import PID
from mpc_throttle.model.presets import preset

P_NEW = preset("new")
DEG = math.pi / 180


class Harness:
    def __init__(self, law=None, ref_deg=30.0, safety=SafetySettings(link_timeout_s=None), link=False,
                 inject=None, mode="onboard"):
        self.clock = VirtualClock()
        self.host = None
        self.host_decoder, self.received = P.FrameDecoder(), []
        pi_link = None
        if link:
            self.host, pi_end, _ = open_pty_pair()
            pi_link = PiLink(pi_end)
        self.ref_deg = ref_deg
        self.inject = inject
        self.trace = []
        self.rt = build_loop(
            LoopConfig(mode=mode), sim=True, seed=5, params=P_NEW, law=PID() if law is None else law,
            reference=lambda t: self.ref_deg(t) * DEG if callable(self.ref_deg) else self.ref_deg * DEG,
            link=pi_link, safety=safety, spin_s=0.0, freeze_gc=False, armed=True, clock=self.clock,
            sleep=self.clock.sleep, on_cycle=self._on_cycle)
        self.rig, self.monitor, self.loop = self.rt.rig, self.rt.monitor, self.rt.loop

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


def check_coast_and_latch(h, fault, k_detect):
    k = h.first_coast_after(K0)
    assert k is not None and k - k_detect <= 1, f"coasted at {k}, fault at {k_detect}"
    assert h.monitor.latched & fault
    rep = [r for r in h.monitor.reports if r.fault & fault][0]
    assert rep.cycle - k_detect <= 1
    # latched: still coasting at the end although the cause may have gone
    assert all(c for kk, c, *_ in h.trace if kk >= k)
    return rep


class NaNAfter:
    name = "nan-after"

    def __init__(self, k0):
        self.pid, self.k0 = PID(), k0

    def init(self, params, y0, r0):
        return (0, self.pid.init_py(params, y0, r0))

    def step(self, state, r, y, target=None):
        n, s = state
        s, u = self.pid.step_py(s, r, y, target=target)
        return (n + 1, s), (math.nan if n >= self.k0 else u)

    def set_params(self, state, params):
        return state


class RaisesAfter(NaNAfter):
    def __init__(self, k0, exc=None):
        super().__init__(k0)
        self.exc = FloatingPointError("QP solver diverged") if exc is None else exc

    def step(self, state, r, y, target=None):
        n, s = state
        if n >= self.k0:
            raise self.exc
        s, u = self.pid.step_py(s, r, y, target=target)
        return (n + 1, s), u


def glitch(kind, k0, cycles=1):
    """An injection: sensor 1 open (0 V), sensor 1 at the 5 V rail, or sensor 2 reading 6° more,
    for the reads of cycles k0 … k0+cycles−1 (None: from k0 on, never cleared)."""
    def inject(h, k):
        sim = h.rig.sim
        if k == k0 - 1 or (cycles is None and k >= k0 - 1):
            if kind == "open":
                sim.sensor_override[0] = 0.0
            elif kind == "rail":
                sim.sensor_override[0] = 5.0
            else:
                sim.sensor_override[1] = sim.sensors.second.volts(sim.theta + 6 * DEG)
        elif cycles is not None and k == k0 - 1 + cycles:
            sim.sensor_override.clear()
    return inject


def i2c_fail(times=None, k0=K0):
    """An injection: from the reads of cycle k0 on, the I2C transfer fails ``times`` times (None:
    always) with a NACK, then works again."""
    def inject(h, k):
        if k == k0 - 1:
            real = h.rig.bus.read_i2c_block_data
            left = [times]

            def flaky(*a, **kw):
                if times is None or left[0] > 0:
                    left[0] = None if times is None else left[0] - 1
                    raise OSError(121, "Remote I/O error")
                return real(*a, **kw)
            h.rig.bus.read_i2c_block_data = flaky
    return inject
