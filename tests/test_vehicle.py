"""Vehicle, engine, ECU and driver: component physics against closed forms and scipy, the whole
chain over every cycle, the α_ref cache, the coupled throttle mode and the plot command."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from benchmarks.cli import main as bench_main
from benchmarks.vehicle import reference as ref
from benchmarks.vehicle.cycles import cycle, list_cycles
from benchmarks.vehicle.drive_sim import (
    ChainSettings,
    ThrottleLoop,
    controller_loop,
    driveability,
    idle_point,
    p_spring_loop,
    simulate,
)
from benchmarks.vehicle.ecu import ECUParams, feedforward_area, pressure_demand
from benchmarks.vehicle.engine import (
    RPM,
    EngineParams,
    brake_torque,
    critical_ratio,
    cylinder_flow,
    manifold_rhs,
    manifold_step,
    max_brake_torque,
    psi,
    throttle_area,
    throttle_area_inverse,
    throttle_flow,
)
from benchmarks.vehicle.vehicle import DrivelineState, G, VehicleParams, driveline_step, total_ratio
from mpc_throttle._jax import jax, jnp
from mpc_throttle.model.presets import preset

E = EngineParams()
V = VehicleParams()


# --- engine ------------------------------------------------------------------------------------

def test_psi_is_the_isentropic_nozzle_choked_and_linearised_near_one():
    g = E.gamma
    choked = math.sqrt(g) * (2 / (g + 1)) ** ((g + 1) / (2 * (g - 1)))  # textbook choked value
    assert critical_ratio(g) == pytest.approx(0.5283, abs=1e-4)
    np.testing.assert_allclose(np.asarray(psi(E, jnp.array([0.05, 0.3, 0.5283]))), choked, rtol=1e-4)
    Pi = np.linspace(0.55, 0.97, 50)
    nozzle = np.sqrt(2 * g / (g - 1) * (Pi ** (2 / g) - Pi ** ((g + 1) / g)))
    np.testing.assert_allclose(np.asarray(psi(E, jnp.asarray(Pi))), nozzle, rtol=1e-12)
    # linear from Ψ(0.97) to 0 at Π = 1: continuous, finite slope, back flow above 1
    lo, hi = (float(psi(E, x)) for x in (0.97 - 1e-9, 0.97 + 1e-9))
    assert lo == pytest.approx(hi, rel=1e-6)
    assert float(psi(E, 1.0)) == 0.0 and float(psi(E, 1.01)) < 0
    slope = jax.grad(lambda x: psi(E, x))(0.99)
    assert float(slope) == pytest.approx(-hi / 0.03, rel=1e-6)


def test_throttle_area_inverse_round_trip_and_idle_near_limp_home():
    a = jnp.linspace(E.alpha_closed, E.alpha_open, 101)
    A = throttle_area(E, a)
    assert np.all(np.diff(np.asarray(A)) > 0)
    np.testing.assert_allclose(np.asarray(throttle_area_inverse(E, A)), np.asarray(a), atol=1e-9)
    p = preset("new")
    s = ChainSettings.for_throttle(p)
    _, alpha_idle = idle_point(s)
    assert math.degrees(p.theta_lh_minus) - 1.0 <= math.degrees(alpha_idle) <= math.degrees(p.theta_lh_plus)


def test_full_load_bmep_is_that_of_a_naturally_aspirated_si_engine():
    # Heywood (1988) §2.7: best NA spark-ignition engines reach 8.5–10.5 bar BMEP at full load
    w = jnp.linspace(1000, 6000, 51) * RPM
    T = np.asarray(max_brake_torque(E, w))
    bmep = T.max() * 4 * math.pi / E.displacement
    assert 8.5e5 <= bmep <= 11e5
    assert 60e3 <= float(np.max(T * np.asarray(w))) <= 120e3  # rated power of a 2.0 L NA engine


def test_manifold_step_matches_scipy_and_settles_on_the_flow_balance():
    alpha, w = math.radians(30.0), 2000 * RPM
    h, n = 0.002, 250
    p_eq = brentq(lambda pm: float(throttle_flow(E, alpha, pm) - cylinder_flow(E, w, pm)), 1e3, E.p_amb)
    sol = solve_ivp(lambda t, y: [float(manifold_rhs(E, y[0], alpha, w))], (0, h * n), [20e3],
                    method="Radau", rtol=1e-9, atol=1e-3, t_eval=h * np.arange(1, n + 1))
    step = jax.jit(lambda pm: manifold_step(E, pm, alpha, w, h))
    p, ours = jnp.asarray(20e3), []
    for _ in range(n):
        p = step(p)
        ours.append(float(p))
    ours = np.array(ours)
    assert np.max(np.abs(ours - sol.y[0])) < 0.03 * (p_eq - 20e3)
    assert ours[-1] == pytest.approx(p_eq, abs=5.0)


def test_manifold_step_is_stable_where_the_manifold_is_stiff():
    # wide open at low speed: Π → 1, the explicit step would diverge at 2 ms
    alpha, w, h = E.alpha_open, 1000 * RPM, 0.002
    jac = float(jax.grad(lambda pm: manifold_rhs(E, pm, alpha, w))(0.99 * E.p_amb))
    assert h * jac < -2.0  # explicit Euler unstable here
    p_eq = brentq(lambda pm: float(manifold_rhs(E, pm, alpha, w)), 0.5 * E.p_amb, E.p_amb * 1.01)
    p, trace = jnp.asarray(30e3), []
    for _ in range(200):
        p = manifold_step(E, p, alpha, w, h)
        trace.append(float(p))
    assert np.all(np.diff(trace) >= -1e-6)  # monotone approach, no overshoot
    assert trace[-1] == pytest.approx(p_eq, rel=1e-6)


def test_ecu_inversion_gives_the_demanded_torque_in_steady_state():
    c = ECUParams()
    for N, T_dem in [(800, 0.0), (1500, 20.0), (2500, 80.0), (4000, 120.0)]:
        w = N * RPM
        p_req = pressure_demand(E, c, T_dem, w)
        alpha = throttle_area_inverse(E, feedforward_area(E, w, p_req))
        assert float(brake_torque(E, w, p_req, 1.0)) == pytest.approx(T_dem, abs=1e-6)
        # at that angle and pressure the manifold is in equilibrium: throttle flow = cylinder flow
        assert float(throttle_flow(E, alpha, p_req)) == pytest.approx(float(cylinder_flow(E, w, p_req)), rel=1e-6)


def test_settings_reject_impossible_values():
    with pytest.raises(ValueError, match="psi_lin"):
        EngineParams(psi_lin=0.3)
    with pytest.raises(ValueError, match="gear_ratios"):
        VehicleParams(gear_ratios=(3.0, 3.5))
    with pytest.raises(ValueError, match="integer multiple"):
        ChainSettings(rate_hz=300.0)
    with pytest.raises(ValueError, match="A_eff"):
        EngineParams(a0=-1e-4)


# --- vehicle and clutch ------------------------------------------------------------------------

def _run_driveline(x, gear, engage, T_e, brake, h, n):
    def body(x, _):
        x1, _ = driveline_step(V, E.J_engine, x, gear, engage, T_e, brake, h)
        return x1, x1

    return jax.lax.scan(body, x, None, length=n)[1]


def test_coast_down_in_neutral_matches_the_closed_form():
    a, b = V.mass * G * V.c_r, 0.5 * V.rho_air * V.cd_a
    v0, h, n = 100 / 3.6, 0.001, 20000
    x0 = DrivelineState(jnp.asarray(v0), jnp.asarray(800 * RPM), jnp.asarray(False))
    xs = _run_driveline(x0, jnp.asarray(0), 0.0, 0.0, 0.0, h, n)
    t = h * np.arange(1, n + 1)
    exact = math.sqrt(a / b) * np.tan(math.atan(v0 * math.sqrt(b / a)) - math.sqrt(a * b) * t / V.m_eq)
    np.testing.assert_allclose(np.asarray(xs.speed), exact, rtol=2e-4)


def test_locked_clutch_moves_engine_and_car_as_one_body():
    gear, T_e, h = jnp.asarray(1), 100.0, 0.001
    i = float(total_ratio(V, gear))
    v0 = 5.0
    x0 = DrivelineState(jnp.asarray(v0), jnp.asarray(i * v0 / V.r_wheel), jnp.asarray(True))
    xs = _run_driveline(x0, gear, 1.0, T_e, 0.0, h, 1)
    F = V.mass * G * V.c_r + 0.5 * V.rho_air * V.cd_a * v0**2
    a = (V.eta_driveline * i * T_e / V.r_wheel - F) / (V.m_eq + V.eta_driveline * E.J_engine * i**2 / V.r_wheel**2)
    assert float(xs.speed[0]) == pytest.approx(v0 + h * a, rel=1e-12)
    assert float(xs.omega_e[0]) == pytest.approx(i * float(xs.speed[0]) / V.r_wheel, rel=1e-12)


def test_slipping_clutch_locks_when_the_slip_speed_reaches_zero():
    gear, T_e, h = jnp.asarray(2), 30.0, 0.001
    i, r, C = float(total_ratio(V, gear)), V.r_wheel, V.clutch_capacity
    v0, w0 = 10.0, 3000 * RPM
    x0 = DrivelineState(jnp.asarray(v0), jnp.asarray(w0), jnp.asarray(False))
    xs = _run_driveline(x0, gear, 1.0, T_e, 0.0, h, 300)
    F = V.mass * G * V.c_r + 0.5 * V.rho_air * V.cd_a * v0**2
    slip_rate = (T_e - C) / E.J_engine - i / r * (V.eta_driveline * i * C / r - F) / V.m_eq
    t_lock = (w0 - i * v0 / r) / -slip_rate
    k_lock = int(np.argmax(np.asarray(xs.locked)))
    assert bool(xs.locked[-1]) and abs(k_lock * h - t_lock) <= 2 * h
    np.testing.assert_allclose(np.asarray(xs.omega_e[k_lock:]), i * np.asarray(xs.speed[k_lock:]) / r, rtol=1e-12)


# --- the whole chain on every cycle ------------------------------------------------------------

_RUNS: dict[str, object] = {}


def _run(name):
    if name not in _RUNS:
        _RUNS[name] = simulate(cycle(name), ChainSettings.for_throttle(preset("new")))
    return _RUNS[name]


@pytest.mark.parametrize("name", list_cycles())
def test_ideal_throttle_car_follows_every_cycle_in_physical_ranges(name):
    r = _run(name)
    p = preset("new")
    assert r.band_fraction() >= 0.99
    assert r.speed_rms_kmh() < 2.0
    N = r["omega_e"] / RPM
    assert N.min() > 700.0, "engine stalled or lugged"  # idle 800 rpm; a petrol engine dies near 400–500
    assert N.max() <= 6600.0
    assert np.all((r["p_man"] > 10e3) & (r["p_man"] < E.p_amb))
    T_wot = float(np.max(max_brake_torque(E, jnp.linspace(500, 6500, 61) * RPM, 1.0)))  # at p_amb
    assert r["T_e"].min() > -80.0 and r["T_e"].max() <= T_wot
    a = r["alpha_ref"]
    m = ECUParams().alpha_margin
    assert np.all((a >= p.theta_min + m - 1e-12) & (a <= p.theta_max - m + 1e-12))
    stopped = (r["v_ref"] == 0) & (r["speed"] < 0.01)
    assert abs(np.median(N[stopped]) - 800.0) < 30.0  # idle speed control
    if r.cycle.gear is not None:  # the cycle's gears are used
        np.testing.assert_array_equal(r["gear"], r.cycle.gear_at(r.t))


@pytest.mark.parametrize("name", ["wltc3b", "us06"])
def test_shift_map_changes_gear_sensibly(name):
    r = _run(name)
    g = r["gear"]
    edges = np.flatnonzero(np.diff(g) != 0) + 1
    starts = np.concatenate([[0], edges])
    lengths = np.diff(np.concatenate([starts, [g.size]]))
    runs = [(int(g[a]), int(n)) for a, n in zip(starts, lengths)]
    shift_gap = int(round(ChainSettings().shift.t_shift * 100)) + 1
    for (g0, _), (gz, nz), (g1, _) in zip(runs, runs[1:], runs[2:]):
        if g0 > 0 and gz == 0 and g1 > 0 and nz <= shift_gap:  # a gear change, not a coast in neutral
            # up one gear at a time; down may skip gears (4 → 2 when slowing, as drivers do)
            assert g1 - g0 <= 1 and g1 != g0
    in_gear = np.array([n for gg, n in runs if gg > 0])
    assert np.percentile(in_gear, 5) >= 100  # hardly ever less than 1 s in a gear (100 Hz)
    N_locked = r["omega_e"][r["locked"]] / RPM
    assert N_locked.max() < 5100.0


def test_overrun_cuts_fuel_and_low_load_sits_near_limp_home():
    r = _run("eudc")
    p = preset("new")
    moving = r["speed"] > 5.0
    assert np.any(moving & (r["fuel_on"] == 0.0))  # decelerations use the fuel cut
    r = _run("udds")  # urban driving
    a = np.degrees(r["alpha_ref"])
    lh_lo, lh_hi = math.degrees(p.theta_lh_minus), math.degrees(p.theta_lh_plus)
    idle = np.median(a[r["speed"] < 0.01])
    assert lh_lo - 1.5 < idle < lh_hi  # idle at the lower edge of limp-home, as in production
    light = (r["T_dem"] < 20.0) & (r["fuel_on"] == 1.0) & (r["speed"] > 1.0)
    assert lh_lo < np.median(a[light]) < lh_hi + 6.0
    assert np.mean((a > lh_lo - 2.0) & (a < lh_hi + 2.0)) > 0.3  # the trace lives around limp-home


def test_ecu_with_a_mismatched_engine_model_still_drives_the_cycle():
    p = preset("new")
    worn = EngineParams.for_throttle(p, eta_vol_c=tuple(0.93 * c for c in E.eta_vol_c))
    s = ChainSettings.for_throttle(p, ecu_engine=worn)  # the ECU believes η_vol 7 % low
    r = simulate(cycle("ece15"), s)
    nominal = _run("ece15")
    assert r.band_fraction() >= 0.99
    # believing in less air per cycle, the ECU asks for more pressure than the torque needs: the
    # engine over-delivers (nominally it delivers what is demanded) and the driver absorbs it
    pulling = (r["pedal"] > 0.1) & r["locked"]
    assert np.median((r["T_e"] - r["T_dem"])[pulling]) > 3.0
    pulling = (nominal["pedal"] > 0.1) & nominal["locked"]
    assert abs(np.median((nominal["T_e"] - nominal["T_dem"])[pulling])) < 0.5


# --- cache ---------------------------------------------------------------------------------------

def test_reference_trace_is_cached_by_its_inputs(tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_THROTTLE_CACHE", str(tmp_path))
    s = ChainSettings.for_throttle(preset("new"))
    tr = ref.reference_trace("ece15", 500.0, s)
    files = list((tmp_path / "alpha_ref").glob("*.npz"))
    run = _run("ece15")
    assert len(files) == 1 and len(tr.t) == 5 * len(run.t)  # 0..195 s at 100 Hz, each held 2 ms × 5
    np.testing.assert_array_equal(tr.alpha_ref[::5], run["alpha_ref"])  # hold: 5 samples a period
    np.testing.assert_array_equal(tr.alpha_ref[4::5], run["alpha_ref"])

    def no_sim(*args, **kwargs):
        raise AssertionError("recomputed although cached")

    monkeypatch.setattr("benchmarks.vehicle.drive_sim.simulate", no_sim)
    again = ref.reference_trace("ece15", 500.0, s)
    np.testing.assert_array_equal(again.alpha_ref, tr.alpha_ref)
    k = ref.cache_key(cycle("ece15"), s, 500.0)
    assert k != ref.cache_key(cycle("ece15"), s, 250.0)
    assert k != ref.cache_key(cycle("ece15"), ChainSettings(), 500.0) or s == ChainSettings()
    assert k != ref.cache_key(cycle("eudc"), s, 500.0)
    assert k != ref.cache_key(cycle("ece15"), s, 500.0, "linear")
    files[0].write_bytes(b"truncated")  # a broken file is recomputed
    monkeypatch.undo()
    monkeypatch.setenv("MPC_THROTTLE_CACHE", str(tmp_path))
    np.testing.assert_array_equal(ref.reference_trace("ece15", 500.0, s).alpha_ref, tr.alpha_ref)


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("MPC_THROTTLE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert ref.cache_dir() == tmp_path / "mpc-throttle"
    monkeypatch.setenv("MPC_THROTTLE_CACHE", str(tmp_path / "x"))
    assert ref.cache_dir() == tmp_path / "x"


# --- coupled mode ------------------------------------------------------------------------------

def _coupled_p_spring():
    if "coupled" not in _RUNS:
        p = preset("new")
        s = ChainSettings.for_throttle(p)
        _RUNS["coupled"] = simulate(cycle("ece15"), s, p_spring_loop(p, idle_point(s)[1], kp=800.0))
    return _RUNS["coupled"]


def test_coupled_mode_measures_driveability_of_the_throttle_loop():
    p = preset("new")
    s = ChainSettings.for_throttle(p)
    ideal = _run("ece15")
    _, a0 = idle_point(s)
    good = _coupled_p_spring()
    d = driveability(ideal, good)
    assert d["band_coupled"] >= 0.99
    assert 0.05 < d["theta_rms_deg"] < 3.0  # P control leaves a friction offset, but tracks
    assert d["speed_rms_kmh"] < 0.5

    tau, dt = 0.4, 0.002  # a sluggish "throttle": first-order lag of 0.4 s

    def lag(theta, alpha):
        theta = theta + dt / tau * (alpha - theta)
        return theta, theta

    slow = simulate(cycle("ece15"), s, ThrottleLoop(jnp.asarray(a0), lag))
    d_slow = driveability(ideal, slow)
    assert d_slow["torque_rms_nm"] > 2 * d["torque_rms_nm"]
    assert d_slow["theta_rms_deg"] > d["theta_rms_deg"]


class _SpringP:
    """A ControllerLaw: u = T_s(r)/K + kp·(r − y), the same law as p_spring_loop."""

    name = "spring-p"

    def __init__(self, kp):
        self.kp = kp

    def init(self, params, y0, r0):
        return params

    def step(self, state, r, y):
        from mpc_throttle.model.spring import spring_torque

        return state, spring_torque(state, r, jnp) / state.K + self.kp * (r - y)

    def set_params(self, state, params):
        return params


def test_controller_loop_plugs_a_control_law_into_the_chain():
    p = preset("new")
    s = ChainSettings.for_throttle(p)
    _, a0 = idle_point(s)
    by_law = simulate(cycle("ece15"), s, controller_loop(_SpringP(800.0), p, a0))
    by_hand = _coupled_p_spring()
    # same law, same plant: equal up to round-off, which stick–slip later amplifies (XLA orders
    # the two programs' arithmetic differently), so exact agreement holds over the first 20 s
    np.testing.assert_allclose(by_law["theta"][:2000], by_hand["theta"][:2000], rtol=0, atol=1e-9)
    dv = (by_law["speed"] - by_hand["speed"]) * 3.6
    assert np.sqrt(np.mean(dv**2)) < 0.05 and np.max(np.abs(dv)) < 1.0
    assert np.ptp(by_law["theta"]) > math.radians(5.0)  # the plate really moved


# --- plot command ------------------------------------------------------------------------------

def test_plot_cycle_writes_a_png(tmp_path, capsys):
    out = tmp_path / "ece.png"
    assert bench_main(["plot-cycle", "ece15", "-o", str(out), "--dpi", "40"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "in the ±2 km/h ±1 s band" in capsys.readouterr().out
    assert bench_main(["plot-cycle", "no-such-cycle"]) == 2
    assert "unknown drive cycle" in capsys.readouterr().err
    assert bench_main(["list-cycles"]) == 0
    assert "wltc3b" in capsys.readouterr().out
