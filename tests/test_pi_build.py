"""deploy-pi build never deletes or truncates what it did not make, and a failed rebuild leaves the
previous bundle and tarball as they were."""

import hashlib

import pytest

from deploy_pi import deploy
from deploy_pi.cli import main
from deploy_pi.deploy import DeployError, build_bundle
from mpc_throttle.model.presets import preset


def _digest(path):
    if path.is_file():
        return hashlib.sha256(path.read_bytes()).hexdigest()
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def test_a_directory_that_is_not_a_bundle_is_refused_and_kept(tmp_path, capsys):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("keep\n")
    rc = main(["build", "--out", str(notes)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and str(notes) in err[0] and "did not make" in err[0]
    assert (notes / "todo.txt").read_text() == "keep\n" and not (tmp_path / "notes.tar.gz").exists()


def test_a_tarball_path_holding_another_file_is_refused(tmp_path, capsys):
    (tmp_path / "b.tar.gz").write_bytes(b"my archive")
    assert main(["build", "--out", str(tmp_path / "b")]) == 2
    assert (tmp_path / "b.tar.gz").read_bytes() == b"my archive" and not (tmp_path / "b").exists()
    assert "not a bundle tarball" in capsys.readouterr().err


def test_a_bundle_it_made_is_replaced_and_an_empty_directory_is_used(tmp_path):
    (tmp_path / "b").mkdir()
    build_bundle(tmp_path / "b", preset("new"), "pid")
    first = _digest(tmp_path / "b" / "params.json")
    build_bundle(tmp_path / "b", preset("hot"), "pid")
    assert _digest(tmp_path / "b" / "params.json") != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "b.tar.gz"]  # no temporaries left


def test_files_added_inside_a_bundle_are_not_deleted(tmp_path):
    build_bundle(tmp_path / "b", preset("new"), "pid")
    (tmp_path / "b" / "my-notes.txt").write_text("mine\n")
    build_bundle(tmp_path / "b", preset("new"), "pid")
    kept = [p for p in tmp_path.glob("b.previous-*/my-notes.txt")]
    assert len(kept) == 1 and kept[0].read_text() == "mine\n"
    assert not (tmp_path / "b" / "my-notes.txt").exists() and (tmp_path / "b" / "manifest.json").exists()


@pytest.mark.parametrize("where", ["_copy_package", "_generate_c"])
def test_a_rebuild_that_fails_midway_leaves_the_previous_outputs(tmp_path, monkeypatch, where):
    build_bundle(tmp_path / "b", preset("new"), "pid")
    before_dir, before_tar = _digest(tmp_path / "b"), _digest(tmp_path / "b.tar.gz")
    real = getattr(deploy, where)
    calls = []
    fail_at = 2 if where == "_copy_package" else 1  # the second package copied; the C generation

    def fail(*a, **kw):
        calls.append(1)
        if len(calls) == fail_at:
            raise OSError(28, "No space left on device")
        return real(*a, **kw)
    monkeypatch.setattr(deploy, where, fail)
    with pytest.raises(OSError, match="No space"):
        build_bundle(tmp_path / "b", preset("hot"), "pid")
    assert _digest(tmp_path / "b") == before_dir and _digest(tmp_path / "b.tar.gz") == before_tar
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "b.tar.gz"]


def test_a_loop_config_the_service_could_not_read_is_refused(tmp_path):
    with pytest.raises(DeployError, match="unknown key 'rt_prio'"):
        build_bundle(tmp_path / "b", preset("new"), "pid", {"rt_prio": 3})
    assert not (tmp_path / "b").exists()
