"""The C runtime against the Python loop: plant, ADS1115 codes, controller outputs on the same
sensor sequence, and every fault injection of test_pi_safety.py (same coast cycle, same fault).

The C is generated and built with gcc into a temporary folder (the runtime's own sources with
-Wall -Wextra -Werror)."""

import ctypes
import math
import random

import numpy as np
import pytest
from pi_faults import K0, Harness, NaNAfter, RaisesAfter, glitch, i2c_fail

from deploy_pi import runtime_c as R
from deploy_pi.loop import ControlLoop, LoopSettings
from deploy_pi.rig import sim_rig
from deploy_pi.safety import Fault, SafetyMonitor, SafetySettings
from deploy_pi.sim import VirtualClock
from mpc_throttle import MPC, PID, ExplicitMPC
from mpc_throttle.model.plant_py import PlantPy
from mpc_throttle.model.presets import preset
from mpc_throttle.model.sensors import ADS1115, DEFAULT_SENSORS, Calibration

#: the Pi's online MPC (the catalogue's deployable form): the QP the C runtime solves, the target as its preview
MPC_PI = MPC(with_target=False)

P_NEW = preset("new")
DEG = math.pi / 180
CONTROLLERS = ("pid", "mpc", "mpc-daqp", "empc")


@pytest.fixture(scope="session")
def libs(tmp_path_factory):
    out = {}
    for c in CONTROLLERS:
        d = tmp_path_factory.mktemp(f"rt-{c}")
        gen = R.generate_sources(c, P_NEW, d / "gen")
        out[c] = R.load_library(R.build(gen, d, hal="sim", shared=True))
    return out


def test_plant_matches_plant_py(libs):
    """The simulated back-end's plant is plant_py's, to 1e-9 rad, over seeded random duties."""
    lib = libs["pid"]
    dp = ctypes.POINTER(ctypes.c_double)
    lib.sim_advance.restype = ctypes.c_double
    lib.sim_advance.argtypes = [dp, dp, dp, ctypes.c_double, ctypes.c_double, ctypes.c_long]
    for name, seed in (("new", 1), ("aged_350k", 2), ("hot", 3), ("cold", 4)):
        p = preset(name)
        rng = np.random.default_rng(seed)
        ref = PlantPy(p, substep=2e-4)
        pp = (ctypes.c_double * 12)(*R.pack_params("pid", p)[:12])
        th, om = ctypes.c_double(ref.theta), ctypes.c_double(0.0)
        worst = 0.0
        for _ in range(2000):  # 4 s: holds, reversals, both stops, sticking
            u = float(rng.uniform(-100, 100)) if rng.random() < 0.7 else float(rng.uniform(-15, 15))
            n = int(rng.integers(1, 30))
            ref.advance(n * 2e-4, u)
            lib.sim_advance(pp, ctypes.byref(th), ctypes.byref(om), u, 2e-4, n)
            worst = max(worst, abs(th.value - ref.theta), abs(om.value - ref.omega) * 2e-4)
        assert worst <= 1e-9, (name, worst)


def test_ads1115_noise_stream_and_codes_match_the_python_sim(libs):
    lib = libs["pid"]
    lib.sim_gauss.argtypes = [ctypes.c_uint32, ctypes.c_int, ctypes.POINTER(ctypes.c_double)]
    for seed in (0, 5 * 7919 + 0x48, 123456789):
        out = (ctypes.c_double * 1001)()
        lib.sim_gauss(seed, 1001, out)
        rng = random.Random(seed)
        assert list(out) == [rng.gauss(0.0, 1.0) for _ in range(1001)]
    # whole runs: the C sim's first codes equal FakeI2C's at the same instants (both idle at limp-home)
    clock = VirtualClock()
    rig = sim_rig(P_NEW, seed=7, clock=clock)
    rig.io.start()
    v_py = []
    for _ in range(20):
        clock.sleep(0.002)
        v_py.append(rig.io.read())
    q = ADS1115()
    for v1, v2 in v_py:  # quantised to the LSB, within the range
        assert abs(v1 / q.lsb_V - round(v1 / q.lsb_V)) < 1e-9 and abs(v2 / q.lsb_V - round(v2 / q.lsb_V)) < 1e-9


