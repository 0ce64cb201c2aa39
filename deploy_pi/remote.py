"""Runs on the target (standard library only at import): install a pushed bundle, report status.

    python3 remote.py install DIR [--no-systemd] [--start]
    python3 remote.py status DIR
    python3 remote.py compile DIR        (run by install with the venv's python)

``install`` creates ``DIR/venv`` (``--system-site-packages``: NumPy/SciPy/OSQP come from the
target's Python, on Raspberry Pi OS from apt or piwheels), puts ``DIR/app`` on its path with a
``.pth`` file, compiles the bundle's C (generated OSQP or explicit MPC) with gcc into
``DIR/lib``, and, when the machine runs systemd, installs ``throttle-loop.service`` with the
real-time settings and starts it; without systemd it says how to start the loop (``--start``
starts it detached, with a pid file).  Each prints one JSON object on stdout.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

UNIT_NAME = "throttle-loop.service"

UNIT_DIR = "/etc/systemd/system"

UNIT = """[Unit]
Description=mpc-throttle 500 Hz throttle loop ({controller})
After=network.target

[Service]
Type=simple
# a system unit (it starts at boot) running as the deploying user, not as root
User={user}
SupplementaryGroups=gpio i2c dialout
WorkingDirectory={workdir}
ExecStart={exec_start}
Restart=on-failure
RestartSec=2
# real time: SCHED_FIFO 50 on the isolated core (isolcpus=3 nohz_full=3 in cmdline.txt), locked memory;
# the two capabilities let the loop set its own priority and mlockall, nothing else
CPUSchedulingPolicy=fifo
CPUSchedulingPriority=50
CPUAffinity=3
LimitRTPRIO=99
LimitMEMLOCK=infinity
Nice=-10
AmbientCapabilities=CAP_SYS_NICE CAP_IPC_LOCK
CapabilityBoundingSet=CAP_SYS_NICE CAP_IPC_LOCK
NoNewPrivileges=yes
ProtectSystem=strict
ReadWritePaths={rw_path}
PrivateTmp=yes

