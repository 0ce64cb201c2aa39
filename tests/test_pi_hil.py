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
    # Link timeout 1 s and overrun 0.5 s (not 0.1 s and 4 ms): here the host is an ordinary thread
    # sharing the loop's process (GIL) on a loaded machine; the link fault is tested in test_pi_safety.
    monitor = SafetyMonitor(SafetySettings(link_timeout_s=1.0, overrun_s=0.5), P_NEW.theta_min, P_NEW.theta_max)
    loop = ControlLoop(rig.io, rig.calibration, P_NEW, monitor,
                       LoopSettings(realtime_priority=40, armed=False), law=PID(), link=PiLink(pi_port))
    th = threading.Thread(target=loop.run, args=(4.0,))
    th.start()
    ref = _reference(3.0)
    try:
        # remote I/O: the host closes the loop, so it runs SCHED_FIFO below the loop's 40, as
        # `deploy-pi hil --remote --rt-priority` does (where not permitted, as it is)
        res = HILClient(host_port, P_NEW).run(ref, law=PID() if remote else None,
                                              realtime_priority=30 if remote else None)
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
    if remote:
        # Host and Pi share one process (one GIL) on a loaded machine, and in remote I/O every
        # host stall is inside the control loop — so here the check is the protocol itself: the
        # duty the Pi reports applying is, sample by sample, one the host sent a few (16) periods
        # earlier (float32), and the plate went where the host's controller drove it.  Judged at
        # the periods where the host kept its schedule over those 16: a host its machine stalled
        # catches up back to back, and then 16 of its periods are no longer 32 ms.
        sent = res.u_cmd.astype(np.float32)
        judged = [k for k in np.nonzero(res.on_time(16))[0] if k >= 50 and np.isfinite(res.u[k])]
        ok = [np.any(sent[max(0, k - 16):k] == np.float32(res.u[k])) for k in judged]
        assert len(judged) >= 250, f"the host kept its schedule at only {len(judged)} periods"
        assert np.mean(ok) > 0.8, np.mean(ok)
        sel = (res.t > 1.3) & (res.t < 1.6) & res.on_time(16)
        assert np.median(np.abs(np.degrees(res.theta[sel]) - 55)) < 5.0
    else:
        for lo, hi, deg in [(1.3, 1.6, 55), (2.2, 2.4, 25), (2.8, 3.0, 5)]:
            sel = (res.t > lo) & (res.t < hi)
            e = np.abs(np.degrees(res.theta[sel]) - deg)  # robust figures: a machine stall may show
            assert np.median(e) < 0.75 and np.mean(e < 1.5) > 0.9, (deg, np.median(e), monitor.reports)
    assert remote or f["rms_error_deg"] < 3.0
    # after the session the host sent STOP: the Pi coasts, without a fault (the link was not armed)
    assert loop.coasting and monitor.ok and not loop.armed, monitor.reports
    assert abs(math.degrees(loop.theta) - 10.0) < 3.0  # the springs took it back to limp-home
    if remote:
        assert loop.mode == "remote"
    assert all(bits == 0 or not bits & Fault.LINK for bits, _ in res.fault_frames)


def test_hil_rejects_a_bad_reference():
    host_port, pi_port, _ = open_pty_pair()
    with pytest.raises(HILError, match="finite"):
        HILClient(host_port, P_NEW).run(np.array([0.1, math.nan]))


@pytest.mark.parametrize("mode", ["onboard", "remote"])
def test_cli_hil_against_cli_run_over_a_pty(tmp_path, mode):
    """`deploy-pi run --sim --pty` in its own process, `deploy-pi hil` here, on the pty it serves."""
    import subprocess
    import sys

    from deploy_pi.cli import main

    ref_csv = tmp_path / "ref.csv"
    t = np.arange(0.0, 2.0, 0.01)
    ref_csv.write_text("time_s,alpha_ref_deg\n" + "".join(f"{a:.2f},{30.0 if a > 0.3 else 10.0}\n" for a in t))
    pi = subprocess.Popen([sys.executable, "-m", "deploy_pi.cli", "run", "--sim", "--pty", "--duration", "4.5",
                           "--overrun-ms", "500", "--rt-priority", "40", "--mode", mode],
                          stdout=subprocess.PIPE, text=True)
    # remote I/O: the host closes the loop, so it runs SCHED_FIFO below the Pi's 40 (when permitted)
    try:
        line = pi.stdout.readline()
        assert "serving the simulated UART on /dev/pts/" in line, line
        port = line.split()[-1]
        out = tmp_path / "hil.csv"
        args = ["hil", "--port", port, "--reference-csv", str(ref_csv), "--out", str(out)]
        assert main(args + (["--remote", "--rt-priority", "30"] if mode == "remote" else [])) == 0
    finally:
        rest = pi.communicate(timeout=30)[0]
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    rows = data[:, 0] > 1.5
    if mode == "remote":  # judged where the host kept its schedule for 16 periods (as test_hil_session)
        late_ms = data[:, 5]
        bad = np.concatenate([[0], np.cumsum(late_ms >= 1e3 * (data[1, 0] - data[0, 0]))])  # a period late
        k = np.arange(len(late_ms))
        rows &= bad[k + 1] - bad[np.maximum(k - 16, 0)] == 0
        assert rows.sum() >= 50, f"the host kept its schedule at only {rows.sum()} periods after 1.5 s"
    late = np.abs(data[rows, 2] - 30.0)  # the angle the Pi reported, on the reference
    # remote I/O: the host (this process) closes the loop through the link, so a looser bound
    med, band = (2.5, 4.0) if mode == "remote" else (1.0, 2.0)
    assert np.median(late) < med and np.mean(late < band) > 0.8, (np.median(late), np.mean(late < band))
    assert int(data[-1, 4]) & 0x1FF == 0  # status: no fault latched
    assert "final angle" in rest
