"""A HIL session over a real pty pair: host client ↔ Pi loop (simulated hardware, real time)."""

import math
import threading

import numpy as np
import pytest

from deploy_pi.host import HILClient, HILError
from deploy_pi.link import PiLink, open_pty_pair
from deploy_pi.loop import ControlLoop, LoopSettings
from deploy_pi.rig import sim_rig
from deploy_pi.safety import Fault, SafetyMonitor, SafetySettings
from mpc_throttle import PID
from mpc_throttle.model.presets import preset

P_NEW = preset("new")


def _reference(seconds):
    """A drive-cycle-like α_ref: limp-home, a ramp up, a hold, a tip-out below limp-home [rad]."""
    t = np.arange(int(seconds / 0.002)) * 0.002
    deg = np.interp(t, [0, 0.3, 0.8, 1.6, 1.7, 2.4, 2.5, 3.0], [10, 10, 55, 55, 25, 25, 5, 5])
    return np.radians(deg)


def _session(remote):
    host_port, pi_port, name = open_pty_pair()
    rig = sim_rig(P_NEW, seed=2)
    monitor = SafetyMonitor(SafetySettings(link_timeout_s=0.1, overrun_s=0.05), P_NEW.theta_min, P_NEW.theta_max)
    loop = ControlLoop(rig.io, rig.calibration, P_NEW, monitor,
                       LoopSettings(realtime_priority=40, armed=False), law=PID(), link=PiLink(pi_port))
    th = threading.Thread(target=loop.run, args=(4.0,))
    th.start()
    ref = _reference(3.0)
    try:
        res = HILClient(host_port, P_NEW).run(ref, law=PID() if remote else None)
    finally:
        th.join()
        host_port.close()
    return res, loop, monitor, name


@pytest.mark.parametrize("remote", [False, True], ids=["onboard", "remote-io"])
def test_hil_session_over_a_pty(remote):
    res, loop, monitor, name = _session(remote)
    assert name.startswith("/dev/pts/")
    f = res.figures(settle_s=0.2)
    print(f"\n{'remote' if remote else 'onboard'}: {f}")
    assert res.decoder.crc_errors == 0 and res.telemetry_frames > 1000
    # the angle the Pi returned follows the reference: small lag on the ramps, on it in the holds.
    # Remote I/O closes the loop through the link (angle of cycle k, PWM applied at k + 1 or + 2):
    # 2–4 ms of extra dead time, which the PID tuned for the on-board loop answers with a small
    # limit cycle — the reason the on-board mode exists.
    # The host is not a real-time thread either, so the remote bound is loose (max 7°, RMS 3°).
    tol_max, tol_rms = (7.0, 3.0) if remote else (1.5, 0.75)
    for lo, hi, deg in [(1.3, 1.6, 55), (2.2, 2.4, 25), (2.8, 3.0, 5)]:
        sel = (res.t > lo) & (res.t < hi)
        e = np.degrees(res.theta[sel]) - deg
        assert np.max(np.abs(e)) < tol_max and np.sqrt(np.mean(e**2)) < tol_rms, (deg, remote)
    assert f["rms_error_deg"] < 5.0
    # after the session the host sent STOP: the Pi coasts, without a fault (the link was not armed)
    assert loop.coasting and monitor.ok and not loop.armed
    assert abs(math.degrees(loop.theta) - 10.0) < 3.0  # the springs took it back to limp-home
    if remote:
        assert loop.mode == "remote"
    assert all(bits == 0 or not bits & Fault.LINK for bits, _ in res.fault_frames)


def test_hil_rejects_a_bad_reference():
    host_port, pi_port, _ = open_pty_pair()
    with pytest.raises(HILError, match="finite"):
        HILClient(host_port, P_NEW).run(np.array([0.1, math.nan]))
