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

import contextlib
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

__all__ = ["SSHTarget", "DeployError", "build_bundle", "push", "remote_status", "CONTROLLERS",
           "check_bundle_tarball", "BUNDLE_MARKER"]

CONTROLLERS = tuple(controller_names())  #: the catalogue's (mpc_throttle.control.catalog)
_PACKAGES = ("deploy_pi", "mpc_throttle", "identification")
_HOST_RE = re.compile(r"[A-Za-z0-9_.:\[\]-]+")  # used with fullmatch ($ would accept a trailing newline)
_USER_RE = re.compile(r"[a-z_][a-z0-9_.-]*", re.IGNORECASE)

_UNPACK = (
    "import io,os,sys,tarfile\n"
    "hasattr(tarfile, 'data_filter') or sys.exit('deploy-pi: this Python (%d.%d) has no tarfile extraction filter; '"
    "'use Python >= 3.12, or a 3.8-3.11 with the 2023 security update, as --remote-python' % sys.version_info[:2])\n"
    "d=sys.argv[1]; os.makedirs(d, exist_ok=True)\n"
    "t=tarfile.open(fileobj=io.BytesIO(sys.stdin.buffer.read()), mode='r:gz')\n"
    "t.extractall(d, filter='data')\n"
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
        if not self.host or self.host.startswith("-") or not _HOST_RE.fullmatch(self.host):
            raise DeployError(f"host must be a plain host name or address, got {self.host!r}")
        if self.user is not None and not _USER_RE.fullmatch(self.user):
            raise DeployError(f"user must be a plain login name, got {self.user!r}")
        if not 1 <= int(self.port) <= 65535:
            raise DeployError(f"port must be 1…65535, got {self.port!r}")
        if not self.python or self.python.startswith("-") or any(c.isspace() for c in self.python):
            raise DeployError(f"python must be a program name or path, got {self.python!r}")
        for what, f in (("identity", self.identity), ("known_hosts", self.known_hosts)):
            if f is not None and not os.path.isfile(f):
                raise DeployError(f"--{what.replace('_', '-')} {f}: no such file (an ssh "
                                  f"{'private key' if what == 'identity' else 'known_hosts file'})")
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
    from .runtime_c import generate_sources, supports

    made = []
    if supports(controller):  # the C runtime's controller; gcc'ed on the target into lib/rt
        generate_sources(controller, params, csrc / "rt")
        made.append("csrc/rt (the C runtime's controller)")
    return made + _generate_python_loop_c(controller, params, csrc)


def _generate_python_loop_c(controller: str, params: ThrottleParams, csrc: Path) -> list[str]:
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


#: manifest.json's marker of a bundle made by ``deploy-pi build`` (only such a directory is replaced).
BUNDLE_MARKER = "mpc-throttle deploy-pi bundle"


def _is_our_bundle(path: Path) -> bool:
    """True when ``path`` is a directory holding a manifest.json written by ``deploy-pi build``."""
    try:
        m = json.loads((path / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(m, dict) and m.get("made_by") == BUNDLE_MARKER and isinstance(m.get("files"), dict)


def _is_our_tarball(path: Path) -> bool:
    try:
        with tarfile.open(path, "r:gz") as t:
            fh = t.extractfile("manifest.json")
            m = json.loads(fh.read().decode("utf-8")) if fh is not None else None
    except (OSError, KeyError, ValueError, tarfile.TarError, EOFError):
        return False
    return isinstance(m, dict) and m.get("made_by") == BUNDLE_MARKER


def check_bundle_tarball(path: str | os.PathLike[str]) -> Path:
    """``path`` if it is a bundle tarball made by ``deploy-pi build``; :class:`DeployError` otherwise."""
    p = Path(path)
    if not p.is_file():
        raise DeployError(f"--bundle {p}: no such file (deploy-pi build writes <out>.tar.gz)")
    if not _is_our_tarball(p):
        raise DeployError(f"--bundle {p}: not a bundle tarball made by deploy-pi build (no bundle manifest)")
    return p


def _check_bundle_outputs(out: Path, tar_path: Path) -> None:
    """Refuse, before anything is written, outputs that are not ours to replace."""
    if not out.parent.is_dir():
        raise DeployError(f"--out {out}: its directory {out.parent} does not exist (create it first)")
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise DeployError(f"--out {out} exists and is not a directory; choose another --out")
    if out.is_dir() and any(out.iterdir()) and not _is_our_bundle(out):
        raise DeployError(f"--out {out} is a directory that deploy-pi build did not make (no bundle manifest); "
                          "it is left as it is: choose another --out, or empty it yourself")
    if tar_path.is_symlink() or tar_path.is_dir():
        raise DeployError(f"the tarball path {tar_path} is a directory or a link; choose another --out")
    if tar_path.exists() and not _is_our_tarball(tar_path):
        raise DeployError(f"{tar_path} exists and is not a bundle tarball made by deploy-pi build; "
                          "it is left as it is: choose another --out, or move it away")


def _remove_bundle(path: Path) -> list[str]:
    """Delete what a bundle's manifest lists (and the manifest), then its directories if empty.
    Returns what is left (files someone added to the bundle directory: kept)."""
    m = json.loads((path / "manifest.json").read_text(encoding="utf-8"))
    for rel in list(m["files"]) + ["manifest.json"]:
        f = (path / rel)
        if f.resolve().is_relative_to(path.resolve()) and f.is_file() and not f.is_symlink():
            f.unlink()
    for d in sorted((p for p in path.rglob("*") if p.is_dir() and not p.is_symlink()),
                    key=lambda p: len(p.parts), reverse=True):
        if not any(d.iterdir()):
            d.rmdir()
    left = [str(p.relative_to(path)) for p in path.rglob("*")]
    if not left:
        path.rmdir()
    return left


def build_bundle(out_dir: str | os.PathLike[str], params: ThrottleParams, controller: str = "pid",
                 loop_config: dict[str, Any] | None = None) -> Path:
    """Write the bundle directory and ``<out_dir>.tar.gz``; returns the tarball path.

    Only an empty directory or a bundle made by ``deploy-pi build`` (its manifest) may be at
    ``out_dir``, and only such a tarball beside it; anything else is refused before the first
    write.  The new bundle is made in a temporary directory beside ``out_dir`` and renamed into
    place, so a failed build leaves the previous bundle and tarball as they were.
    """
    import tempfile

    if controller not in CONTROLLERS:
        raise DeployError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    out = Path(out_dir)
    tar_path = out.with_name(out.name + ".tar.gz")
    _check_bundle_outputs(out, tar_path)
    from .runtime import LoopConfig, LoopConfigError

    cfg = {"controller": controller, "params": "params.json", "mode": "onboard", "port": "/dev/serial0",
           "baudrate": 115200, "rt_priority": 50, "cpu": 3, "lock_memory": True, "pwm": "hardware",
           "rate_sps": 860, "log": "run.csv", "health": "health.json"}
    if controller == "mpc":
        cfg["c_library"] = "lib/libthr_mpc.so"  # compiled on the target by remote.py install
    cfg.update(loop_config or {})
    try:
        LoopConfig.from_dict(cfg, source="loop.json")  # the service must be able to read what we ship
    except LoopConfigError as exc:
        raise DeployError(str(exc)) from None
    stage = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.build-"))
    fd, tmp_tar = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tar.gz.tmp")
    os.close(fd)
    try:
        new = stage / "bundle"
        (new / "app").mkdir(parents=True)
        for pkg in _PACKAGES:
            _copy_package(pkg, new / "app")
        (new / "params.json").write_text(params.to_json(), encoding="utf-8")
        (new / "loop.json").write_text(json.dumps(cfg, indent=1) + "\n", encoding="utf-8")
        generated = _generate_c(controller, params, new / "csrc")
        from mpc_throttle import __version__

        files = {str(p.relative_to(new)): hashlib.sha256(p.read_bytes()).hexdigest()
                 for p in sorted(new.rglob("*")) if p.is_file()}
        manifest = {"made_by": BUNDLE_MARKER, "controller": controller, "mode": cfg["mode"], "version": __version__,
                    "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                    "generated_c": generated, "files": files}
        (new / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
        with tarfile.open(tmp_tar, "w:gz") as tar:
            for p in sorted(new.rglob("*")):
                if p.is_file():
                    tar.add(p, arcname=str(p.relative_to(new)))
        # into place: the old bundle (ours, checked above) moves aside, the new one takes its name
        old = None
        if out.is_dir():
            old = stage / "previous"
            out.rename(old)
        new.rename(out)
        os.replace(tmp_tar, tar_path)
    except BaseException:
        if not out.exists() and (stage / "previous").is_dir():
            (stage / "previous").rename(out)  # put the previous bundle back
        with contextlib.suppress(OSError):
            os.unlink(tmp_tar)
        _remove_stage(stage)
        raise
    if old is not None:
        left = _remove_bundle(old) if _is_our_bundle(old) else [p.name for p in old.iterdir()]
        if left:  # files someone added inside the old bundle: kept where they are
            keep = out.with_name(f"{out.name}.previous-{os.getpid()}")
            old.rename(keep)
            print(f"deploy-pi build: the previous bundle held files it did not make; they are kept in {keep}")
    _remove_stage(stage)
    return tar_path


def _remove_stage(stage: Path) -> None:
    """Remove the build's own temporary directory (made by mkdtemp above, never a user path)."""
    if stage.exists() and stage.name.startswith(".") and ".build-" in stage.name:
        shutil.rmtree(stage, ignore_errors=True)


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
    argv = target.argv([target.python, f"{d}/app/deploy_pi/remote.py", "install", d, *flags])
    try:
        r = subprocess.run(argv, capture_output=True, timeout=600)
    except subprocess.TimeoutExpired as exc:
        raise DeployError("install on the target: timed out after 600 s") from exc
    try:  # remote.py reports a failed step as JSON too (ok false, error, fix)
        rep = json.loads(r.stdout.decode(errors="replace"))
    except ValueError:
        rep = None
    if not isinstance(rep, dict):
        err = (r.stderr.decode(errors="replace").strip() or r.stdout.decode(errors="replace").strip())[-500:]
        raise DeployError(f"install on the target failed (exit {r.returncode}): {err}")
    return rep


def remote_status(target: SSHTarget) -> dict[str, Any]:
    d = target.directory
    try:
        out = _run(target.argv([target.python, f"{d}/app/deploy_pi/remote.py", "status", d]), "status", timeout=60)
    except DeployError as exc:
        return {"ok": False, "error": str(exc)}
    return json.loads(out)