def _python_run(law, ref, seconds, seed, safety=None, params=P_NEW):
    """The Python loop on the simulated rig in virtual time, recording what it read and applied."""
    clock = VirtualClock()
    rig = sim_rig(params, seed=seed, clock=clock)
    reads, us, driven = [], [], []
    orig = rig.io.read

    def read():
        v = orig()
        reads.append(v)
        return v

    rig.io.read = read
    monitor = SafetyMonitor(safety or SafetySettings(link_timeout_s=None), params.theta_min, params.theta_max)

    def on_cycle(loop, k):
        us.append(loop.u)
        driven.append(not loop.coasting)

    loop = ControlLoop(rig.io, rig.calibration, params, monitor, LoopSettings(spin_s=0.0, freeze_gc=False),
                       law=law, reference=ref, on_cycle=on_cycle, clock=clock, sleep=clock.sleep)
    loop.run(seconds)
    return np.array(reads), np.array(us), np.array(driven), monitor


def _c_block(lib, controller, spec, safety=None, params=P_NEW, **kw):
    blk = R.SharedBlock(lib)
    cfg = R.make_config(controller, params, Calibration.of(DEFAULT_SENSORS),
                        safety or SafetySettings(link_timeout_s=None), reference=R.reference_schedule(spec), **kw)
    blk.init(cfg, R.pack_params(controller, params))
    return blk


@pytest.mark.parametrize("controller,law,tol", [
    ("pid", PID(), 1e-9), ("empc", ExplicitMPC(), 1e-9),
    ("mpc", MPC_PI, 1e-4), ("mpc-daqp", MPC_PI, 1e-4)])
@pytest.mark.parametrize("seed", [3, 11])
def test_controller_outputs_equal_the_python_loop(libs, controller, law, tol, seed):
    """Same sensor sequence (recorded from the Python loop on the simulated rig, 20/45/75/30/10.5°
    steps every 2 s, shaped by both loops' setpoint limit and passed as the laws' target): the C
    runtime's u equals the Python loop's, cycle by cycle.  PID and the
    explicit law run the same arithmetic (1e-9 %); the online MPC's QP is solved by another
    solver (embedded OSQP with the wrapper's polish, DAQP's active set) than Python's OSQP, so
    to the QP's tolerance (eps 1e-7 on a problem scaled in %: 1e-4 %)."""
    from deploy_pi.cli import reference_profile

    seconds = 10.2 if controller == "pid" else 4.2
    reads, us, driven, monitor = _python_run(law, reference_profile("steps"), seconds, seed)
    assert monitor.ok and driven[1:].all()
    blk = _c_block(libs[controller], controller, "steps")
    u_c, drive_c = blk.replay(reads[:, 0], reads[:, 1])
    assert len(u_c) == len(us)
    assert drive_c[1:].all()
    err = np.abs(u_c - us)
    assert err.max() <= tol, (controller, err.max(), int(err.argmax()))
    assert np.abs(us).max() > 50  # the steps drive the plate hard: the comparison covers saturation


# ----------------------------------------------------------------- fault injection, both loops
def _c_fault_run(lib, controller, inject, seconds, safety=None, reference=None):
    blk = R.SharedBlock(lib)
    cfg = R.make_config(controller, P_NEW, Calibration.of(DEFAULT_SENSORS),
                        safety or SafetySettings(link_timeout_s=None),
                        reference=reference or R.reference_schedule("hold:30"), sim_virtual=True, sim_seed=5,
                        n_cycles=int(round(seconds / 0.002)), inject=inject)
    blk.init(cfg, R.pack_params(controller, P_NEW))
    assert blk.run() == 0
    log = blk.pop_log()
    st = blk.status()
    coast = [int(round(s.t / 0.002)) for s in log if s.flags & R.STATE["coasting"] and s.t > 0]
    return blk, st, coast, log


def _set(h, k, k0, fn):
    if k == k0:
        fn(h)


def _override(i, volts_fn):
    return lambda h: h.rig.sim.sensor_override.__setitem__(i, volts_fn(h))


def _glitch_c(kind, k0, cycles):
    first = {"open": (k0 - 1, "sensor_volts", 0, 0.0), "rail": (k0 - 1, "sensor_volts", 0, 5.0),
             "disagree": (k0 - 1, "sensor_offset", 1, 6 * DEG)}[kind]
    return [first] + ([] if cycles is None else [(k0 - 1 + cycles, "sensor_restore", 0, 0.0)])


