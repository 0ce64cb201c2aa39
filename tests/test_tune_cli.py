"""The tuning file (catalogue side) and ``throttle-bench tune``'s bad-input handling."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mpc_throttle.control.catalog import TUNING_FORMAT, TuningFileError, jax_law, load_tuning, pi_law
from mpc_throttle.model.presets import load_throttle


def _write(path, doc):
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


def _good(tmp_path, scale=(1.3, 0.7, 1.1), n=12.0):
    return _write(tmp_path / "t.json", {"format": TUNING_FORMAT, "controller": "pid",
                                        "settings": {"gain_scale": list(scale), "derivative_n": n}})


def test_tuning_file_reaches_both_builders(tmp_path):
    name, st = load_tuning(_good(tmp_path))
    assert name == "pid"
    p = load_throttle("new")
    hand, tuned = jax_law("pid", p).gains(p), jax_law("pid", p, settings=st).gains(p)
    for a, b in zip(hand, tuned):
        np.testing.assert_allclose(b, (1.3 * a[0], 0.7 * a[1], 1.1 * a[2]), rtol=1e-12)
    law = pi_law("pid", settings=st)
    assert law.gain_scale == (1.3, 0.7, 1.1) and law.derivative_n == 12.0
    assert law.ref_lead == law.rate_lead == 0.0  # a file without leads: none
    _write(tmp_path / "l.json", {"format": TUNING_FORMAT, "controller": "pid",
                                 "settings": {"gain_scale": [1, 1, 1], "ref_lead": -0.001, "rate_lead": 0.002}})
    law = pi_law("pid", settings=load_tuning(tmp_path / "l.json")[1])
    assert (law.ref_lead, law.rate_lead) == (-0.001, 0.002)


@pytest.mark.parametrize("doc, words", [
    ({"format": "other", "controller": "pid", "settings": {}}, "not a tuning file"),
    ({"format": TUNING_FORMAT, "controller": "str", "settings": {}}, "no tuned settings"),
    ({"format": TUNING_FORMAT, "controller": "pid", "settings": {"kp": 1.0}}, "unknown pid setting"),
    ({"format": TUNING_FORMAT, "controller": "pid", "settings": {"gain_scale": [1, 0, 1]}}, "gain_scale"),
    ({"format": TUNING_FORMAT, "controller": "pid", "settings": {"derivative_n": "ten"}}, "must be numbers"),
    ({"format": TUNING_FORMAT, "controller": "pid", "settings": {"ref_lead": 0.5}}, "ref_lead"),
])
def test_bad_tuning_files_say_what(tmp_path, doc, words):
    with pytest.raises(TuningFileError, match=words):
        load_tuning(_write(tmp_path / "bad.json", doc))


def test_settings_for_an_untunable_controller_are_refused():
    with pytest.raises(TuningFileError, match="takes no tuned settings"):
        jax_law("str", load_throttle("new"), settings={"gain_scale": [1, 1, 1]})



@pytest.mark.parametrize("argv", [
    ["tune", "--controller", "str"],
    ["tune", "--fleet", "0"],
    ["tune", "--seconds", "0.5"],
    ["tune", "--lr", "-1"],
    ["tune", "--cycle", "nosuchcycle"],
    ["tune", "--out", "/nonexistent-dir/t.json"],
    ["tune", "--out", "a.json", "--plot", "a.json"],
    ["run", "--tuning", "/nonexistent-dir/t.json", "--controllers", "pid"],
])
def test_cli_bad_input_exits_2_with_one_line(argv, tmp_path):
    res = subprocess.run([sys.executable, "-m", "benchmarks.cli", *argv], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert list(tmp_path.iterdir()) == []


def test_mpc_tuning_reaches_every_mpc_builder(tmp_path):
    st = {"q_theta": 3.0e4, "r_du": 1.0e-4, "sigma_d": 0.3}
    _write(tmp_path / "m.json", {"format": TUNING_FORMAT, "controller": "mpc", "settings": st})
    name, kw = load_tuning(tmp_path / "m.json")
    assert name == "mpc"
    assert pi_law("mpc", settings=kw).settings.q_theta == 3.0e4
    assert pi_law("empc", settings=kw).settings.mpc.r_du == 1.0e-4
    with pytest.raises(TuningFileError, match="r_u"):
        pi_law("mpc", settings={"r_u": -1.0})
