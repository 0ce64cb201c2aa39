"""Every adaptive run writes what each adaptive controller holds at the end as a params JSON that
`--calibration` reads back (issue 12 point 6): the file an ECU would keep."""

import json
import math

import numpy as np
import pytest

from benchmarks.cli import main
from mpc_throttle.model.params import IDENTIFIABLE, ThrottleParams
from mpc_throttle.model.presets import preset


def test_an_adaptive_run_writes_params_json_that_calibration_accepts(tmp_path, capsys):
    out = tmp_path / "adaptive"
    assert main(["run", "--adaptive", "on", "--cycle", "us06", "--seconds", "20", "--controllers", "pid",
                 "--throttle", "aged_350k", "--no-steps", "--no-driveability", "--quiet", "--out", str(out)]) == 0
    capsys.readouterr()
    doc = json.loads((out / "results.json").read_text())
    listing = {(r["controller"], r["throttle"]): r for r in doc["adapted_params"]}
    assert set(listing) == {("pid", "aged_350k")}  # pid-fixed, the baseline, does not adapt
    path = out / listing[("pid", "aged_350k")]["file"]
    assert path.name == "pid_aged_350k.json" and path.parent.name == "adapted"
    held = ThrottleParams.from_json(path)
    # what the controller holds: the calibration with the estimator's figures results.json reports
    row = next(r for r in doc["results"] if r["controller"] == "pid" and r["throttle"] == "aged_350k")
    new = preset("new")
    assert held.K == new.K and held.theta_min == new.theta_min and held.theta_max == new.theta_max
    for name, v in zip(IDENTIFIABLE, held.to_vector()):
        key = f"identified_{name}_deg" if name.startswith("theta_") else f"identified_{name}"
        want = row[key]
        assert (math.degrees(v) if name.startswith("theta_") else v) == pytest.approx(want, rel=1e-12), name
    assert "identified_theta_lh_minus_deg" in row and "identified_theta_lh_plus_deg" in row
    # the estimator moved something (20 s of US06 excite it): the file is not the calibration again
    assert not np.allclose(held.to_vector(), new.to_vector(), rtol=1e-6, atol=0.0)
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]

    again = tmp_path / "reuse"
    assert main(["run", "--calibration", str(path), "--cycle", "us06", "--seconds", "4", "--controllers", "pid",
                 "--throttle", "aged_350k", "--no-steps", "--no-driveability", "--quiet", "--out", str(again)]) == 0
    capsys.readouterr()
    reused = json.loads((again / "results.json").read_text())
    assert reused["config"]["calibration"] == str(path) and not (again / "adapted").exists()


def test_an_adapted_folder_taken_by_a_file_is_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "adapted").write_text("mine\n")
    assert main(["run", "--adaptive", "on", "--cycle", "us06", "--seconds", "2", "--controllers", "pid",
                 "--no-steps", "--no-driveability", "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "is not a folder" in err
    assert (out / "adapted").read_text() == "mine\n" and not (out / "results.json").exists()
