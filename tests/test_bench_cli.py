"""`throttle-bench run/list/sensitivity` end to end on a short matrix; bad input exits 2."""

import json
import math
import subprocess
import sys

import pytest

from benchmarks.cli import main


def test_short_matrix_end_to_end(tmp_path, capsys):
    out = tmp_path / "bench"
    jf = tmp_path / "r.json"
    rc = main(["run", "--cycle", "us06", "--cycle", "ece15", "--seconds", "12", "--controllers", "pid,mpc,empc",
               "--no-steps", "--quiet", "--out", str(out), "--json", str(jf)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "settled RMS" in text and "real time" in text
    doc = json.loads(jf.read_text())
    assert doc == json.loads((out / "results.json").read_text())
    assert doc["config"]["cycles"] == ["us06", "ece15"] and doc["config"]["scenario"] == "none"
    assert doc["config"]["ref_rate_deg_s"] == 400.0
    assert doc["versions"]["jax"] and doc["versions"]["numpy"]
    rows = doc["results"]
    assert len(rows) == 2 * 2 * 3  # cycles × throttles × controllers
    assert {r["throttle"] for r in rows} == {"new", "aged_350k"}
    for r in rows:
        assert all(math.isfinite(v) for k, v in r.items() if isinstance(v, float)), r
        assert 0 <= r["settled_pct"] <= 100 and r["rms_settled_deg"] <= r["max_deg"]
        # the shaped reference is easier to follow than the ECU's raw one, never harder
        assert r["rms_deg"] <= r["rms_ecu_deg"] + 1e-9
    # mpc and empc are the same QP in the loop: identical tracking, separate compute-time figures
    by = {(r["cycle"], r["throttle"], r["controller"]): r for r in rows}
    assert by[("us06", "new", "mpc")]["rms_deg"] == by[("us06", "new", "empc")]["rms_deg"]
    assert set(doc["compute_us_per_step"]) == {"pid", "mpc", "empc"}
    report = (out / "report.md").read_text()
    assert "## Summary" in report and "summary.png" in report
    for png in ("summary.png", "error_distribution.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    assert (out / "results.csv").read_text().count("\n") == len(rows) + 1


def test_list_shows_everything(capsys):
    assert main(["list"]) == 0
    text = capsys.readouterr().out
    for word in ("wltc3b", "aged_350k", "empc", "friction_step"):
        assert word in text


@pytest.mark.parametrize("args,fragment", [
    (["run", "--controllers", "pid,lqr"], "unknown controller"),
    (["run", "--cycle", "nosuchcycle"], "unknown drive cycle"),
    (["run", "--throttle", "missing.json"], "cannot read"),
    (["run", "--ref-rate", "-5"], "--ref-rate must be"),
])
def test_bad_input_exits_2_with_one_line(args, fragment, tmp_path):
    r = subprocess.run([sys.executable, "-m", "benchmarks.cli", *args, "--out", str(tmp_path)],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert fragment in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
