"""``deploy-pi build`` → ``push`` → ``status`` end to end against a real OpenSSH server on localhost.

The test starts its own sshd on a free port with a temporary host key, an authorized client key
and a known_hosts file holding that host key (so host-key checking is on), pushes a bundle with
generated MPC C code into a temporary target directory, lets the target compile it, runs the
installed loop there briefly (simulated hardware), and reads its health back.  Without systemd on
the machine the installer skips the unit and says so.  Skipped only when sshd is not installed
(CI: apt-get install -y openssh-server openssh-client).
"""

import getpass
import json
import os
import shutil
import socket
import subprocess
import sys
import time

import pytest

from deploy_pi.deploy import DeployError, SSHTarget, build_bundle, push, remote_status
from mpc_throttle.model.presets import preset

SSHD = shutil.which("sshd") or ("/usr/sbin/sshd" if os.path.exists("/usr/sbin/sshd") else None)
pytestmark = pytest.mark.skipif(SSHD is None or shutil.which("ssh") is None or shutil.which("ssh-keygen") is None,
                                reason="OpenSSH server/client not installed (apt-get install openssh-server)")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def sshd(tmp_path_factory):
    d = tmp_path_factory.mktemp("sshd")
    for name in ("host_key", "client_key"):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(d / name)], check=True)
    (d / "authorized_keys").write_text((d / "client_key.pub").read_text())
    os.chmod(d / "authorized_keys", 0o600)
    port = _free_port()
    (d / "sshd_config").write_text(f"""Port {port}
ListenAddress 127.0.0.1
HostKey {d / 'host_key'}
PidFile {d / 'sshd.pid'}
AuthorizedKeysFile {d / 'authorized_keys'}
PubkeyAuthentication yes
PasswordAuthentication no
KbdInteractiveAuthentication no
UsePAM no
StrictModes no
PermitRootLogin prohibit-password
LogLevel ERROR
""")
    host_pub = (d / "host_key.pub").read_text().split()
    (d / "known_hosts").write_text(f"[127.0.0.1]:{port} {host_pub[0]} {host_pub[1]}\n")
    if os.geteuid() == 0:
        os.makedirs("/run/sshd", exist_ok=True)  # privilege separation directory
    proc = subprocess.Popen([SSHD, "-D", "-e", "-f", str(d / "sshd_config")], stderr=subprocess.PIPE)
    for _ in range(100):
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            if proc.poll() is not None:
                pytest.fail(f"sshd did not start: {proc.stderr.read().decode()}")
            time.sleep(0.05)
    yield d, port
    proc.terminate()
    proc.wait(timeout=10)
    proc.stderr.close()


def _target(sshd, directory, **kw):
    d, port = sshd
    return SSHTarget(host="127.0.0.1", user=getpass.getuser(), port=port, identity=str(d / "client_key"),
                     known_hosts=str(d / "known_hosts"), directory=str(directory), python=sys.executable, **kw)


def test_build_push_run_status(sshd, tmp_path):
    tar = build_bundle(tmp_path / "bundle", preset("new"), "mpc", {"log": "run.csv"})
    manifest = json.loads((tmp_path / "bundle" / "manifest.json").read_text())
    assert manifest["controller"] == "mpc" and "csrc/osqp/thr_mpc.c" in manifest["files"]
    target_dir = tmp_path / "target"
    target = _target(sshd, target_dir)
    rep = push(tar, target, use_systemd=True)
    assert rep["ok"], rep
    assert any("compiled libthr_mpc.so" in s for s in rep["steps"])
    assert (target_dir / "lib" / "libthr_mpc.so").exists()
    if not rep["systemd"]:
        assert any("no systemd here" in s for s in rep["steps"])
    # the installed venv imports the pushed code (not this checkout) and runs the loop
    vpy = str(target_dir / "venv" / "bin" / "python")
    out = subprocess.run(target.argv([vpy, "-c", "import deploy_pi; print(deploy_pi.__file__)"]),
                         capture_output=True, text=True, check=True).stdout.strip()
    assert out.startswith(str(target_dir / "app"))
    run = subprocess.run(target.argv([vpy, "-m", "deploy_pi.cli", "run", "--config", str(target_dir / "loop.json"),
                                      "--sim", "--no-link", "--duration", "1.0", "--overrun-ms", "500"]),
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    st = remote_status(target)
    assert st["ok"] and st["installed"] and st["bundle"]["controller"] == "mpc"
    assert st["health"]["cycles"] >= 450 and st["health"]["faults"] == 0 and st["health"]["controller"] == "mpc"
    assert "generated OSQP C" in st["health"]["law"]  # the loop ran the C compiled on the target
    assert st["health"]["runtime"] == "c" and (target_dir / "lib" / "rt" / "throttle-rt").exists()  # C runtime
    assert (target_dir / "run.csv").read_text().splitlines()[2] == "time_s,u_pct,theta_deg"


def test_unknown_host_key_is_refused(sshd, tmp_path):
    d, port = sshd
    (tmp_path / "empty_known_hosts").write_text("")
    tar = build_bundle(tmp_path / "bundle", preset("new"), "pid")
    t = SSHTarget(host="127.0.0.1", user=getpass.getuser(), port=port, identity=str(d / "client_key"),
                  known_hosts=str(tmp_path / "empty_known_hosts"), directory=str(tmp_path / "t"), python=sys.executable)
    with pytest.raises(DeployError, match="known_hosts"):
        push(tar, t)
    assert not (tmp_path / "t").exists()


def test_hostile_names_are_rejected_before_ssh_runs():
    for bad in ("-oProxyCommand=touch /tmp/x", "host;rm -rf /", "a b"):
        with pytest.raises(DeployError, match="host"):
            SSHTarget(host=bad)
    with pytest.raises(DeployError, match="directory"):
        SSHTarget(host="pi", directory="-rf")
    # quoting: a directory with spaces and $ reaches the far side as one literal argument
    argv = SSHTarget(host="pi", directory="my dir/$HOME").argv(["python3", "x.py", "my dir/$HOME"])
    assert argv[-1] == "python3 x.py 'my dir/$HOME'"
