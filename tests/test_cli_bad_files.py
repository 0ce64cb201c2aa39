"""Every CLI, for each file argument it takes, on every bad file kind: exit 2 with one line that
names the file — never a traceback, never the whole bad content.  A byte-order mark is accepted.

The table is (CLI, argument, file type); each file type has its bad kinds.
"""

import json

import pytest

from benchmarks.cli import main as bench_main
from deploy_pi.cli import main as pi_main
from identification.cli import main as ident_main
from mpc_throttle.cli import main as model_main
from mpc_throttle.model.presets import preset

GOOD_PARAMS = preset("new").as_dict()


def _params_text(**change):
    d = dict(GOOD_PARAMS)
    d.update(change)
    return json.dumps(d)


# file type → bad kind → content (bytes), or "DIR" for a directory of that name, or None: missing
BAD = {
    "params": {
        "missing": None, "directory": "DIR", "empty": b"", "non_utf8": b'{"J": 0.0021\xff}',
        "not_json": b"{J = 0.0021", "not_an_object": b"[1, 2]",
        "duplicate_key": _params_text().replace('"J": 0.0021', '"J": 0.0021, "J": 0.003').encode(),
        "int_400_digits": _params_text().replace('"J": 0.0021', '"J": ' + "9" * 400).encode(),
        "int_5000_digits": _params_text().replace('"J": 0.0021', '"J": ' + "9" * 5000).encode(),
        "list_value": _params_text(J=[0.002, 0.0021]).encode(), "empty_list": _params_text(J=[]).encode(),
        "huge_unknown_key": _params_text(**{"x" * 200_000: 1.0}).encode(),
        "nan": _params_text().replace('"J": 0.0021', '"J": NaN').encode(),
        "implausible": _params_text(J=-1.0).encode(),
    },
    "loop": {
        "missing": None, "directory": "DIR", "non_utf8": b'{"controller": "pid\xff"}', "not_json": b"{",
        "misspelt_key": b'{"controler": "pid"}', "duplicate_key": b'{"cpu": 1, "cpu": 2}',
        "wrong_type": b'{"rt_priority": "high"}', "huge_unknown_key": json.dumps({"k" * 200_000: 1}).encode(),
    },
    "log": {
        "missing": None, "directory": "DIR", "empty": b"", "non_utf8": b"time_s,u_pct,theta_deg\n0,1,\xff\n",
        "no_columns": b"a,b\n1,2\n3,4\n5,6\n", "not_numbers": b"time_s,u_pct,theta_deg\n0,x,1\n1,2,3\n2,3,4\n",
    },
    "cycle": {
        "missing": None, "directory": "DIR", "non_utf8": b"time_s,speed_kmh\n0,0\n1,\xff\n",
        "speed_1000": b"time_s,speed_kmh\n0,0\n1,1000\n2,0\n", "gear_99": b"time_s,speed_kmh,gear\n0,0,0\n1,10,99\n",
        "negative_time_order": b"time_s,speed_kmh\n0,0\n0,5\n",
    },
    "reference": {
        "missing": None, "directory": "DIR", "non_utf8": b"time_s,alpha_ref_deg\n0,\xff\n",
        "not_numbers": b"time_s,alpha_ref_deg\n0,x\n1,2\n", "one_column": b"time_s\n0\n1\n",
    },
    "bundle": {"missing": None, "directory": "DIR", "not_a_tarball": b"hello", "empty": b""},
    "ssh_file": {"missing": None, "directory": "DIR"},
}

SUFFIX = {"params": ".json", "loop": ".json", "log": ".csv", "cycle": ".csv", "reference": ".csv",
          "bundle": ".tar.gz", "ssh_file": ""}

# (CLI, argv with {} for the file, file type)
TABLE = [
    (model_main, "mpc-throttle params --throttle {}", "params"),
    (model_main, "mpc-throttle static-map --throttle {}", "params"),
    (model_main, "mpc-throttle demo --throttle {}", "params"),
    (ident_main, "throttle-ident fit {}", "log"),
    (ident_main, "throttle-ident fit LOG --prior {}", "params"),
    (ident_main, "throttle-ident experiment sweep --simulate {} --out OUT.csv", "params"),
    (bench_main, "throttle-bench run --cycle {} --controllers pid --seconds 2", "cycle"),
    (bench_main, "throttle-bench run --throttle {} --controllers pid --seconds 2", "params"),
    (bench_main, "throttle-bench run --calibration {} --controllers pid --seconds 2", "params"),
    (bench_main, "throttle-bench sensitivity --calibration {}", "params"),
    (bench_main, "throttle-bench sensitivity --cycle {}", "cycle"),
    (bench_main, "throttle-bench plot-cycle {}", "cycle"),
    (bench_main, "throttle-bench reference --cycle {} --out OUT.csv", "cycle"),
    (pi_main, "deploy-pi run --sim --duration 0.1 --params {}", "params"),
    (pi_main, "deploy-pi run --sim --duration 0.1 --config {}", "loop"),
    (pi_main, "deploy-pi run --calibration {}", "params"),
    (pi_main, "deploy-pi hil --port /dev/null --reference-csv {}", "reference"),
    (pi_main, "deploy-pi hil --port /dev/null --reference-csv REF --params {}", "params"),
    (pi_main, "deploy-pi calibrate --sim --params {}", "params"),
    (pi_main, "deploy-pi calibrate --sim --sim-preset {}", "params"),
    (pi_main, "deploy-pi build --params {} --out OUTDIR", "params"),
    (pi_main, "deploy-pi push pi@localhost --bundle {}", "bundle"),
    (pi_main, "deploy-pi push pi@localhost --bundle BUNDLE --identity {}", "ssh_file"),
    (pi_main, "deploy-pi status pi@localhost --known-hosts {}", "ssh_file"),
]

