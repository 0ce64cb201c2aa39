"""The Python supervisor and the C loop: bumpless parameter swaps through the double-buffered block,
the rings, and the watchdog both ways (SIGKILL of the loop, death or hang of the supervisor)."""

import ctypes
import math
import mmap
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
from pi_faults import K0, Harness

from deploy_pi import runtime_c as R
from deploy_pi.safety import SafetySettings
from deploy_pi.supervisor import Supervisor, prepare_runtime
from mpc_throttle import MPC, PID
from mpc_throttle.model.presets import preset
from mpc_throttle.model.sensors import DEFAULT_SENSORS, Calibration

#: the Pi's online MPC (the catalogue's deployable form): the QP the C runtime solves, the target as its preview
MPC_PI = MPC(with_target=False)

P_NEW = preset("new")
DEG = math.pi / 180
NEW_LH_DEG = math.degrees(P_NEW.theta_lh_minus)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = {}
    for c in ("pid", "mpc", "mpc-daqp", "empc"):
        out[c] = prepare_runtime(c, P_NEW, tmp_path_factory.mktemp(f"sup-{c}"))
    return out


def _cfg(controller, realtime=False, **kw):
    """In real time on this shared machine the loop has no SCHED_FIFO: its overrun threshold is
    relaxed (the runs test supervision, bench_loop measures timing)."""
    kw.setdefault("reference", R.reference_schedule("hold:30"))
    safety = SafetySettings(link_timeout_s=None, overrun_s=1.0 if realtime else 0.004)
    return R.make_config(controller, P_NEW, Calibration.of(DEFAULT_SENSORS), safety, **kw)


def _in_process(lib, controller, new=None, k_swap=None, seconds=0.8, plant=None, **kw):
    blk = R.SharedBlock(lib)
    inject = [] if new is None else [(k_swap - 1, "param_publish", 0, 0.0)]
    blk.init(_cfg(controller, sim_virtual=True, sim_seed=5, n_cycles=int(round(seconds / 0.002)), inject=inject,
                  sim_params=plant, **kw), R.pack_params(controller, P_NEW))
    if new is not None:
        blk.stage_params(R.pack_params(controller, new))
    assert blk.run() == 0
    return np.array([s.u for s in blk.pop_log()]), blk.status()


def _static_change(seed):
    """Seeded new parameters of the static part (friction, springs) within ±20 %: what the online
    estimator delivers as the throttle ages."""
    rng = np.random.default_rng(seed)
    f = lambda: float(rng.uniform(0.8, 1.2))
    return P_NEW.replace(T_c=P_NEW.T_c * f(), m_lh_minus=P_NEW.m_lh_minus * f(), m_lh_plus=P_NEW.m_lh_plus * f(),
                         k_minus=P_NEW.k_minus * f(), k_plus=P_NEW.k_plus * f()), K0 + int(rng.integers(0, 150))


SWAPS = [(preset("aged_350k"), K0), (preset("hot"), K0 + 37), (preset("cold"), K0 + 111),
         _static_change(1), _static_change(2), _static_change(3)]


@pytest.mark.parametrize("controller,law,tol",
                         [("pid", PID(), 1e-9), ("mpc", MPC_PI, 1e-4), ("mpc-daqp", MPC_PI, 1e-4)])
@pytest.mark.parametrize("swap", range(len(SWAPS)))
def test_a_parameter_swap_follows_the_python_set_params(built, controller, law, tol, swap):
    """New parameters swapped in through the double buffer at a cycle boundary: the C follows the
    Python law's set_params at the same boundary cycle by cycle (the C sim reproduces
    deploy_pi.sim bit for bit), and nothing changes before the swap."""
    new, k_swap = SWAPS[swap]
    lib = R.load_library(built[controller][1])
    u0, _ = _in_process(lib, controller)
    u1, st = _in_process(lib, controller, new, k_swap)
    assert st["param_swaps"] == 1 and st["param_swap_cycle"] == k_swap and st["fault"] == 0
    assert np.all(u1[:k_swap] == u0[:k_swap])

    def inject(h, k):
        if k == k_swap - 1:
            h.loop.runner.set_params(new)
    h = Harness(law=law, inject=inject)
    h.run(0.8)
    u_py = np.array([u for _k, _c, _l, u, *_ in h.trace])
    assert np.abs(u1 - u_py).max() <= tol, float(np.abs(u1 - u_py).max())


@pytest.mark.parametrize("swap", range(len(SWAPS)))
def test_a_pid_parameter_swap_in_the_c_loop_is_bumpless(built, swap):
    """At the swap cycle the duty differs from the run without a swap by ≤ 0.5 percentage points
    (PID.set_params: the compensation's change moves into the integrator, new gains through eq. 13)."""
    new, k_swap = SWAPS[swap]
    lib = R.load_library(built["pid"][1])
    u0, _ = _in_process(lib, "pid")
    u1, _ = _in_process(lib, "pid", new, k_swap)
    assert abs(u1[k_swap] - u0[k_swap]) <= 0.5, (u1[k_swap], u0[k_swap])


