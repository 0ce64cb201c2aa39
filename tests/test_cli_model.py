"""The `mpc-throttle` command: demo, static map, params; bad input exits 2 with one line."""

import json
import math
import subprocess
import sys

import pytest

from mpc_throttle import ThrottleParams, preset
from mpc_throttle.cli import main


def test_demo_prints_figures_and_writes_plot(tmp_path, capsys):
    out = tmp_path / "steps.png"
    assert main(["demo", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "10→80°" in text and "settle" in text
    assert out.stat().st_size > 10_000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_static_map_plot(tmp_path, capsys):
    out = tmp_path / "map.png"
    assert main(["static-map", "--throttle", "aged_350k", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    p = preset("aged_350k")
    assert f"{2 * p.T_c / p.K:.2f} %" in text
    assert out.stat().st_size > 10_000


def test_params_json_round_trips_through_a_file(tmp_path, capsys):
    assert main(["params", "--throttle", "hot", "--json"]) == 0
    f = tmp_path / "hot.json"
    f.write_text(capsys.readouterr().out)
    assert ThrottleParams.from_json(f) == preset("hot")
    assert main(["params", "--throttle", str(f)]) == 0
    assert f"{math.degrees(preset('hot').theta_lh_plus):7.3f}°" in capsys.readouterr().out


@pytest.mark.parametrize("spec,fragment", [("brand_new", "unknown throttle"), ("missing.json", "cannot read")])
def test_bad_throttle_exits_2_with_one_line(spec, fragment, tmp_path):
    r = subprocess.run([sys.executable, "-m", "mpc_throttle.cli", "params", "--throttle", spec],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2
    assert fragment in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_invalid_parameter_file_exits_2(tmp_path):
    d = preset("new").as_dict()
    d["theta_max"] = 85.0  # degrees by mistake
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(d))
    r = subprocess.run([sys.executable, "-m", "mpc_throttle.cli", "params", "--throttle", str(f)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "radians, not degrees" in r.stderr
