"""`throttle-bench run` on the user's own files in their own folders: a cycle CSV in one
subdirectory, a params JSON in another, an output directory that does not exist yet, driveability
and the step suite on; results keyed by the file stems, step rows for every controller."""

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from benchmarks.cli import main
from benchmarks.cli.report import SCHEMA_VERSION, STEP_FIELDS
from benchmarks.loop.steps import STEP_SUITE
from mpc_throttle.control.catalog import CATALOG
from mpc_throttle.model.presets import preset


def _city_cycle(path, seconds=40.0, seed=0):
    """A seeded stop-and-go cycle inside a city's speeds (0–50 km/h, gentle accelerations)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds + 1.0, 1.0)
    v = np.zeros_like(t)
    top = rng.uniform(25.0, 50.0)
    ramp = np.clip((t - 3.0) * rng.uniform(3.0, 5.0), 0.0, top)  # km/h per s: ≈ 1 m/s²
    down = np.clip((seconds - 3.0 - t) * 4.0, 0.0, None)
    v = np.minimum(ramp, down)
    path.write_text("time_s,speed_kmh\n" + "".join(f"{a:.1f},{b:.2f}\n" for a, b in zip(t, v)))


def _unit(path, seed=1):
    """A throttle between the presets: the aged one with seeded changes inside the physical ranges."""
    rng = np.random.default_rng(seed)
    p = preset("aged_350k")
    p = p.replace(T_c=float(p.T_c) * rng.uniform(0.9, 1.2), K_fv=float(p.K_fv) * rng.uniform(0.9, 1.1))
    p.to_json(path)


@pytest.fixture(scope="module")
def user_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("user")
    (base / "my" / "cycles").mkdir(parents=True)
    (base / "units").mkdir()
    _city_cycle(base / "my" / "cycles" / "city.csv")
    _unit(base / "units" / "unit7.json")
    out = base / "results" / "run1"  # does not exist yet
    rc = main(["run", "--cycle", str(base / "my" / "cycles" / "city.csv"), "--throttle",
               str(base / "units" / "unit7.json"), "--throttle", "new", "--quiet", "--out", str(out)])
    return rc, out


def test_user_files_run_end_to_end(user_run):
    rc, out = user_run
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["schema_version"] == SCHEMA_VERSION
    assert doc["names"] == {"cycles": ["city"], "throttles": ["unit7", "new"]}
    rows = doc["results"]
    assert {(r["cycle"], r["throttle"]) for r in rows} == {("city", "unit7"), ("city", "new")}
    assert {r["controller"] for r in rows} == set(CATALOG)
    for r in rows:  # driveability on: the coupled figures are there and finite where defined
        assert math.isfinite(r["drive_speed_rms_kmh"]) and math.isfinite(r["drive_torque_rms_nm"])
        assert r["drive_tipins"] >= 1
    assert (out / "window_city_unit7.png").read_bytes()[:4] == b"\x89PNG"
    # per controller: wall time and real-time factor, shared (and said so) by mpc and empc
    ctrl = doc["controllers"]
    assert set(ctrl) == set(CATALOG)
    assert ctrl["mpc"]["real_time_factor"] == ctrl["empc"]["real_time_factor"]
    assert ctrl["empc"]["shared_with"] == ["mpc"] and ctrl["pid"]["shared_with"] == []
    for d in ctrl.values():
        assert d["wall_s"] > 0 and d["real_time_factor"] == pytest.approx(d["simulated_s"] / d["wall_s"])


def test_step_rows_cover_every_controller_as_data(user_run):
    _, out = user_run
    doc = json.loads((out / "results.json").read_text())
    steps = doc["steps"]
    moves = {c.name for c in STEP_SUITE}
    for name in CATALOG:
        for th in ("unit7", "new"):
            got = {r["move"] for r in steps if r["controller"] == name and r["throttle"] == th}
            assert got == moves, (name, th)
    assert all(set(r) == set(STEP_FIELDS) for r in steps)
    with open(out / "steps.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == len(steps) and list(table[0]) == list(STEP_FIELDS)
    for a, b in zip(steps, table):
        assert a["controller"] == b["controller"] and a["move"] == b["move"]
        assert float(b["t_settle_ms"]) == pytest.approx(a["t_settle_ms"]) or not math.isfinite(a["t_settle_ms"])
    # the Markdown table is rendered from the same rows: every row's figures appear in the report
    report = (out / "report.md").read_text()
    for r in steps[:: max(len(steps) // 7, 1)]:
        assert f"| {r['controller']} | {r['throttle']} | {r['move']} | {r['t_settle_ms']:.1f} |" in report


def test_two_inputs_with_one_name_are_refused(tmp_path):
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        _city_cycle(tmp_path / d / "city.csv")
    r = subprocess.run([sys.executable, "-m", "benchmarks.cli", "run", "--cycle", str(tmp_path / "a" / "city.csv"),
                        "--cycle", str(tmp_path / "b" / "city.csv"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "name 'city'" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()  # nothing written before the inputs were checked