CASES = [(fn, cmd, ftype, kind) for fn, cmd, ftype in TABLE for kind in BAD[ftype]]


_BUNDLE_CACHE = {}


def _bundle(path):
    """A real bundle tarball at ``path`` (built once per session)."""
    import shutil

    from deploy_pi.deploy import build_bundle

    if "tar" not in _BUNDLE_CACHE:
        import tempfile

        d = tempfile.mkdtemp(prefix="bundle_")
        _BUNDLE_CACHE["tar"] = build_bundle(f"{d}/b", preset("new"), "pid")
    shutil.copy(_BUNDLE_CACHE["tar"], path)


def _good_log(path):
    import numpy as np

    t = np.arange(600) * 0.002
    rows = "\n".join(f"{a:.3f},{10 * np.sin(a):.4f},{10 + np.sin(a):.4f}" for a in t)
    path.write_text("time_s,u_pct,theta_deg\n" + rows + "\n")


@pytest.mark.parametrize("fn,cmd,ftype,kind", CASES,
                         ids=[f"{c.split()[0]}:{c.split()[1]}:{c.split('{}')[0].split()[-1]}:{k}"
                              for _, c, _, k in CASES])
def test_a_bad_file_exits_2_with_one_line_naming_it(fn, cmd, ftype, kind, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    bad = tmp_path / f"bad_{kind}{SUFFIX[ftype]}"
    content = BAD[ftype][kind]
    if content == "DIR":
        bad.mkdir()
    elif content is not None:
        bad.write_bytes(content)
    _good_log(tmp_path / "LOG")
    (tmp_path / "REF").write_text("time_s,alpha_ref_deg\n0,10\n1,20\n")
    if "BUNDLE" in cmd:
        _bundle(tmp_path / "BUNDLE")
    argv = [a.replace("{}", str(bad)) for a in cmd.split()[1:]]
    rc = fn(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert len(err) == 1, err
    assert str(bad.name) in err[0], err[0]
    assert len(err[0]) < 600, len(err[0])


@pytest.mark.parametrize("ftype", ["params", "loop", "log", "cycle"])
def test_a_byte_order_mark_is_accepted(ftype, tmp_path):
    from benchmarks.vehicle.cycles import load_csv
    from deploy_pi.runtime import LoopConfig
    from identification.logs import read_log
    from mpc_throttle.model.params import ThrottleParams

    f = tmp_path / f"x{SUFFIX[ftype]}"
    if ftype == "params":
        f.write_bytes(b"\xef\xbb\xbf" + _params_text().encode())
        assert ThrottleParams.from_json(f) == preset("new")
    elif ftype == "loop":
        f.write_bytes(b"\xef\xbb\xbf" + b'{"controller": "mpc"}')
        assert LoopConfig.from_json(f).controller == "mpc"
    elif ftype == "log":
        _good_log(f)
        f.write_bytes(b"\xef\xbb\xbf" + f.read_bytes())
        assert len(read_log(f)) == 600
    else:
        f.write_bytes(b"\xef\xbb\xbftime_s,speed_kmh,gear\n0,0,0\n1,10,1\n")
        assert load_csv(f).max_speed_kmh == pytest.approx(10.0)


def test_a_bom_params_file_works_through_the_cli(tmp_path, capsys):
    f = tmp_path / "unit.json"
    f.write_bytes(b"\xef\xbb\xbf" + _params_text().encode())
    assert model_main(["params", "--throttle", str(f)]) == 0


def test_messages_show_numbers_not_numpy_reprs():
    import numpy as np

    from mpc_throttle.model.params import ParameterError, ThrottleParams

    d = {k: np.float64(v) for k, v in GOOD_PARAMS.items()}
    d["theta_min"] = np.float64(1.998)
    with pytest.raises(ParameterError) as e:
        ThrottleParams(**d)
    assert "1.998" in str(e.value) and "np.float64" not in str(e.value)
