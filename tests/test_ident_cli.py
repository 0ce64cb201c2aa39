"""throttle-ident on logs written by another program, and its errors."""

import json

import numpy as np
import pytest

from identification.cli import main
from identification.experiment import random_steps_reference, simulate_closed_loop, simulate_open_loop, triangle_sweep
from identification.logs import read_log
from mpc_throttle.model import ThrottleParams, preset


def _numpy_csv(path, log, extra_first=True):
    """Write a log the way a user's own script would: numpy, other column order, an extra column."""
    table = np.column_stack([np.zeros(len(log)), log.theta_deg, log.time_s, log.u_pct])
    np.savetxt(path, table, delimiter=",", header="supply_V,theta_deg,time_s,u_pct", comments="", fmt="%.8f")


@pytest.fixture(scope="module")
def steps_csv(tmp_path_factory):
    p = preset("aged_350k")
    log = simulate_closed_loop(p, random_steps_reference(20.0, seed=5), prior=preset("new"), seed=6)
    path = tmp_path_factory.mktemp("cli") / "steps.csv"
    _numpy_csv(path, log)
    return path, p


def test_fit_batch_ls_writes_params_and_report(steps_csv, tmp_path, capsys):
    path, truth = steps_csv
    out, rep = tmp_path / "p.json", tmp_path / "r.json"
    assert main(["fit", str(path), "--method", "batch-ls", "--out", str(out), "--report", str(rep),
                 "--K", "0.03"]) == 0
    text = capsys.readouterr().out
    assert "T_c_K" in text and "±" in text
    p = ThrottleParams.from_json(out)
    assert p.K == 0.03
    assert p.T_c / p.K == pytest.approx(truth.T_c / truth.K, rel=0.05)
    assert p.J / p.K == pytest.approx(truth.J / truth.K, rel=0.10)
    report = json.loads(rep.read_text())
    assert report["method"] == "batch-ls" and "T_c_K" in report["std"]


def test_fit_hysteresis_with_plot(tmp_path, capsys):
    truth = preset("new")
    log = simulate_open_loop(truth, triangle_sweep(40.0, 20.0, 2.0), seed=9)
    path = tmp_path / "sweep.csv"
    _numpy_csv(path, log)
    png = tmp_path / "h.png"
    args = ["fit", str(path), "--method", "hysteresis", "--plot", str(png), "--out", str(tmp_path / "o.json")]
    assert main(args) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    p = ThrottleParams.from_json(tmp_path / "o.json")
    assert np.degrees(p.theta_lh_plus) == pytest.approx(np.degrees(truth.theta_lh_plus), abs=0.3)
    assert "theta_lh_plus" in capsys.readouterr().out


@pytest.mark.parametrize("content, fragment", [
    ("time_s,u_pct\n0,1\n0.002,1\n0.004,1\n", "theta_deg"),
    ("time_s,u_pct,theta_deg\n0,1,10\n0.002,x,10\n0.004,1,10\n", "line 3"),
    ("time_s,u_pct,theta_deg\n0,1,10\n0.001,1,10\n0.004,1,10\n0.005,1,10\n0.1,1,10\n", "uniform"),
])
def test_broken_files_fail_clearly(tmp_path, capsys, content, fragment):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    assert main(["fit", str(path), "--method", "batch-ls"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("throttle-ident: error:") and fragment in err


def test_bad_prior_and_missing_file(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "none.csv")]) == 2
    assert "cannot open" in capsys.readouterr().err
    path = tmp_path / "ok.csv"
    path.write_text("time_s,u_pct,theta_deg\n0,1,10\n0.002,1,10\n0.004,1,10\n")
    assert main(["fit", str(path), "--prior", "older"]) == 2
    assert "neither a preset" in capsys.readouterr().err


def test_experiment_inputs(tmp_path):
    sweep = tmp_path / "sweep.csv"
    assert main(["experiment", "sweep", "--out", str(sweep)]) == 0
    data = np.loadtxt(sweep, delimiter=",", skiprows=2)
    assert data.shape == (20000, 2)
    np.testing.assert_allclose(data[:, 1], triangle_sweep(40.0, 20.0, 2.0), atol=1e-6)
    steps = tmp_path / "steps.csv"
    assert main(["experiment", "steps", "--out", str(steps), "--duration", "5", "--seed", "3"]) == 0
    ref = np.loadtxt(steps, delimiter=",", skiprows=2)
    np.testing.assert_allclose(ref[:, 1], np.degrees(random_steps_reference(5.0, seed=3)), atol=1e-6)


def test_experiment_simulate_writes_a_log_that_fits(tmp_path, capsys):
    out = tmp_path / "sim.csv"
    assert main(["experiment", "steps", "--out", str(out), "--simulate", "new", "--duration", "10"]) == 0
    log = read_log(out)
    assert len(log) == 5000 and "theta_ref_deg" in log.extra
    assert main(["fit", str(out), "--method", "batch-ls"]) == 0