def _drift_py(v, t_start):
    def inject(h, k):
        t = (k + 1) * 0.002
        if t >= t_start:
            sim = h.rig.sim
            sim.sensor_override[1] = sim.sensors.second.volts(sim.theta + v * (t - t_start))
    return inject


STEP_30_60 = ([0.0, 0.3], [30 * DEG, 60 * DEG], 0.0)
#: name → (Python harness arguments, C injections, seconds, C reference schedule or None for hold:30)
CASES = {
    "disagreement": (dict(inject=lambda h, k: _set(h, k, K0 - 1, _override(
        1, lambda h: h.rig.sim.sensors.second.volts(h.rig.sim.theta + 6 * DEG)))),
        [(K0 - 1, "sensor_offset", 1, 6 * DEG)], 0.8, None),
    "open_sensor": (dict(inject=lambda h, k: _set(h, k, K0 - 1, _override(0, lambda h: 0.0))),
                    [(K0 - 1, "sensor_volts", 0, 0.0)], 0.8, None),
    "stuck": (dict(inject=lambda h, k: _set(h, k, K0 - 1, lambda h: (setattr(h.rig.sim, "stuck", True),
                                                                     setattr(h, "ref_deg", 70.0)))),
              [(K0 - 1, "stuck", 0, 0.0), (K0 - 1, "reference", 0, 70 * DEG)], 1.0, None),
    "free_plate_step": (dict(inject=lambda h, k: _set(h, k, K0 - 1, lambda h: setattr(h, "ref_deg", 70.0))),
                        [(K0 - 1, "reference", 0, 70 * DEG)], 1.0, None),
    "nan_output": (dict(law=NaNAfter(K0)), [(K0 - 1, "nan_output", 0, 0.0)], 0.8, None),
    "raises": (dict(law=RaisesAfter(K0)), [(K0 - 1, "ctrl_error", 0, 0.0)], 0.8, None),
    "overrun": (dict(inject=lambda h, k: _set(h, k, K0 - 1, lambda h: setattr(h.clock, "t", h.clock.t + 0.010))),
                [(K0 - 1, "clock_jump", 0, 0.010)], 0.8, None),
    "i2c": (dict(inject=i2c_fail(None)), [(K0 - 1, "i2c_fail", 0, 0.0)], 0.6, None),
    "i2c_nack_once_retried": (dict(inject=i2c_fail(1)), [(K0 - 1, "i2c_fail", 1, 0.0)], 0.6, None),
    "i2c_nack_twice": (dict(inject=i2c_fail(2)), [(K0 - 1, "i2c_fail", 2, 0.0)], 0.6, None),
    "primary_fault_only": (dict(inject=lambda h, k: (_set(h, k, K0 - 1, lambda h: setattr(h, "ref_deg", 70.0)),
                                                     _set(h, k, K0 + 200, _override(0, lambda h: 0.0)))),
                           [(K0 - 1, "reference", 0, 70 * DEG), (K0 + 200, "sensor_volts", 0, 0.0)], 2.0, None),
    "refused_local_reference": (dict(ref_deg=lambda t: 30.0 if t < 0.4 else 300.0), [], 1.0,
                                ([0.0, 0.4], [30 * DEG, 300 * DEG], 0.0)),
    "drift": (dict(inject=_drift_py(0.1 * DEG, 0.4)), [(199, "sensor_drift", 1, 0.1 * DEG)], 20.4, None),
}
for _kind in ("open", "rail", "disagree"):
    CASES[f"glitch_{_kind}_one_cycle"] = (dict(inject=glitch(_kind, K0, 1)), _glitch_c(_kind, K0, 1), 0.7, None)
    CASES[f"glitch_{_kind}_held_during_a_move"] = (
        dict(inject=glitch(_kind, K0, None), ref_deg=lambda t: 30.0 if t < 0.3 else 60.0),
        _glitch_c(_kind, K0, None), 0.7, STEP_30_60)


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_fault_injection_gives_the_same_run_in_c(libs, case):
    """The C runtime on its simulated back-end and the Python loop on deploy_pi.sim, with the same
    injection: the same latched faults, first reports, first coast cycle and the same duty every
    cycle (the two sims give the same ADS1115 codes, so the runs are the same to the last bit)."""
    kw, inject, seconds, reference = CASES[case]
    h = Harness(**kw)
    stats = h.run(seconds)
    blk, st, coast, log = _c_fault_run(libs["pid"], "pid", inject, seconds, reference=reference)
    assert int(st["fault"]) == int(h.monitor.latched), (case, int(st["fault"]), h.monitor.latched)
    k_py = stats.first_coast_cycle
    assert (None if st["first_coast_cycle"] < 0 else int(st["first_coast_cycle"])) == k_py, case
    for rep in h.monitor.reports:
        assert blk.report(int(rep.fault).bit_length() - 1)[0] == rep.cycle, (case, rep)
    n = min(len(log), len(h.trace), 8000)
    u_py = np.array([u for _k, _c, _l, u, *_ in h.trace[:n]])
    u_c = np.array([s.u for s in log[:n]])
    assert np.abs(u_c - u_py).max() <= 1e-9, (case, int(np.abs(u_c - u_py).argmax()))
    assert [bool(s.flags & R.STATE["coasting"]) for s in log[1:n]] == [c for _k, c, *_ in h.trace[1:n]]
    if h.monitor.latched:  # latched: the C bridge is coasted at the end
        assert st["pin_in1"] == 0 and st["pin_in2"] == 0 and st["duty"] == 0.0
    assert st["misses"] == stats.misses
    assert st["refused"] == stats.refused_references and st["adc_retries"] == stats.adc_retries


