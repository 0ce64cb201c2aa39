"""``deploy-pi build | push | status``: bundle the loop, ship it over ssh, read its health.

**build** writes a bundle directory (and ``.tar.gz``): the source of ``deploy_pi``,
``mpc_throttle`` and ``identification`` under ``app/``; ``params.json``; ``loop.json`` (the
``run`` settings the service uses: controller, mode, serial port, priorities); for the MPCs the
generated C under ``csrc/`` (embedded OSQP for ``mpc``, the explicit law for ``empc``), compiled on
the target; and ``manifest.json`` with SHA-256 of every file.

**push HOST** streams the tarball through ``ssh`` into the target directory (unpacked by a short
Python snippet on the far side), then runs ``app/deploy_pi/remote.py install`` there (venv, C
build, systemd unit with SCHED_FIFO/CPUAffinity/LimitMEMLOCK when the target runs systemd).
**status HOST** runs ``remote.py status`` and returns its JSON (health written by the loop).

ssh is run with argument lists, never a local shell; ``BatchMode=yes`` (key authentication only,
no password prompt) and ``StrictHostKeyChecking=yes`` (the host key must already be in
known_hosts — an unknown or changed key fails).  The remote command line that ssh hands to the
far shell is built with :func:`shlex.join`, and host, user and directory are validated first.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import re
import shlex
import shutil
import subprocess
import tarfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mpc_throttle.control.catalog import controller_names
from mpc_throttle.model.params import ThrottleParams

__all__ = ["SSHTarget", "DeployError", "build_bundle", "push", "remote_status", "CONTROLLERS"]

CONTROLLERS = tuple(controller_names())  #: the catalogue's (mpc_throttle.control.catalog)
_PACKAGES = ("deploy_pi", "mpc_throttle", "identification")
_HOST_RE = re.compile(r"^[A-Za-z0-9_.:\[\]-]+$")
_USER_RE = re.compile(r"^[a-z_][a-z0-9_.-]*$", re.IGNORECASE)

_UNPACK = (
    "import io,os,sys,tarfile\n"
    "d=sys.argv[1]; os.makedirs(d, exist_ok=True)\n"
    "t=tarfile.open(fileobj=io.BytesIO(sys.stdin.buffer.read()), mode='r:gz')\n"
    "t.extractall(d, filter='data') if hasattr(tarfile, 'data_filter') else t.extractall(d)\n"
    "print('unpacked', len(t.getnames()), 'files')\n"
)


class DeployError(RuntimeError):
    """A build or deployment step failed (the message has the step and its output)."""


@dataclass(frozen=True)
class SSHTarget:
    """Where to deploy.

    Attributes:
        host: host name or address (no options: may not start with '-').
        user: login name, or None for ssh's default.
        port: ssh port.
        identity: private key file, or None for the agent / ssh defaults.
        known_hosts: known_hosts file to check the host key against (None: ssh's default).
        directory: target directory (relative to the login's home, or absolute).
        python: the target's Python 3 (its site packages seed the venv).
        ssh: the ssh program.
    """

    host: str
    user: str | None = None
    port: int = 22
    identity: str | None = None
    known_hosts: str | None = None
    directory: str = "mpc-throttle"
    python: str = "python3"
    ssh: str = "ssh"

    def __post_init__(self) -> None:
        if not self.host or self.host.startswith("-") or not _HOST_RE.match(self.host):
            raise DeployError(f"host must be a plain host name or address, got {self.host!r}")
        if self.user is not None and not _USER_RE.match(self.user):
            raise DeployError(f"user must be a plain login name, got {self.user!r}")
        if not 1 <= int(self.port) <= 65535:
            raise DeployError(f"port must be 1…65535, got {self.port!r}")
        if not self.python or self.python.startswith("-") or any(c.isspace() for c in self.python):
            raise DeployError(f"python must be a program name or path, got {self.python!r}")
        if not self.directory or "\n" in self.directory or "\x00" in self.directory or self.directory.startswith("-"):
            raise DeployError(f"directory must be a plain path, got {self.directory!r}")

    def argv(self, remote: list[str]) -> list[str]:
        """The ssh command line running ``remote`` (quoted for the far shell by shlex.join)."""
        a = [self.ssh, "-p", str(self.port), "-o", "BatchMode=yes", "-o", "StrictHostKeyChecking=yes",
             "-o", "ConnectTimeout=10"]
        if self.known_hosts is not None:
            a += ["-o", f"UserKnownHostsFile={self.known_hosts}"]
        if self.identity is not None:
            a += ["-i", self.identity, "-o", "IdentitiesOnly=yes"]
        dest = self.host if self.user is None else f"{self.user}@{self.host}"
        return a + ["--", dest, shlex.join(remote)]


def _copy_package(name: str, dest: Path) -> int:
    import importlib

    src = Path(importlib.import_module(name).__file__).parent
    n = 0
    for path in src.rglob("*"):
        rel = path.relative_to(src)
        if "__pycache__" in rel.parts or path.suffix in (".pyc", ".so", ".o") or path.is_dir():
            continue
        out = dest / name / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, out)
        n += 1
    return n


def _generate_c(controller: str, params: ThrottleParams, csrc: Path) -> list[str]:
    if controller == "mpc":
        from mpc_throttle.codegen.osqp_c import generate_osqp
        from mpc_throttle.control.mpc import MPCSettings, build_qp

        generate_osqp(build_qp(params, MPCSettings()), csrc / "osqp")
        return ["csrc/osqp (embedded OSQP, matrices mode)"]
    if controller == "empc":
        from mpc_throttle.codegen.explicit_c import emit_explicit
        from mpc_throttle.control.mpc import ExplicitSettings, build_explicit

        (csrc / "empc").mkdir(parents=True, exist_ok=True)
        emit_explicit(build_explicit(params, ExplicitSettings()), csrc / "empc" / "thr_empc.c")
        return ["csrc/empc (explicit law)"]
    return []


def build_bundle(out_dir: str | os.PathLike[str], params: ThrottleParams, controller: str = "pid",
                 loop_config: dict[str, Any] | None = None) -> Path:
    """Write the bundle directory and ``<out_dir>.tar.gz``; returns the tarball path."""
    if controller not in CONTROLLERS:
        raise DeployError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    out = Path(out_dir)
    if out.exists():
        shutil.rmtree(out)
    (out / "app").mkdir(parents=True)
    for pkg in _PACKAGES:
        _copy_package(pkg, out / "app")
    params.to_json(out / "params.json")
    cfg = {"controller": controller, "params": "params.json", "mode": "onboard", "port": "/dev/serial0",
           "baudrate": 115200, "rt_priority": 50, "cpu": 3, "lock_memory": True, "pwm": "hardware",
           "rate_sps": 860, "log": "run.csv", "health": "health.json"}
    if controller == "mpc":
        cfg["c_library"] = "lib/libthr_mpc.so"  # compiled on the target by remote.py install
    cfg.update(loop_config or {})
    (out / "loop.json").write_text(json.dumps(cfg, indent=1) + "\n", encoding="utf-8")
    generated = _generate_c(controller, params, out / "csrc")
    from mpc_throttle import __version__

    files = {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(out.rglob("*")) if p.is_file()}
    manifest = {"controller": controller, "mode": cfg["mode"], "version": __version__,
                "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                "generated_c": generated, "files": files}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    tar_path = out.with_name(out.name + ".tar.gz")
    with tarfile.open(tar_path, "w:gz") as tar:
        for p in sorted(out.rglob("*")):
            if p.is_file():
                tar.add(p, arcname=str(p.relative_to(out)))
    return tar_path


def _run(argv: list[str], step: str, stdin: bytes | None = None, timeout: float = 300.0) -> str:
    try:
        r = subprocess.run(argv, input=stdin, capture_output=True, timeout=timeout)
    except FileNotFoundError as exc:
        raise DeployError(f"{step}: {argv[0]!r} not found — install the OpenSSH client") from exc
    except subprocess.TimeoutExpired as exc:
        raise DeployError(f"{step}: timed out after {timeout:.0f} s") from exc
    out = r.stdout.decode(errors="replace")
    if r.returncode != 0:
        err = r.stderr.decode(errors="replace").strip()
        hint = ""
        if "Host key verification failed" in err or "host key" in err.lower():
            hint = " — the host key is not in known_hosts (check it, then ssh-keyscan HOST >> ~/.ssh/known_hosts)"
        elif "Permission denied" in err:
            hint = " — key authentication failed (ssh-copy-id the key to the target, or pass --identity)"
        raise DeployError(f"{step} failed (exit {r.returncode}): {err or out.strip()}{hint}")
    return out


def push(bundle_tar: str | os.PathLike[str], target: SSHTarget, use_systemd: bool = True,
         start: bool = False) -> dict[str, Any]:
    """Copy and install a bundle on the target; returns remote.py's JSON report."""
    data = Path(bundle_tar).read_bytes()
    d = target.directory
    _run(target.argv([target.python, "-c", _UNPACK, d]), "unpack on the target", stdin=data)
    flags = ([] if use_systemd else ["--no-systemd"]) + (["--start"] if start else [])
    out = _run(target.argv([target.python, f"{d}/app/deploy_pi/remote.py", "install", d, *flags]),
               "install on the target")
    return json.loads(out)


def remote_status(target: SSHTarget) -> dict[str, Any]:
    d = target.directory
    try:
        out = _run(target.argv([target.python, f"{d}/app/deploy_pi/remote.py", "status", d]), "status", timeout=60)
    except DeployError as exc:
        return {"ok": False, "error": str(exc)}
    return json.loads(out)