[Install]
WantedBy=multi-user.target
"""


class UnitError(ValueError):
    """A value that cannot be written into a unit file."""


def _unit_escape(value: str, exec_line: bool = False) -> str:
    """One word of a unit file setting, quoted for systemd: \\ and \" escaped, % as %% (no
    specifier expansion) and, on an Exec line, $ as $$ (no environment expansion), in double quotes."""
    if any(ord(c) < 32 or ord(c) == 127 for c in value):
        raise UnitError(f"{value!r} holds a control character; it cannot go into a systemd unit")
    text = value.replace("\\", "\\\\").replace('"', '\\"').replace("%", "%%")
    return '"' + (text.replace("$", "$$") if exec_line else text) + '"'


def _unit_path(value: str) -> str:
    """A path setting (WorkingDirectory=): absolute, % as %%, no control characters or quotes."""
    if not os.path.isabs(value) or any(ord(c) < 32 or c in '"\\' for c in value):
        raise UnitError(f"{value!r}: a unit's directory must be an absolute path without quotes, "
                        "backslashes or control characters")
    return value.replace("%", "%%")


def unit_text(d: str, python: str, user: str, controller: str) -> str:
    """The system unit for the loop in directory ``d`` run by ``python`` as ``user``."""
    import re

    if not re.fullmatch(r"[a-z_][a-z0-9_.-]*", user, re.IGNORECASE):
        raise UnitError(f"user {user!r} is not a plain login name")
    argv = [python, "-m", "deploy_pi.cli", "run", "--config", os.path.join(d, "loop.json")]
    return UNIT.format(controller=re.sub(r"[^A-Za-z0-9_. -]", "", controller), user=user,
                       workdir=_unit_path(d), exec_start=" ".join(_unit_escape(a, exec_line=True) for a in argv),
                       rw_path=_unit_escape(d))


def _out(obj: dict) -> int:
    print(json.dumps(obj, indent=1))
    return 0 if obj.get("ok", True) else 1


def _has_systemd() -> bool:
    return os.path.isdir("/run/systemd/system") and shutil.which("systemctl") is not None


def _venv_python(d: str) -> str:
    return os.path.join(d, "venv", "bin", "python")


def install(d: str, use_systemd: bool, start: bool) -> int:
    d = os.path.abspath(d)
    steps: list[str] = []
    venv = os.path.join(d, "venv")
    if not os.path.exists(_venv_python(d)):
        r = subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", venv],
                           capture_output=True, text=True)
        if r.returncode != 0:
            return _out({"ok": False, "step": "venv", "error": r.stderr.strip() or r.stdout.strip(),
                         "fix": "install the venv module (apt install python3-venv)"})
        steps.append("venv created")
    vpy = _venv_python(d)
    purelib = subprocess.run([vpy, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    # An executable .pth line puts the bundle first on sys.path, ahead of any other install.
    with open(os.path.join(purelib, "mpc_throttle_app.pth"), "w", encoding="utf-8") as fh:
        fh.write(f"import sys; sys.path.insert(0, {os.path.join(d, 'app')!r})\n")
    steps.append("app on the venv path")
    r = subprocess.run([vpy, os.path.join(d, "app", "deploy_pi", "remote.py"), "compile", d],
                       capture_output=True, text=True)
    if r.returncode != 0:
        return _out({"ok": False, "step": "compile", "error": (r.stderr or r.stdout).strip()[-2000:],
                     "fix": "install gcc on the target (apt install build-essential)"})
    steps.append(r.stdout.strip() or "no C to compile")
    chk = subprocess.run([vpy, "-c", "import deploy_pi.loop, mpc_throttle.model.plant_py; print('import ok')"],
                         capture_output=True, text=True)
    if chk.returncode != 0:
        return _out({"ok": False, "step": "import", "error": chk.stderr.strip()[-2000:],
                     "fix": "the target's Python lacks a dependency (numpy, scipy, osqp): pip install it in "
                            f"{venv} or apt install python3-numpy python3-scipy"})
    steps.append("imports ok")
    with open(os.path.join(d, "manifest.json"), encoding="utf-8") as fh:
        manifest = json.load(fh)
    systemd = use_systemd and _has_systemd()
    if systemd:
        failed = install_unit(d, vpy, str(manifest.get("controller", "?")), steps)
        if failed is not None:
            return _out(failed)
    else:
        steps.append("no systemd here: start the loop with " + f"{vpy} -m deploy_pi.cli run --config {d}/loop.json")
        if start:
            logf = open(os.path.join(d, "loop.out"), "ab")
            p = subprocess.Popen([vpy, "-m", "deploy_pi.cli", "run", "--config", os.path.join(d, "loop.json")],
                                 cwd=d, stdout=logf, stderr=subprocess.STDOUT, start_new_session=True)
            with open(os.path.join(d, "loop.pid"), "w", encoding="utf-8") as fh:
                fh.write(f"{p.pid}\n")
            steps.append(f"started, pid {p.pid}")
    return _out({"ok": True, "dir": d, "systemd": systemd, "steps": steps})


def install_unit(d: str, vpy: str, controller: str, steps: list[str]) -> dict | None:
    """Write the system unit into ``d``, install it into /etc/systemd/system and start it.

    Root is needed for that: as another user every root step runs through ``sudo -n`` (never a
    password prompt); where sudo wants a password the report (``ok`` false) says, in ``fix``, the
    one command line to run by hand on the Pi.  Returns None on success."""
    import pwd

    user = pwd.getpwuid(os.geteuid()).pw_name
    try:
        text = unit_text(d, vpy, user, controller)
    except UnitError as exc:
        return {"ok": False, "step": "systemd unit", "error": str(exc), "fix": "deploy to a plainer --dir"}
    local = os.path.join(d, UNIT_NAME)
    tmp = local + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, local)
    root = [] if os.geteuid() == 0 else ["sudo", "-n"]
    by_hand = (f"sudo install -m 0644 {local} {UNIT_DIR}/{UNIT_NAME} && sudo systemctl daemon-reload && "
               f"sudo systemctl enable --now {UNIT_NAME}")
    for cmd in (["install", "-m", "0644", local, os.path.join(UNIT_DIR, UNIT_NAME)],
                ["systemctl", "daemon-reload"], ["systemctl", "enable", "--now", UNIT_NAME],
                ["systemctl", "restart", UNIT_NAME]):
        try:
            r = subprocess.run([*root, *cmd], capture_output=True, text=True)
        except FileNotFoundError as exc:
            return {"ok": False, "step": " ".join(cmd), "error": f"{exc.filename} not found", "fix": by_hand}
        if r.returncode != 0:
            err = (r.stderr or r.stdout).strip().splitlines()
            msg = err[-1] if err else f"exit {r.returncode}"
            if root and ("password" in msg or "a terminal is required" in msg):
                msg = "installing the system unit needs root, and sudo asks for a password"
            return {"ok": False, "step": " ".join(cmd), "error": msg, "fix": by_hand}
    steps.append(f"systemd unit {UNIT_NAME} installed in {UNIT_DIR} (User={user}) and started")
    return None


def compile_c(d: str) -> int:
    """Build the bundle's C with mpc_throttle.codegen (needs the venv's python and gcc)."""
    csrc = os.path.join(d, "csrc")
    lib = os.path.join(d, "lib")
    os.makedirs(lib, exist_ok=True)
    built = []
    if os.path.isdir(os.path.join(csrc, "osqp")):
        from mpc_throttle.codegen.osqp_c import build_osqp

        built.append(build_osqp(os.path.join(csrc, "osqp"), output=os.path.join(lib, "libthr_mpc.so")))
    if os.path.isdir(os.path.join(csrc, "empc")):
        from mpc_throttle.codegen.build import compile_shared

        empc = os.path.join(csrc, "empc")
        src = [os.path.join(empc, n) for n in sorted(os.listdir(empc)) if n.endswith(".c")]
        built.append(compile_shared(src, os.path.join(lib, "libthr_empc.so")))
    from deploy_pi.runtime_c.launch import compile_bundle

    built += compile_bundle(d)  # the C runtime (csrc/rt → lib/rt)
    print("compiled " + ", ".join(os.path.basename(b) for b in built) if built else "no C to compile")
    return 0


def status(d: str) -> int:
    d = os.path.abspath(d)
    out: dict = {"ok": True, "dir": d, "installed": os.path.exists(_venv_python(d))}
    try:
        with open(os.path.join(d, "manifest.json"), encoding="utf-8") as fh:
            m = json.load(fh)
        out["bundle"] = {k: m.get(k) for k in ("controller", "created_utc", "version", "mode")}
    except OSError:
        out["ok"] = False
        out["error"] = f"no bundle in {d}: run deploy-pi push first"
        return _out(out)
    if _has_systemd():
        r = subprocess.run(["systemctl", "is-active", UNIT_NAME], capture_output=True, text=True)
        out["service"] = r.stdout.strip() or r.stderr.strip()
    pidf = os.path.join(d, "loop.pid")
    if os.path.exists(pidf):
        out["process"] = _process_state(pidf)
    hp = os.path.join(d, "health.json")
    if os.path.exists(hp):
        try:
            with open(hp, encoding="utf-8") as fh:
                out["health"] = json.load(fh)
        except (OSError, ValueError) as exc:
            out["health"] = None
            out["health_error"] = f"{hp} is not readable JSON ({type(exc).__name__})"
        out["health_age_s"] = round(time.time() - os.path.getmtime(hp), 1)
    else:
        out["health"] = None
    return _out(out)


def _process_state(pidf: str) -> str:
    """What the pid file says: running, gone, or not a pid file (empty or garbage is not pid 0)."""
    try:
        with open(pidf, encoding="utf-8", errors="replace") as fh:
            text = fh.read(64).strip()
    except OSError as exc:
        return f"unknown ({pidf} unreadable: {exc.strerror})"
    if not (text.isascii() and text.isdigit() and 1 < int(text) < 1 << 22):
        return f"unknown ({pidf} does not hold a process id: {text[:20]!r})"
    pid = int(text)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return f"not running (pid {pid} gone)"
    except PermissionError:
        return f"running (pid {pid}, another user's)"
    return f"running (pid {pid})"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 2 or argv[0] not in ("install", "status", "compile"):
        print("usage: remote.py install|status|compile DIR [--no-systemd] [--start]", file=sys.stderr)
        return 2
    cmd, d, flags = argv[0], argv[1], set(argv[2:])
    if cmd == "install":
        return install(d, use_systemd="--no-systemd" not in flags, start="--start" in flags)
    if cmd == "compile":
        return compile_c(d)
    return status(d)


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    sys.exit(main())