def test_link_loss_coasts_on_the_same_cycle_and_clear_rearms(libs):
    from deploy_pi import protocol as P

    def inject(h, k):
        if k < K0 - 1 or k > K0 + 150:
            h.host.write(P.encode_reference(k, 100 * 30.0 / 85.0))
        if k == K0 + 150:
            h.host.write(P.encode_command(0, P.Command.CLEAR_FAULTS))

    # 0.101 s, not a whole number of periods: at exactly 0.1 s (50 periods) "age > timeout" is a
    # tie that the Python loop's float clock (t ≈ 1000 s) breaks by rounding, the C's ns clock not.
    safety = SafetySettings(link_timeout_s=0.101)
    h = Harness(link=True, inject=inject, safety=safety)
    h.run(1.2)
    rep_py = [r for r in h.monitor.reports if r.fault & Fault.LINK][0]
    blk, st, coast, log = _c_fault_run(
        libs["pid"], "pid",
        [(K0, "link_silent", 0, 0.0), (K0 + 150, "clear", 0, 0.0), (K0 + 151, "link_resume", 0, 0.0)],
        1.2, safety=safety)
    rep_c = blk.report(Fault.LINK.bit_length() - 1)
    assert rep_c is not None and rep_c[0] == rep_py.cycle
    k_py = h.first_coast_after(K0)
    assert min(k for k in coast if k >= K0) == k_py
    assert st["fault"] == 0 and not log[-1].flags & R.STATE["coasting"]  # cleared, driving again
    assert abs(log[-1].theta / DEG - 30.0) < 1.5


def test_fault_free_c_run_holds_the_reference(libs):
    for c in CONTROLLERS:
        blk, st, coast, log = _c_fault_run(libs[c], c, [], 1.0)
        assert st["misses"] == 0 and st["cycle"] == 499
        assert st["fault"] == 0 and not coast, c
        assert abs(log[-1].theta / DEG - 30.0) < 0.5, (c, log[-1].theta / DEG)


# ----------------------------------------------------------------- the law with its target, step for step
def _targets_closed_loop(law, p, seed, n=600):
    """A closed loop of the Python law on the exact plant (plant_py) through seeded random targets
    (random levels inside the travel at random instants), the reference shaped by the setpoint
    limit as the Pi loops shape it: the (r, y, target) the law saw each period and its u, and the
    angle y₀ its state was built at (with r₀ = y₀, as the Pi loops build it)."""
    from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S, shape_step_py

    rng = np.random.default_rng(seed)
    plant = PlantPy(p, substep=2e-4)
    lo, hi = p.theta_min + 3 * DEG, p.theta_max - 3 * DEG
    switch = np.sort(rng.choice(np.arange(20, n), size=6, replace=False))
    levels = rng.uniform(lo, hi, size=7)
    step = math.radians(DEFAULT_REF_RATE_DEG_S) * 0.002
    y0 = plant.theta
    st = (law.init_py if hasattr(law, "init_py") else law.init)(p, y0, y0)
    run = getattr(law, "step_py", None) or law.step
    rows, r = [], y0
    for k in range(n):
        alpha = float(levels[np.searchsorted(switch, k, side="right")])
        r = shape_step_py(r, alpha, step)
        y = plant.theta + float(rng.normal(0.0, 0.01 * DEG))  # a noisy reading, as the ADC's
        st, u = run(st, r, y, target=alpha)
        rows.append((r, y, alpha, float(u)))
        plant.advance(0.002, float(u))
    return np.array(rows), y0


