"""Every script in examples/ runs, and what it prints follows from the physics it shows."""

import importlib.util
import math
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_example_has_a_test():
    tested = {"step_a_controller", "identify_from_csv", "run_one_cycle", "explicit_law"}
    assert {p.stem for p in EXAMPLES.glob("*.py")} == tested


@pytest.mark.parametrize("name", ["pid", "empc"])
def test_step_a_controller_reaches_the_target(name, capsys):
    theta = _load("step_a_controller").main(name)
    assert abs(theta - 80.0) < 0.5  # the 10→80° move takes ~0.1 s; 0.5 s is settled
    assert "80°" in capsys.readouterr().out


def test_identify_from_csv_recovers_the_aged_throttle(capsys):
    ratios = _load("identify_from_csv").main()
    for k, v in ratios.items():  # identified / truth
        assert abs(v - 1.0) < 0.1, (k, v)


def test_run_one_cycle_prints_both_throttles(capsys):
    m = _load("run_one_cycle").main("ece15", "pid", "20")
    assert set(m) == {"new", "aged_350k"}
    assert all(0.0 < v["rms_deg"] < 2.0 for v in m.values())


def test_explicit_law_matches_the_online_mpc(tmp_path):
    u_e, u_o = _load("explicit_law").main(str(tmp_path))
    assert math.isclose(u_e, u_o, abs_tol=1e-3)
    assert "thr_" in (tmp_path / "thr_empc.c").read_text()
