"""Drive cycles: official totals, the ECE/EUDC segment generation, user files, resampling, band."""

from __future__ import annotations

from importlib import resources

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from benchmarks.vehicle.cycles import KMH, CycleFileError, DriveCycle, cycle, list_cycles, load_csv, tolerance_band

# (name, duration [s] or None, distance [km], max speed [km/h] or None): UNECE R83/R101, GTR 15,
# 40 CFR 86 App. I and 600 (via the issue and the data README)
OFFICIAL = [
    ("nedc", 1180.0, 11.01, 120.0),
    ("eudc", 400.0, 6.96, 120.0),
    ("ece15", 195.0, None, 50.0),
    ("wltc3b", 1800.0, 23.27, 131.3),
    ("udds", 1369.0, 11.99, None),
    ("ftp75", 1874.0, 17.8, None),
    ("hwfet", 765.0, 16.51, None),
    ("us06", 600.0, 12.89, 129.2),
]


@pytest.mark.parametrize("name,duration,km,vmax", OFFICIAL)
def test_cycle_totals_match_official_figures(name, duration, km, vmax):
    c = cycle(name)
    if duration is not None:
        assert c.duration_s == pytest.approx(duration, rel=0.005)
    if km is not None:
        assert c.distance_km == pytest.approx(km, rel=0.005)
    if vmax is not None:
        assert c.max_speed_kmh == pytest.approx(vmax, abs=0.05)
    assert np.all(np.diff(c.time_s) > 0) and np.all(c.speed_mps >= 0)


def test_every_builtin_cycle_is_tested():
    assert sorted(n for n, *_ in OFFICIAL) == sorted(list_cycles())


def test_nedc_is_four_ece15_and_eudc_with_their_gears():
    ece, eudc, nedc = cycle("ece15"), cycle("eudc"), cycle("nedc")
    assert nedc.distance_km == pytest.approx(4 * ece.distance_km + eudc.distance_km, rel=1e-12)
    for k in range(4):
        seg = nedc.speed_at(ece.time_s + 195.0 * k)
        np.testing.assert_allclose(seg, ece.speed_mps, atol=1e-12)
    np.testing.assert_allclose(nedc.speed_at(eudc.time_s + 780.0), eudc.speed_mps, atol=1e-12)
    # ECE-15 runs in gears 1–3 (clutch open at idle and below 10 km/h), EUDC up to 5th
    assert set(ece.gear.tolist()) == {0, 1, 2, 3}
    assert eudc.gear.max() == 5
    assert ece.gear_at(np.array([5.0, 13.0, 70.0, 150.0, 190.0])).tolist() == [0, 1, 2, 3, 0]
    # segment 2 of ECE-15: 0 → 15 km/h in 4 s, table acceleration 1.04 m/s²
    assert ece.acceleration(np.array([12.0]))[0] == pytest.approx(15 * KMH / 4, rel=1e-12)
    assert ece.acceleration(np.array([12.0]))[0] == pytest.approx(1.04, abs=0.005)


def test_ftp75_is_udds_plus_its_first_505_seconds():
    udds, ftp = cycle("udds"), cycle("ftp75")
    t = np.arange(0.0, 505.0, 0.5)
    np.testing.assert_allclose(ftp.speed_at(t + udds.duration_s), udds.speed_at(t), atol=1e-12)


def test_package_ships_cycle_data_with_its_notice():
    data = resources.files("benchmarks").joinpath("data")
    for name in ("wltc_3b.csv", "udds.csv", "hwfet.csv", "us06.csv", "ece15_eudc_segments.csv",
                 "NOTICE-fastsim", "LICENSE-fastsim-Apache-2.0"):
        assert data.joinpath(name).is_file(), name
    assert "Alliance for Sustainable Energy" in data.joinpath("NOTICE-fastsim").read_text()


def test_user_csv_with_gears_and_comments(tmp_path):
    p = tmp_path / "mine.csv"
    p.write_text("# my test track\ntime_s,speed_kmh,gear\n10,0,0\n12,7.2,1\n14,7.2,1\n16,0,0\n")
    c = load_csv(p)
    assert c.name == "mine"
    np.testing.assert_allclose(c.time_s, [0, 2, 4, 6])
    np.testing.assert_allclose(c.speed_mps, [0, 2, 2, 0])
    assert c.gear.tolist() == [0, 1, 1, 0]
    assert c.distance_km == pytest.approx((0.5 * 2 * 2 + 2 * 2 + 0.5 * 2 * 2) / 1000)
    assert cycle(str(p)).distance_km == c.distance_km