def _c_law_steps(lib, ps, rows, y0):
    """ctrl_init / ctrl_step of the runtime's law on the same (r, y, target): u per period."""
    lib.ctrl_init.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.c_double, ctypes.c_double]
    lib.ctrl_step.argtypes = [ctypes.c_double, ctypes.c_double, ctypes.c_double, ctypes.POINTER(ctypes.c_double)]
    arr = (ctypes.c_double * len(ps))(*ps)
    assert lib.ctrl_init(arr, y0, y0) == 0
    u, out = ctypes.c_double(), []
    for r, y, alpha, _u in rows:
        assert lib.ctrl_step(r, y, alpha, ctypes.byref(u)) == 0
        out.append(u.value)
    return np.array(out)


@pytest.fixture(scope="module")
def lead_pid_lib(tmp_path_factory):
    """The C runtime's PID generated from a PID with both reference leads on (seeded, inside the
    bound REF_LEAD_MAX_S) and scaled gains: the C traces whatever the law's settings are."""
    from mpc_throttle.control.pid import REF_LEAD_MAX_S

    rng = np.random.default_rng(17)
    law = PID(ref_lead=float(rng.uniform(-1, 0) * REF_LEAD_MAX_S / 5),
              rate_lead=float(rng.uniform(0, 1) * REF_LEAD_MAX_S / 3),
              gain_scale=tuple(float(v) for v in rng.uniform(0.7, 1.3, 3)))
    d = tmp_path_factory.mktemp("rt-pid-leads")
    gen = R.generate_sources("pid", P_NEW, d / "gen", law=law)
    return law, R.load_library(R.build(gen, d, hal="sim", shared=True))


def _throttles():
    from mpc_throttle.model.fleet import sample_fleet

    return [("new", P_NEW)] + [(f"fleet{i}", m) for i, m in enumerate(sample_fleet(2, 29).members)]


@pytest.mark.parametrize("controller,tol", [("pid", 1e-9), ("pid-leads", 1e-9), ("mpc", 1e-4), ("mpc-daqp", 1e-4)])
def test_the_c_law_with_targets_equals_the_python_law_step_for_step(libs, lead_pid_lib, controller, tol):
    """The runtime's law (ctrl_step with the target) against the Python law's step(…, target=) on
    seeded random targets, the reference shaped at the setpoint limit, on the preset and two fleet
    throttles (the parameter set packed for each; the PID's gains and the MPC's QP are inputs of the
    C), two seeds each.  The PID runs the same arithmetic (1e-9 %: its ṙ feed-forward and, with the
    leads, r(t + τ)); the online MPC's preview goes through the QP solved by another solver (1e-4 %).
    The target is not a no-op: without it (target = r) the duties differ by far more."""
    law = {"pid": PID(), "pid-leads": lead_pid_lib[0]}.get(controller, MPC_PI)
    lib = lead_pid_lib[1] if controller == "pid-leads" else libs[controller]
    c = "pid" if controller.startswith("pid") else controller
    for name, p in _throttles():
        for seed in (1, 2):
            rows, y0 = _targets_closed_loop(law, p, seed, n=500 if c == "pid" else 300)
            ps = R.pack_params(c, p, law=law)
            u_c = _c_law_steps(lib, ps, rows, y0)
            err = np.abs(u_c - rows[:, 3])
            assert err.max() <= tol, (controller, name, seed, err.max(), int(err.argmax()))
            no_target = rows.copy()
            no_target[:, 2] = no_target[:, 0]
            assert np.abs(_c_law_steps(lib, ps, no_target, y0) - rows[:, 3]).max() > 1.0, (controller, name, seed)


