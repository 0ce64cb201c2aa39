"""Identification logs: round trip, files written by other programs, clear errors for broken files."""

import numpy as np
import pytest

from identification.logs import Log, LogError, LogWriter, read_log, write_log


def _arrays(n=50, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.002
    u = rng.uniform(-100, 100, n)
    th = np.radians(rng.uniform(0, 85, n))
    return t, u, th


def test_round_trip_and_degrees_at_the_edge(tmp_path):
    t, u, th = _arrays()
    p = tmp_path / "a.csv"
    write_log(p, time_s=t, u_pct=u, theta_rad=th, extra={"r_deg": np.degrees(th) + 1}, comments=["preset new"])
    text = p.read_text().splitlines()
    assert text[0] == "# preset new"
    assert text[1] == "time_s,u_pct,theta_deg,r_deg"
    assert float(text[2].split(",")[2]) == pytest.approx(np.degrees(th[0]), rel=1e-8)
    log = read_log(p)
    np.testing.assert_allclose(log.time_s, t, atol=1e-12)
    np.testing.assert_allclose(log.u_pct, u, rtol=1e-8)
    np.testing.assert_allclose(log.theta_rad, th, rtol=1e-8)
    np.testing.assert_allclose(log.extra["r_deg"], np.degrees(th) + 1, rtol=1e-8)
    assert log.comments == ("preset new",)
    assert log.dt == pytest.approx(0.002)
    assert log.is_uniform()


def test_foreign_file_with_reordered_and_extra_columns(tmp_path):
    t, u, th = _arrays()
    p = tmp_path / "rig.csv"
    table = np.column_stack([np.degrees(th), t, np.zeros_like(t), u])
    np.savetxt(p, table, delimiter=",", header="theta_deg,time_s,current_A,u_pct", comments="")
    log = read_log(p)
    np.testing.assert_allclose(log.theta_rad, th, rtol=1e-12)
    np.testing.assert_allclose(log.u_pct, u, rtol=1e-12)
    assert "current_A" in log.extra


def test_streaming_writer_matches_batch_writer(tmp_path):
    t, u, th = _arrays(n=23)
    with LogWriter(tmp_path / "s.csv", extra_columns=("r",), flush_every=7) as w:
        for k in range(t.size):
            w.write(float(t[k]), float(u[k]), float(th[k]), 1.0)
    log = read_log(tmp_path / "s.csv")
    np.testing.assert_allclose(log.theta_rad, th, rtol=1e-8)
    assert len(log) == 23


@pytest.mark.parametrize(
    "content, fragment",
    [
        ("time_s,u_pct\n0,1\n", "lacks column(s) ['theta_deg']"),
        ("time_s,u_pct,theta_deg\n0,1,2\n0.002,abc,2\n0.004,1,2\n", "line 3, column 'u_pct'"),
        ("time_s,u_pct,theta_deg\n0,1,2\n0.002,1\n0.004,1,2\n", "line 3: 2 fields"),
        ("time_s,u_pct,theta_deg\n0,1,2\n0.002,1,2\n0.002,1,2\n", "line 4, column 'time_s'"),
        ("time_s,u_pct,theta_deg\n0,1,2\n0.002,150,2\n0.004,1,2\n", "line 3, column 'u_pct'"),
        ("time_s,u_pct,theta_deg\n0,1,2\n", "at least 3 samples"),
        ("# only a comment\n", "no header"),
        ("time_s,u_pct,theta_deg\n0,1,inf\n0.002,1,2\n0.004,1,2\n", "not a finite number"),
        ("time_s,u_pct,theta_deg\nnan,1,2\n0.002,1,2\n0.004,1,2\n", "column 'time_s'"),
        ("time_s,u_pct,theta_deg\n0,1,nan\n0.002,nan,2\n0.004,1,\n", "every one of its 3 data lines is a gap"),
    ],
)
def test_broken_files_fail_clearly(tmp_path, content, fragment):
    p = tmp_path / "bad.csv"
    p.write_text(content)
    with pytest.raises(LogError) as exc:
        read_log(p)
    assert fragment in str(exc.value)
    assert isinstance(exc.value, ValueError)


def test_missing_and_binary_files(tmp_path):
    with pytest.raises(LogError, match="cannot open"):
        read_log(tmp_path / "nope.csv")
    p = tmp_path / "bin.csv"
    p.write_bytes(b"\xff\xfe\x00\x01" * 10)
    with pytest.raises(LogError):
        read_log(p)


def test_log_validation_and_uniformity():
    t, u, th = _arrays()
    with pytest.raises(LogError, match="u_pct"):
        Log(t, u * 2, th)
    t2 = t.copy()
    t2[10:] += 0.05
    log = Log(t2, u, th)
    assert not log.is_uniform()
    with pytest.raises(LogError, match="uniform sampling"):
        log.require_uniform()
    assert len(log.slice(0.0, t2[10])) == 10
    with pytest.raises(LogError, match="exactly one"):
        write_log("x.csv", time_s=t, u_pct=u)


def test_nan_rows_are_gaps_and_split_the_log_into_segments(tmp_path):
    """The Pi's run.csv after an ADC fault: nan rows (and an empty field) are kept as gaps."""
    t, u, th = _arrays(n=40)
    rows = ["time_s,u_pct,theta_deg"]
    for k in range(40):
        theta = "nan" if 10 <= k < 13 else ("" if k == 25 else f"{np.degrees(th[k]):.9g}")
        rows.append(f"{t[k]:.9g},{u[k]:.9g},{theta}")
    p = tmp_path / "run.csv"
    p.write_text("\n".join(rows) + "\n")
    log = read_log(p)
    assert len(log) == 40 and int(log.gaps.sum()) == 4
    segs = log.segments()
    assert [len(s) for s in segs] == [10, 12, 14]
    assert [int(s.extra["sample"][0]) for s in segs] == [0, 13, 26]
    np.testing.assert_allclose(segs[1].theta_rad, th[13:25], rtol=1e-8)
    assert all(s.is_uniform() for s in segs)
    assert [len(s) for s in log.segments(min_samples=12)] == [12, 14]
    with pytest.raises(LogError, match="longest clean stretch is 14 samples"):
        log.require_segments(20, "this method")


def test_a_pause_in_time_also_splits_the_log():
    t, u, th = _arrays(n=30)
    t = t.copy()
    t[20:] += 0.1  # the loop paused for 100 ms
    segs = Log(t, u, th).segments()
    assert [len(s) for s in segs] == [20, 10]


def test_with_gaps_and_bad_masks():
    t, u, th = _arrays(n=20)
    log = Log(t, u, th).with_gaps(np.arange(20) == 5)
    assert np.isnan(log.theta_rad[5]) and np.isnan(log.u_pct[5]) and int(log.gaps.sum()) == 1
    with pytest.raises(LogError, match="mask"):
        log.with_gaps(np.zeros(3, dtype=bool))
    with pytest.raises(LogError, match="nan"):
        Log(t, u, np.where(np.arange(20) == 3, np.inf, th))