@pytest.mark.parametrize(
    "text,line,words",
    [
        ("time_s,speed\n0,0\n1,1\n", None, "missing column 'speed_kmh'"),
        ("time_s,speed_kmh\n0,0\n1,5\n1,6\n", 4, "does not increase"),
        ("time_s,speed_kmh\n0,0\n1,-3\n", 3, "≥ 0"),
        ("time_s,speed_kmh\n0,0\n1,nan\n", 3, "finite"),
        ("time_s,speed_kmh\n0,0\n1,fast\n", 3, "not a number"),
        ("time_s,speed_kmh\n0,0\n1\n", 3, "fields"),
        ("time_s,speed_kmh,gear\n0,0,0\n1,3,2.5\n", 3, "integers"),
        ("", None, "empty"),
        ("time_s,speed_kmh\n0,0\n", None, "at least two"),
    ],
)
def test_malformed_file_names_file_line_and_fix(tmp_path, text, line, words):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(CycleFileError) as info:
        load_csv(p)
    msg = str(info.value)
    assert "bad.csv" in msg and words in msg
    if line is not None:
        assert f"line {line}" in msg
    assert isinstance(info.value, ValueError)


def test_cycle_value_is_validated():
    with pytest.raises(CycleFileError, match="strictly increasing"):
        DriveCycle("x", np.array([0.0, 2.0, 1.0]), np.zeros(3))
    with pytest.raises(CycleFileError, match="≥ 0"):
        DriveCycle("x", np.array([0.0, 1.0]), np.array([0.0, -1.0]))
    with pytest.raises(CycleFileError, match="gear"):
        DriveCycle("x", np.array([0.0, 1.0]), np.zeros(2), np.array([0.5, 1.0]))


def test_unknown_cycle_lists_the_choices():
    with pytest.raises(CycleFileError, match="nedc"):
        cycle("artemis")
    with pytest.raises(CycleFileError, match="no such"):
        cycle("/nonexistent/cycle.csv")


def test_resample_keeps_samples_and_distance():
    c = cycle("us06")
    t, v, g = c.resample(50.0)
    assert g is None and t[0] == 0 and t[-1] == pytest.approx(600.0) and len(t) == 600 * 50 + 1
    np.testing.assert_allclose(v[::50], c.speed_mps, atol=1e-12)
    assert np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t)) / 1000 == pytest.approx(c.distance_km, rel=1e-12)
    t, v, g = cycle("ece15").resample(10.0)
    assert g[np.searchsorted(t, 12.95)] == 1 and g[np.searchsorted(t, 28.0)] == 0
    with pytest.raises(ValueError, match="rate_hz"):
        c.resample(0.0)


def test_tolerance_band_matches_brute_force():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 40.0)
    v = np.abs(np.cumsum(rng.normal(0, 1.0, t.size)))
    v[-1] = 0.0  # cycles end at rest (after the end the target is 0)
    c = DriveCycle("rand", t, v)
    tq = np.linspace(0, 39, 391)
    lo, hi = tolerance_band(c, tq)
    for k, tk in enumerate(tq):
        window = c.speed_at(np.linspace(tk - 1.0, tk + 1.0, 2001))
        assert lo[k] == pytest.approx(window.min() - 2 * KMH, abs=1e-3)
        assert hi[k] == pytest.approx(window.max() + 2 * KMH, abs=1e-3)


@settings(max_examples=30, deadline=None, derandomize=True,
          phases=(Phase.explicit, Phase.reuse, Phase.generate, Phase.shrink))  # no 'explain': needs libcst
@given(
    dts=st.lists(st.floats(0.05, 5.0), min_size=1, max_size=40),
    speeds=st.lists(st.floats(0.0, 200.0), min_size=41, max_size=41),
    gears=st.lists(st.integers(0, 6), min_size=41, max_size=41),
)
def test_csv_round_trip(tmp_path_factory, dts, speeds, gears):
    t = np.concatenate([[0.0], np.cumsum(dts)])
    v = np.array(speeds[: t.size])
    g = np.array(gears[: t.size])
    path = tmp_path_factory.mktemp("rt") / "c.csv"
    path.write_text("time_s,speed_kmh,gear\n" + "".join(f"{float(a)!r},{float(b)!r},{c}\n" for a, b, c in zip(t, v, g)))
    c = load_csv(path)
    np.testing.assert_array_equal(c.time_s, t)
    np.testing.assert_allclose(c.speed_mps * 3.6, v, rtol=1e-15, atol=1e-12)
    np.testing.assert_array_equal(c.gear, g)
    assert c.distance_km == pytest.approx(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t)) / 3600, rel=1e-12, abs=1e-15)