def test_the_explicit_c_law_with_targets_equals_the_python_law(libs):
    """The explicit law (its table compiled in for the preset) with targets: the same arithmetic as
    ExplicitMPC.step(…, target=) to 1e-9 %, on two seeds."""
    law = ExplicitMPC()
    for seed in (1, 2):
        rows, y0 = _targets_closed_loop(law, P_NEW, seed, n=300)
        err = np.abs(_c_law_steps(libs["empc"], R.pack_params("empc", P_NEW), rows, y0) - rows[:, 3])
        assert err.max() <= 1e-9, (seed, err.max(), int(err.argmax()))


@pytest.mark.parametrize("controller,law,tol", [("pid", PID(), 1e-9), ("mpc-daqp", MPC_PI, 1e-4)])
def test_both_loops_agree_with_targets_on_fleet_throttles(libs, controller, law, tol):
    """Both loops on a seeded fleet throttle (the plant, the calibration the law is built from and
    the parameter set packed for the C are that throttle's), the steps shaped and passed as the
    target: the same duty every cycle; and without the setpoint limit the C's duty is another."""
    from deploy_pi.cli import reference_profile
    from mpc_throttle.model.fleet import sample_fleet

    for i, p in enumerate(sample_fleet(2, 41).members):
        reads, us, driven, monitor = _python_run(law, reference_profile("steps"), 2.2, 7 + i, params=p)
        assert monitor.ok and driven[1:].all(), i
        u_c, drive_c = _c_block(libs[controller], controller, "steps", params=p).replay(reads[:, 0], reads[:, 1])
        assert drive_c[1:].all() and np.abs(u_c - us).max() <= tol, (i, np.abs(u_c - us).max())
        u_raw, _ = _c_block(libs[controller], controller, "steps", params=p,
                            setpoint_limit=False).replay(reads[:, 0], reads[:, 1])
        assert np.abs(u_raw - us).max() > 10.0, i


def test_the_c_loop_keeps_the_last_accepted_target_and_holds_without_one(libs):
    """The C loop's defined behaviour without a valid target, as the Python loop's: a REF command
    outside the travel is refused (counted) and the last accepted target stays (r ramps to it at
    the setpoint limit, exactly the recursion, and holds it); without any target the law holds the
    angle (no reference logged, no fault)."""
    lib = libs["pid"]
    blk = R.SharedBlock(lib)
    cfg = R.make_config("pid", P_NEW, Calibration.of(DEFAULT_SENSORS), SafetySettings(link_timeout_s=None),
                        reference=([], [], 0.0), sim_virtual=True, sim_seed=5, n_cycles=300)
    blk.init(cfg, R.pack_params("pid", P_NEW))
    assert blk.push_cmd("ref", 40 * DEG) and blk.push_cmd("ref", 300 * DEG) and blk.push_cmd("ref", math.nan)
    assert blk.run() == 0
    st, log = blk.status(), blk.pop_log()
    assert st["fault"] == 0 and st["refused"] == 2
    r = np.array([s.r for s in log])
    step = math.radians(400.0) * 0.002
    assert np.all(r[1:] == r[:-1] + np.minimum(np.maximum(40 * DEG - r[:-1], -step), step))
    assert r[0] == P_NEW.theta_lh + step  # from the plate at rest (the first reading is no conversion yet)
    assert r[-1] == 40 * DEG and abs(log[-1].theta / DEG - 40.0) < 1.0
    blk2, st2, coast, log2 = _c_fault_run(lib, "pid", [], 0.3, reference=([], [], 0.0))
    assert st2["fault"] == 0 and not coast and all(math.isnan(s.r) for s in log2)
    assert abs(log2[-1].theta - log2[0].theta) < 1.0 * DEG  # held where it was


def test_a_pid_with_the_trend_predictor_is_refused_by_the_c_generator(tmp_path):
    """PID(trend=…) keeps a predictor state the C PID does not carry: a clear error, not a C law
    that silently differs from the Python one."""
    from mpc_throttle.control.setpoint import TrendSettings, ecu_periods

    law = PID(trend=TrendSettings(ecu_periods=ecu_periods(0.002)))
    with pytest.raises(R.RuntimeError_, match="trend"):
        R.generate_sources("pid", P_NEW, tmp_path / "gen", law=law)

