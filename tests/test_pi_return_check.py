"""The limp-home return check (deploy_pi.return_check) on simulated throttles (virtual time):
every preset and every member of seeded fleets passes, a throttle whose friction reaches a spring
preload fails, and ``deploy-pi calibrate`` refuses to write its params.json."""

import math

import pytest

from deploy_pi.cli import main
from deploy_pi.return_check import ReturnCheckSettings, return_check
from deploy_pi.rig import sim_rig
from deploy_pi.sim import VirtualClock
from mpc_throttle.model.fleet import sample_fleet
from mpc_throttle.model.presets import PRESETS, preset

DEG = math.pi / 180


def _check(p, seed=1):
    clock = VirtualClock()
    rig = sim_rig(p, clock=clock, seed=seed)
    rig.io.start()
    try:
        return return_check(rig.io, rig.calibration, p, clock=clock, sleep=clock.sleep)
    finally:
        rig.io.close()


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_returns_within_the_limit(name):
    res = _check(PRESETS[name])
    assert res.passed, res.detail
    assert all(0 < v["return_time_s"] <= 1.0 for v in res.sides.values())


@pytest.mark.parametrize("seed", [13, 2024])
def test_every_member_of_a_seeded_fleet_passes(seed):
    fleet = sample_fleet(20, seed=seed)
    for i, p in enumerate(fleet.members):
        res = _check(p, seed=i)
        assert res.passed, (i, res.detail)


def test_the_return_time_matches_the_first_order_spring_model():
    """Above the band the coasted plate obeys K_fv·dx/dt = −(m_lh+ − T_c + k+·x) (x above θ_lh+)
    once it moves, so it reaches the widened edge after τ·ln((Δ + a)/(tol + a)); the plate's
    inertia adds at most J/K_fv, the sampling one period."""
    s = ReturnCheckSettings()
    for name in ("new", "aged_350k", "cold"):
        p = preset(name)
        tau, a = p.K_fv / p.k_plus, (p.m_lh_plus - p.T_c) / p.k_plus
        t_model = tau * math.log((s.offset_rad + a) / (s.tolerance_rad + a))
        got = _check(p).sides["above"]["return_time_s"]
        assert t_model - 0.002 <= got <= t_model + p.J / p.K_fv + 0.004, (name, got, t_model)


@pytest.mark.parametrize("edge,factor", [("plus", 1.0), ("minus", 1.0), ("plus", 1.1), ("minus", 1.1)])
def test_friction_at_or_above_a_preload_fails(edge, factor):
    """T_c ≥ m_lh+ fails from above, T_c ≥ m_lh- from below (that preload set below the other one
    so that only its side fails)."""
    p0 = preset("new")
    if edge == "plus":
        p = p0.replace(m_lh_plus=0.85 * p0.m_lh_minus, T_c=factor * 0.85 * p0.m_lh_minus)
    else:
        p = p0.replace(m_lh_minus=0.85 * p0.m_lh_plus, T_c=factor * 0.85 * p0.m_lh_plus)
    res = _check(p)
    assert not res.passed and "limp-home return check failed" in res.detail
    side, other = ("above", "below") if edge == "plus" else ("below", "above")
    assert f"({side} limp-home)" in res.detail and f"({other} limp-home)" not in res.detail
    assert res.sides[other]["return_time_s"] <= 1.0


def _write(tmp_path, p, name):
    f = tmp_path / name
    p.to_json(f)
    return f


@pytest.mark.parametrize("edge", ["plus", "minus"])
def test_calibrate_refuses_a_throttle_that_does_not_return(edge, tmp_path, capsys):
    """deploy-pi calibrate --sim --sim-preset FILE.json with T_c = m_lh+ (or m_lh-), the other
    preload above it: the RETURN fault names the side, and no params.json is written."""
    p0 = preset("new")
    if edge == "plus":
        p = p0.replace(m_lh_plus=0.85 * p0.m_lh_minus, T_c=0.85 * p0.m_lh_minus)
    else:
        p = p0.replace(m_lh_minus=0.85 * p0.m_lh_plus, T_c=0.85 * p0.m_lh_plus)
    bad = _write(tmp_path, p, "sticky.json")
    out = tmp_path / "cal"
    rc = main(["calibrate", "--sim", "--sim-preset", str(bad), "--out", str(out), "--sweep-periods", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    side = "above" if edge == "plus" else "below"
    assert rc == 3 and len(err) == 1 and "RETURN" in err[0] and f"({side} limp-home)" in err[0]
    assert not (out / "params.json").exists()


def test_calibrate_accepts_a_params_file_for_the_simulated_throttle(tmp_path, capsys):
    good = _write(tmp_path, preset("hot"), "unit.json")
    out = tmp_path / "cal"
    rc = main(["calibrate", "--sim", "--sim-preset", str(good), "--out", str(out), "--sweep-periods", "1"])
    assert rc == 0, capsys.readouterr().err
    assert (out / "params.json").exists()


def test_a_failed_calibration_leaves_the_previous_outputs(tmp_path, capsys):
    import hashlib

    out = tmp_path / "cal"
    good = _write(tmp_path, preset("new"), "good.json")
    p0 = preset("new")
    bad = _write(tmp_path, p0.replace(T_c=p0.m_lh_minus), "sticky.json")
    assert main(["calibrate", "--sim", "--sim-preset", str(good), "--out", str(out), "--sweep-periods", "1"]) == 0
    names = ("params.json", "calibration.json", "sweep.csv")
    before = {n: hashlib.sha256((out / n).read_bytes()).hexdigest() for n in names}
    assert main(["calibrate", "--sim", "--sim-preset", str(bad), "--out", str(out), "--sweep-periods", "1"]) == 3
    assert {n: hashlib.sha256((out / n).read_bytes()).hexdigest() for n in names} == before
    assert sorted(p.name for p in out.iterdir()) == sorted(names)  # no temporaries left
