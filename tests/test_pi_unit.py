"""The systemd unit of the Pi loop: a hardened system unit run as the deploying user, escaped so
that any directory survives (spaces, %, $, quotes), accepted by ``systemd-analyze verify``; and
the install through ``sudo -n`` that stops with the command to run by hand."""

import os
import shutil
import subprocess
import sys

import pytest

from deploy_pi import remote

WEIRD = ["plain", "with space", "100% sure", "cost $HOME", "semi;colon", "quote'single", "ünïcode"]


def _unquote_exec(line):
    """Split an ExecStart value by systemd's rules (double quotes, backslash escapes, %% and $$)."""
    words, cur, i, inq, started = [], [], 0, False, False
    while i < len(line):
        c = line[i]
        if c == "\\" and i + 1 < len(line):
            cur.append(line[i + 1])
            i += 2
            continue
        if c == '"':
            inq, started = not inq, True
        elif c == " " and not inq:
            if cur or started:
                words.append("".join(cur))
            cur, started = [], False
        elif c in "%$" and line[i + 1:i + 2] == c:
            cur.append(c)
            i += 1
        elif c in "%$":
            raise AssertionError(f"unescaped {c!r} in {line!r}")
        else:
            cur.append(c)
        i += 1
    if cur or started:
        words.append("".join(cur))
    return words


def _setting(text, key):
    return [ln.split("=", 1)[1] for ln in text.splitlines() if ln.startswith(key + "=")]


@pytest.mark.parametrize("name", WEIRD)
def test_exec_start_survives_any_directory(name):
    d = f"/home/pi/{name}/mpc-throttle"
    text = remote.unit_text(d, f"{d}/venv/bin/python", "pi", "pid")
    (line,) = _setting(text, "ExecStart")
    assert _unquote_exec(line) == [f"{d}/venv/bin/python", "-m", "deploy_pi.cli", "run", "--config",
                                   f"{d}/loop.json"]
    assert _setting(text, "WorkingDirectory") == [d.replace("%", "%%")]


def test_the_unit_is_hardened_and_a_system_unit():
    text = remote.unit_text("/home/pi/mpc-throttle", "/home/pi/mpc-throttle/venv/bin/python", "pi", "pid")
    want = {"User": "pi", "SupplementaryGroups": "gpio i2c dialout",
            "AmbientCapabilities": "CAP_SYS_NICE CAP_IPC_LOCK", "NoNewPrivileges": "yes",
            "ProtectSystem": "strict", "ReadWritePaths": '"/home/pi/mpc-throttle"', "PrivateTmp": "yes",
            "WantedBy": "multi-user.target"}
    for key, value in want.items():
        assert _setting(text, key) == [value], key
    assert remote.UNIT_DIR == "/etc/systemd/system"


def test_control_characters_are_refused():
    with pytest.raises(remote.UnitError, match="control character"):
        remote.unit_text("/home/pi/a\nExecStartPre=/bin/rm", "/usr/bin/python3", "pi", "pid")
    with pytest.raises(remote.UnitError, match="without quotes, backslashes"):
        remote.unit_text('/home/pi/back\\slash', "/usr/bin/python3", "pi", "pid")
    with pytest.raises(remote.UnitError, match="login name"):
        remote.unit_text("/home/pi/x", "/usr/bin/python3", "pi\n", "pid")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs Debian's systemd (CI installs it)")
@pytest.mark.parametrize("name", ["with space", "100% sure", "cost $HOME"])
def test_systemd_analyze_verify_accepts_the_unit(name, tmp_path):
    import pwd

    d = tmp_path / name / "mpc-throttle"
    d.mkdir(parents=True)
    user = pwd.getpwuid(os.geteuid()).pw_name
    text = remote.unit_text(str(d), sys.executable, user, "pid")
    unit = tmp_path / remote.UNIT_NAME
    unit.write_text(text)
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    lines = [ln for ln in (r.stderr + r.stdout).splitlines() if remote.UNIT_NAME in ln or "ignoring" in ln]
    assert r.returncode == 0 and not lines, r.stderr


def test_without_a_password_free_sudo_install_stops_with_what_to_run(tmp_path, monkeypatch):
    """A non-root deploy: every root step goes through sudo -n; when sudo wants a password the
    report says so in one line and gives the command to run by hand."""
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "sudo").write_text("#!/bin/sh\necho 'sudo: a password is required' >&2\nexit 1\n")
    (fake / "sudo").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake}:{os.environ['PATH']}")
    monkeypatch.setattr(os, "geteuid", lambda: 1000 if os.getuid() == 0 else os.getuid())
    import pwd

    monkeypatch.setattr(pwd, "getpwuid", lambda uid: pwd.struct_passwd(("pi", "x", 1000, 1000, "", "/home/pi",
                                                                        "/bin/sh")))
    steps = []
    rep = remote.install_unit(str(tmp_path), "/usr/bin/python3", "pid", steps)
    assert rep["ok"] is False and "sudo asks for a password" in rep["error"]
    assert rep["fix"].startswith("sudo install -m 0644 ") and "systemctl enable --now" in rep["fix"]
    assert (tmp_path / remote.UNIT_NAME).read_text().count("User=pi") == 1
