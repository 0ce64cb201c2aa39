"""The fleet generator: presets reproduced, seeded, constraints hold, moments as documented."""

import math
import subprocess
import sys

import numpy as np
import pytest

from mpc_throttle.model.fleet import (
    AGED_KM,
    FleetSpec,
    UnitDraw,
    build_unit,
    constraint_violations,
    draw_units,
    sample_fleet,
)
from mpc_throttle.model.params import FIELD_UNITS, ParameterError, ThrottleParams
from mpc_throttle.model.presets import PRESETS

_Z0 = dict.fromkeys(["J", "K_m", "R", "b_viscous", "T_c", "m_lh_minus", "m_lh_plus", "k_minus",
                     "k_plus", "lh_centre", "lh_width"], 0.0)


@pytest.mark.parametrize("name,km,temp", [("new", 0, 20), ("aged_350k", AGED_KM, 20),
                                          ("hot", 0, 105), ("cold", 0, -30)])
def test_no_spread_reproduces_the_presets(name, km, temp):
    p = build_unit(UnitDraw(dict(_Z0), km, temp))
    q = PRESETS[name]
    for f in FIELD_UNITS:
        assert getattr(p, f) == pytest.approx(getattr(q, f), rel=1e-12, abs=1e-15), f


def test_presets_meet_the_constraints():
    for name, p in PRESETS.items():
        assert constraint_violations(p) == [], name


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_seeded_and_prefix_stable(seed):
    a, b = sample_fleet(12, seed), sample_fleet(12, seed)
    assert [m.as_dict() for m in a.members] == [m.as_dict() for m in b.members]
    big = sample_fleet(20, seed)
    assert [m.as_dict() for m in big.members[:12]] == [m.as_dict() for m in a.members]
    other = sample_fleet(12, seed + 1)
    assert a.members[0].as_dict() != other.members[0].as_dict()


def test_stacked_batch_matches_members():
    f = sample_fleet(10, 3)
    assert f.stacked.batch_shape == (10,)
    for orig, back in zip(f.members, f.stacked.unstack()):
        assert orig.as_dict() == back.as_dict()
    assert len(f) == 10 and f.km.shape == (10,) and f.temperature_c.shape == (10,)


@pytest.mark.parametrize("seed", range(8))
def test_every_member_meets_every_constraint(seed):
    spec = FleetSpec()
    f = sample_fleet(50, seed, spec)
    for p in f.members:
        assert p.J > 0 and p.K > 0 and p.K_fv > 0
        assert min(p.m_lh_minus, p.m_lh_plus, p.k_minus, p.k_plus) > 0
        assert p.T_c <= (1 - spec.friction_margin) * min(p.m_lh_minus, p.m_lh_plus)
        lo, hi = (math.radians(v) for v in spec.lh_range_deg)
        assert p.theta_min + lo <= p.theta_lh_minus < p.theta_lh_plus <= p.theta_min + hi
        assert p.theta_lh_plus - p.theta_lh_minus >= math.radians(spec.min_band_deg) - 1e-12
    # the fleet is spread: not every member is the same throttle
    assert np.std(np.asarray(f.stacked.T_c)) > 0.02 * np.mean(np.asarray(f.stacked.T_c))


def test_constraint_check_names_the_broken_rule():
    p = PRESETS["new"]
    sticky = p.replace(T_c=p.m_lh_plus)
    assert any("stick outside limp-home" in v for v in constraint_violations(sticky))
    low = p.replace(theta_lh_minus=math.radians(2.0))
    assert any("published" in v for v in constraint_violations(low))


def _se_ok(sample, mean, std, k=4.0):
    """Sample mean and std within k standard errors of the documented ones."""
    n = len(sample)
    assert abs(np.mean(sample) - mean) < k * std / math.sqrt(n)
    assert abs(np.std(sample, ddof=1) - std) < k * std / math.sqrt(2 * (n - 1))


@pytest.mark.parametrize("seed", [11, 12])
def test_unconstrained_moments_match_the_documentation(seed):
    spec = FleetSpec()
    draws = draw_units(3000, seed, spec)
    km = np.array([d.km for d in draws])
    temp = np.array([d.temperature_c for d in draws])
    _se_ok(km, spec.km_max / 2, spec.km_max / math.sqrt(12))
    lo, hi = spec.temperature_c
    _se_ok(temp, (lo + hi) / 2, (hi - lo) / math.sqrt(12))
    # production spread alone: the same draws built at 0 km and 20 °C
    units = [build_unit(UnitDraw(d.z, 0.0, 20.0), spec) for d in draws]
    new = PRESETS["new"]
    lnJ = np.log([u.J / new.J for u in units])
    _se_ok(lnJ, 0.0, spec.sigma_J)
    lnTc = np.log([u.T_c / new.T_c for u in units])
    _se_ok(lnTc, 0.0, spec.sigma_T_c)
    for f in ("m_lh_minus", "m_lh_plus"):
        _se_ok(np.log([getattr(u, f) / getattr(new, f) for u in units]), 0.0, spec.sigma_m_lh)
    for f in ("k_minus", "k_plus"):
        _se_ok(np.log([getattr(u, f) / getattr(new, f) for u in units]), 0.0, spec.sigma_k)
    centre = np.degrees([u.theta_lh for u in units])
    _se_ok(centre, math.degrees(new.theta_lh), spec.sigma_lh_centre_deg)
    width = np.log(np.degrees([u.theta_lh_plus - u.theta_lh_minus for u in units]) / 4.0)
    _se_ok(width, 0.0, spec.sigma_lh_width_log)
    # K = K_m·V/(100·R): ln K spreads with sqrt(σ_Km² + σ_R²)
    lnK = np.log([u.K / new.K for u in units])
    _se_ok(lnK, 0.0, math.hypot(spec.sigma_K_m, spec.sigma_R))


def test_aging_is_linear_in_the_odometer():
    half = build_unit(UnitDraw(dict(_Z0), AGED_KM / 2, 20.0))
    new, aged = PRESETS["new"], PRESETS["aged_350k"]
    assert half.T_c == pytest.approx(0.5 * (new.T_c + aged.T_c), rel=1e-12)
    assert half.theta_lh_minus == pytest.approx(0.5 * (new.theta_lh_minus + aged.theta_lh_minus), rel=1e-12)


def test_bad_input_is_a_clear_error():
    with pytest.raises(ParameterError, match="positive integer"):
        sample_fleet(0, 1)
    with pytest.raises(ParameterError, match="non-negative integer"):
        sample_fleet(3, -1)
    with pytest.raises(ParameterError, match="sigma_T_c"):
        FleetSpec(sigma_T_c=2.0)
    with pytest.raises(ParameterError, match="no draw out of"):
        sample_fleet(2, 0, FleetSpec(friction_margin=0.9, max_draws=5))


def test_import_is_light():
    """fleet adds nothing heavy to what the parameter type itself loads (benchmarks never)."""
    code = ("import sys; import mpc_throttle.model.params; before = set(sys.modules); "
            "import mpc_throttle.model.fleet; added = set(sys.modules) - before; "
            "bad = sorted(m for m in added if m.split('.')[0] in ('jax', 'jaxlib', 'benchmarks', "
            "'identification', 'scipy') or m in ('mpc_throttle.model.plant', 'mpc_throttle.model.smooth')); "
            "bad += [m for m in sys.modules if m.split('.')[0] == 'benchmarks']; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_stacked_type():
    assert isinstance(sample_fleet(2, 5).stacked, ThrottleParams)
