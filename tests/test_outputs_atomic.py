"""Outputs are checked before the first write and renamed into place: a failing command leaves
what was there before intact (throttle-ident; deploy-pi build is in test_pi_build.py)."""

import pytest

from identification import cli as ident_cli
from mpc_throttle.model.files import OutputPathError, atomic_output, check_output_path, write_text_atomic


def test_a_failed_experiment_write_leaves_the_old_file(tmp_path, monkeypatch, capsys):
    out = tmp_path / "s.csv"
    out.write_text("previous run\n")
    real = ident_cli._write_columns

    def write_then_fail(path, *a, **kw):
        real(path, *a, **kw)  # the whole file is written ...
        raise OSError(28, "No space left on device")  # ... and then the disk fills
    monkeypatch.setattr(ident_cli, "_write_columns", write_then_fail)
    assert ident_cli.main(["experiment", "sweep", "--out", str(out)]) == 2
    assert out.read_text() == "previous run\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.csv"]  # no temporary left


def test_fit_checks_every_output_before_writing_any(tmp_path, capsys):
    log = tmp_path / "sweep.csv"
    assert ident_cli.main(["experiment", "sweep", "--simulate", "new", "--periods", "1", "--out", str(log)]) == 0
    p, r = tmp_path / "P.json", tmp_path / "R.json"
    rc = ident_cli.main(["fit", str(log), "--method", "hysteresis", "--out", str(p), "--report", str(r),
                         "--plot", str(tmp_path / "bad" / "dir" / "x.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "bad/dir" in err[0]
    assert not p.exists() and not r.exists()


def test_output_path_checks():
    with pytest.raises(OutputPathError, match="is a directory"):
        check_output_path("/tmp")
    with pytest.raises(OutputPathError, match="does not exist"):
        check_output_path("/nonexistent-dir-xyz/out.csv")


def test_atomic_output_keeps_the_old_file_on_an_exception(tmp_path):
    f = tmp_path / "x.json"
    write_text_atomic(f, "one\n")
    with pytest.raises(RuntimeError), atomic_output(f) as tmp:
        with open(tmp, "w") as fh:
            fh.write("half")
        raise RuntimeError("midway")
    assert f.read_text() == "one\n" and [p.name for p in tmp_path.iterdir()] == ["x.json"]
