"""The deploy-pi command line: run --sim, build, and its error messages."""

import json
import tarfile

import pytest

from deploy_pi.cli import main, reference_profile
from identification.logs import read_log


def test_run_sim_holds_a_reference_and_writes_log_and_health(tmp_path, capsys):
    log, health = tmp_path / "run.csv", tmp_path / "health.json"
    rc = main(["run", "--sim", "--duration", "1.5", "--reference", "hold:35", "--log", str(log),
               "--health", str(health), "--overrun-ms", "500"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "cycles" in out and "final angle" in out
    lg = read_log(log)
    cycles = int(out.split("deploy-pi run: ")[1].split(" cycles")[0])
    # every cycle run is logged; on a loaded machine stalls skip releases (counted, not run)
    assert len(lg) == cycles and cycles >= 375 and abs(lg.theta_deg[-1] - 35.0) < 1.0
    h = json.loads(health.read_text())
    assert h["faults"] == 0 and h["controller"] == "pid" and abs(h["theta_deg"] - 35.0) < 1.0


def test_build_writes_a_bundle(tmp_path, capsys):
    assert main(["build", "--controller", "pid", "--preset", "hot", "--out", str(tmp_path / "b")]) == 0
    with tarfile.open(tmp_path / "b.tar.gz") as t:
        names = t.getnames()
    assert {"loop.json", "params.json", "manifest.json", "app/deploy_pi/loop.py"} <= set(names)
    assert "app/mpc_throttle/control/pid.py" in names and not any("__pycache__" in n for n in names)


def test_errors_say_what_to_do(capsys):
    from deploy_pi.runtime import LoopConfigError

    with pytest.raises(LoopConfigError, match="steps, sine or hold:DEG"):
        reference_profile("zigzag")
    assert main(["run", "--sim", "--reference", "zigzag"]) == 2
    assert "reference must be 'steps', 'sine', 'hold:DEG' or 'none'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["run", "--sim", "--controller", "lqr"])


def test_calibrate_sim_writes_params(tmp_path, capsys):
    from mpc_throttle.model.params import ThrottleParams
    from mpc_throttle.model.presets import preset

    assert main(["calibrate", "--sim", "--sim-preset", "hot", "--out", str(tmp_path), "--sweep-periods", "1"]) == 0
    got, true = ThrottleParams.from_json(tmp_path / "params.json"), preset("hot")
    # K is held at the prior's (new) value: compare what is identifiable, T_c/K
    assert float(got.T_c / got.K) == pytest.approx(float(true.T_c / true.K), rel=0.05)
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize("case", ["missing", "directory", "not_a_library", "wrong_controller", "c_runtime"])
def test_a_c_library_that_cannot_be_used_exits_2_with_one_line(tmp_path, capsys, case):
    """--c-library is used or refused: never a silent fall-back to the Python OSQP."""
    lib = {"missing": tmp_path / "libthr_mpc.so", "directory": tmp_path,
           "not_a_library": tmp_path / "text.so"}.get(case, tmp_path / "text.so")
    (tmp_path / "text.so").write_text("not a shared library\n")
    args = ["run", "--sim", "--duration", "0.2", "--controller", "pid" if case == "wrong_controller" else "mpc",
            "--c-library", str(lib), "--log", str(tmp_path / "run.csv")]
    if case != "c_runtime":
        args += ["--runtime", "python"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    expect = {"missing": "no such file", "directory": "a directory", "not_a_library": "cannot be loaded",
              "wrong_controller": "controller 'mpc'", "c_runtime": "--runtime python"}[case]
    assert expect in err and "--c-library" in err, err
    assert not (tmp_path / "run.csv").exists()  # refused before the loop ran
