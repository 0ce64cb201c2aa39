"""Small points of the deployment (issue 13, point 13): strict host/user validation, a pid file
that holds no pid, a target Python without tarfile's extraction filter."""

import io
import json
import subprocess
import sys
import tarfile

import pytest

from deploy_pi import deploy, remote
from deploy_pi.cli import main
from deploy_pi.deploy import DeployError, SSHTarget


@pytest.mark.parametrize("host,user", [("pi\n", None), ("raspberrypi", "pi\n"), ("pi;x", None), ("-oProxy", None)])
def test_host_and_user_are_validated_whole(host, user):
    with pytest.raises(DeployError):
        SSHTarget(host=host, user=user)


def test_status_with_a_bad_host_is_one_line_exit_2(capsys):
    assert main(["status", "pi@host;x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "host must be a plain host name" in err[0]


@pytest.mark.parametrize("text", ["", "garbage", "0", "-1", "１２３"])
def test_an_empty_or_garbage_pid_file_is_not_a_running_loop(text, tmp_path, capsys, monkeypatch):
    (tmp_path / "manifest.json").write_text("{}")
    (tmp_path / "loop.pid").write_text(text)
    monkeypatch.setattr(remote, "_has_systemd", lambda: False)
    remote.status(str(tmp_path))
    out = json.loads(capsys.readouterr().out)
    assert out["process"].startswith("unknown") and "does not hold a process id" in out["process"]


def test_a_live_pid_file_is_running(tmp_path, capsys, monkeypatch):
    import os

    (tmp_path / "manifest.json").write_text("{}")
    (tmp_path / "loop.pid").write_text(f"{os.getpid()}\n")
    monkeypatch.setattr(remote, "_has_systemd", lambda: False)
    remote.status(str(tmp_path))
    assert json.loads(capsys.readouterr().out)["process"] == f"running (pid {os.getpid()})"


def test_the_target_refuses_a_python_without_the_tar_extraction_filter(tmp_path):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        data = b"x"
        info = tarfile.TarInfo("a.txt")
        info.size = len(data)
        t.addfile(info, io.BytesIO(data))
    old_python = "import tarfile; del tarfile.data_filter\n" + deploy._UNPACK
    r = subprocess.run([sys.executable, "-c", old_python, str(tmp_path / "d")], input=buf.getvalue(),
                       capture_output=True)
    err = r.stderr.decode().strip().splitlines()
    assert r.returncode == 1 and len(err) == 1 and "no tarfile extraction filter" in err[0]
    assert not (tmp_path / "d").exists()
    r = subprocess.run([sys.executable, "-c", deploy._UNPACK, str(tmp_path / "d")], input=buf.getvalue(),
                       capture_output=True)
    assert r.returncode == 0 and (tmp_path / "d" / "a.txt").read_bytes() == b"x"