@pytest.mark.parametrize("controller", ["mpc", "mpc-daqp", "empc"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_an_mpc_parameter_swap_in_the_c_loop_is_bumpless(built, controller, seed):
    """A seeded fleet throttle run by the C loop's MPC built for ``new``; the supervisor's double
    buffer swaps in the throttle's true parameters at a seeded cycle of a hold (the plate at its
    reference).  At the swap cycle the duty differs from the run without the swap by ≤ 0.5
    percentage points, although the compensation moves by more (MPC.set_params: the disturbance
    estimate and the last input beyond the compensation are rebased at the last (r, θ̂))."""
    from mpc_throttle.control.compensation import compensation
    from mpc_throttle.control.mpc import MPCSettings
    from mpc_throttle.model.fleet import sample_fleet

    lib = R.load_library(built[controller][1])
    rng = np.random.default_rng(seed)
    moved = 0
    for truth in sample_fleet(2, seed).members:
        deg = float(rng.choice([NEW_LH_DEG - 2.5, NEW_LH_DEG + 1.5, 25.0, 40.0]))
        ref = R.reference_schedule(f"hold:{deg}")
        k_swap = K0 + int(rng.integers(0, 150))
        u0, _ = _in_process(lib, controller, plant=truth, reference=ref)
        u1, st = _in_process(lib, controller, truth, k_swap, plant=truth, reference=ref)
        assert st["param_swaps"] == 1 and st["param_swap_cycle"] == k_swap and st["fault"] == 0
        assert np.all(u1[:k_swap] == u0[:k_swap])
        assert abs(u1[k_swap] - u0[k_swap]) <= 0.5, (deg, k_swap, u1[k_swap], u0[k_swap])
        comp = MPCSettings().compensation
        r = deg * DEG
        moved += abs(compensation(truth, r, r, comp) - compensation(P_NEW, r, r, comp)) > 0.5
    assert moved >= 1  # the swap moves the compensation by more than the tolerance


def _wait(pred, timeout, step=0.0005):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(step)
    return pred()


def _driving(blk):
    st = blk.status()
    return st["duty"] > 1.0 and (st["pin_in1"] or st["pin_in2"])


def _coasted(st):
    return st["duty"] == 0.0 and st["pin_in1"] == 0 and st["pin_in2"] == 0


def test_a_supervised_real_time_run_holds_the_reference_and_logs(built, tmp_path):
    prog, lib = built["pid"]
    sup = Supervisor(prog, lib, _cfg("pid", True, sup_timeout_s=0.5, reference=R.reference_schedule("hold:35")),
                     R.pack_params("pid", P_NEW), log_path=str(tmp_path / "log.csv"),
                     health_path=str(tmp_path / "health.json"), loop_timeout_s=0.5)
    sup.start()
    stats = sup.run(1.5)
    assert stats.loop_exit == 0 and stats.watchdog_coasts == 0 and stats.faults == 0
    assert stats.samples == stats.cycles >= 700
    st = sup.status_at_stop
    assert abs(st["theta"] / DEG - 35.0) < 0.5 and _coasted(st)  # held 35°, coasted on QUIT
    rows = [ln for ln in (tmp_path / "log.csv").read_text().splitlines() if ln and ln[0].isdigit()]
    assert len(rows) == stats.cycles
    assert '"runtime": "c"' in (tmp_path / "health.json").read_text()


def test_sigkill_of_the_loop_is_coasted_by_the_supervisor_within_100_ms(built):
    prog, lib = built["pid"]
    # 50 ms: the coast still comes within 100 ms of the kill, and a stall of this loaded machine
    # before the kill is not taken for a dead loop
    sup = Supervisor(prog, lib, _cfg("pid", True, sup_timeout_s=0.5), R.pack_params("pid", P_NEW), loop_timeout_s=0.05)
    sup.start()
    done = threading.Event()
    th = threading.Thread(target=lambda: sup.run(stop=done.is_set), daemon=True)
    th.start()
    try:
        assert _wait(lambda: _driving(sup.block), 2.0)  # holding 30° needs a duty
        t_kill = time.monotonic_ns()
        os.kill(sup.pid, signal.SIGKILL)
        assert _wait(lambda: sup.stats.watchdog_coast_ns is not None, 0.5)
        assert (sup.stats.watchdog_coast_ns - t_kill) * 1e-9 <= 0.100
    finally:
        done.set()
        th.join(5)
    assert _coasted(sup.status_at_stop)  # the pins the dead loop left driving, coasted by the supervisor
    assert sup.stats.loop_exit == -signal.SIGKILL and sup.stats.watchdog_coasts == 1


def test_a_hung_supervisor_is_coasted_by_the_loop_within_100_ms(built):
    """The supervisor stops beating (a hang): the loop latches SUPERVISOR and coasts."""
    prog, lib = built["pid"]
    sup = Supervisor(prog, lib, _cfg("pid", True, sup_timeout_s=0.05), R.pack_params("pid", P_NEW), period_s=0.002,
                     loop_timeout_s=0.5)
    sup.start()
    try:
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            sup.poll()
            time.sleep(0.002)
        assert _driving(sup.block)
        sup.block.beat()
        t_last = time.monotonic_ns()  # no beat from here on
        assert _wait(lambda: _coasted(sup.block.status()), 0.5)
        t_coast = time.monotonic_ns()
        st = sup.block.status()
        assert int(st["fault"]) & R.FAULT_SUPERVISOR
        assert (t_coast - t_last) * 1e-9 <= 0.100
    finally:
        sup.stop()


def test_sigkill_of_the_supervisor_process_coasts_the_loop_within_100_ms(built, tmp_path):
    """A supervisor process with its C loop; SIGKILL to the supervisor only: the loop coasts (the
    kernel's parent-death signal, and the heartbeat behind it) and exits."""
    prog, lib = built["pid"]
    script = textwrap.dedent(f"""
        import sys, time
        from deploy_pi import runtime_c as R
        from deploy_pi.safety import SafetySettings
        from deploy_pi.supervisor import Supervisor
        from mpc_throttle.model.presets import preset
        from mpc_throttle.model.sensors import DEFAULT_SENSORS, Calibration
        p = preset("new")
        cfg = R.make_config("pid", p, Calibration.of(DEFAULT_SENSORS),
                            SafetySettings(link_timeout_s=None, overrun_s=1.0),
                            reference=R.reference_schedule("hold:30"), sup_timeout_s=0.05)
        sup = Supervisor({str(prog)!r}, {str(lib)!r}, cfg, R.pack_params("pid", p), period_s=0.002)
        sup.start()
        print(sup._path, sup.pid, flush=True)
        sup.run()
    """)
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, env=env, cwd=str(tmp_path))
    path = None
    try:
        line = proc.stdout.readline().decode().split()
        path, loop_pid = line[0], int(line[1])
        lib_ = R.load_library(lib)
        size = int(lib_.rt_sizeof(0))
        with open(path, "r+b") as fh:
            mm = mmap.mmap(fh.fileno(), size)
        buf = ctypes.c_char.from_buffer(mm)
        ptr = ctypes.cast(ctypes.addressof(buf), ctypes.c_void_p)
        vals = (ctypes.c_double * len(R.STATUS_FIELDS))()

        def status():
            lib_.rt_status(ptr, vals, len(vals))
            return dict(zip(R.STATUS_FIELDS, list(vals)))

        assert _wait(lambda: status()["duty"] > 1.0, 3.0)
        t_kill = time.monotonic_ns()
        proc.send_signal(signal.SIGKILL)
        assert _wait(lambda: _coasted(status()), 0.5)
        assert (time.monotonic_ns() - t_kill) * 1e-9 <= 0.100
        assert _wait(lambda: int(status()["state"]) & R.STATE["exited"], 2.0)  # and it ended itself
        del buf
        mm.close()

        def gone():
            try:
                with open(f"/proc/{loop_pid}/stat") as fh:
                    return fh.read().split()[2] == "Z"  # a zombie: exited, its parent was killed
            except FileNotFoundError:
                return True
        assert _wait(gone, 2.0)
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
        if path and os.path.exists(path):
            os.unlink(path)


@pytest.mark.parametrize("runtime", ["c", "c-daqp", "python"])
def test_deploy_pi_run_sim_with_either_runtime(tmp_path, capsys, runtime):
    """``deploy-pi run --sim --runtime c`` (the default for pid/mpc/empc) and the Python loop as
    the reference and fallback: both hold the reference and write the same kind of log and health."""
    import json

    from deploy_pi.cli import main
    from identification.logs import read_log

    log, health = tmp_path / "run.csv", tmp_path / "health.json"
    controller = "mpc" if runtime == "c-daqp" else "pid"
    rc = main(["run", "--sim", "--runtime", runtime, "--controller", controller, "--duration", "1.5",
               "--reference", "hold:40", "--log", str(log), "--health", str(health), "--overrun-ms", "500"])
    out = capsys.readouterr().out
    assert rc == 0, out
    cycles = int(out.split("deploy-pi run: ")[1].split(" cycles")[0])
    lg = read_log(log)
    # every cycle run is logged; a loaded machine's stalls skip releases (timing is bench_loop's)
    assert len(lg) == cycles >= 150 and abs(lg.theta_deg[-1] - 40.0) < 1.0
    h = json.loads(health.read_text())
    assert h["faults"] == 0 and h["controller"] == controller and (h.get("runtime") == "c") == (runtime != "python")
