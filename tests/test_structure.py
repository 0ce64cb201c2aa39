"""The import structure: layers point one way, the Pi side loads parameters without JAX, the
loop period is one named constant."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mpc_throttle", "identification", "deploy_pi", "benchmarks")


def _sources(*packages):
    for pkg in packages:
        yield from sorted((ROOT / pkg).rglob("*.py"))


def _imported_modules(path: Path) -> list[tuple[str, int]]:
    """Every module an ``import``/``from`` statement names, anywhere in the file (lazy imports
    inside functions included), with its line."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    pkg = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, node.lineno))
    return out


def _loaded_after(code: str) -> list[str]:
    """Modules loaded by a fresh interpreter after running ``code`` (this checkout first on the path)."""
    prog = f"import sys, json\n{code}\nprint(json.dumps(sorted(sys.modules)))"
    env_path = str(ROOT)
    out = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, check=True,
                         env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"}, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_deploy_pi_never_imports_benchmarks():
    """No module under deploy_pi/ imports benchmarks, at the top or lazily inside a function."""
    bad = [f"{p.relative_to(ROOT)}:{line} imports {mod}" for p in _sources("deploy_pi")
           for mod, line in _imported_modules(p) if mod == "benchmarks" or mod.startswith("benchmarks.")]
    assert not bad, bad


@pytest.mark.parametrize("lower", ["mpc_throttle", "identification"])
def test_lower_layers_import_neither_top_package(lower):
    bad = [f"{p.relative_to(ROOT)}:{line} imports {mod}" for p in _sources(lower)
           for mod, line in _imported_modules(p)
           if mod.split(".")[0] in ("benchmarks", "deploy_pi")]
    assert not bad, bad


def test_model_does_not_import_control_or_identification():
    bad = [f"{p.relative_to(ROOT)}:{line} imports {mod}" for p in _sources("mpc_throttle/model")
           for mod, line in _imported_modules(p)
           if mod.startswith(("mpc_throttle.control", "mpc_throttle.codegen", "identification"))]
    assert not bad, bad


def test_no_module_imports_a_private_name_of_another():
    """``from x import _name`` across modules (``_jax``, the package's JAX import, is the one
    shared private module)."""
    bad = []
    for p in _sources(*PACKAGES):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module != "__future__":
                for a in node.names:
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        bad.append(f"{p.relative_to(ROOT)}:{node.lineno} imports {node.module}.{a.name}")
    assert not bad, bad



@pytest.mark.parametrize("module", ["mpc_throttle.model.params", "mpc_throttle.model.presets",
                                    "mpc_throttle.model", "mpc_throttle.control.setpoint",
                                    "mpc_throttle.model.timing"])
def test_parameters_load_without_jax(module):
    loaded = _loaded_after(f"import {module}")
    assert module in loaded
    assert not [m for m in loaded if m == "jax" or m.startswith(("jax.", "jaxlib"))]


def test_parameter_file_loads_without_jax(tmp_path):
    """A Pi running the NumPy laws reads a params JSON and steps the PID without JAX."""
    from mpc_throttle.model.presets import preset

    f = tmp_path / "p.json"
    preset("aged_350k").to_json(f)
    loaded = _loaded_after(
        "from mpc_throttle.model.params import ThrottleParams\n"
        f"p = ThrottleParams.from_json({str(f)!r})\n"
        "from mpc_throttle.control.pid import PID\n"
        "s = PID().init_py(p, 0.2, 0.2)\n"
        "s, u = PID().step_py(s, 0.3, 0.2)\n"
        "assert -100.0 <= u <= 100.0\n")
    assert "mpc_throttle.control.pid" in loaded
    assert not [m for m in loaded if m == "jax" or m.startswith("jax.")]


def test_params_is_a_jax_pytree_once_jax_is_loaded():
    """The pytree registration follows JAX whichever of the two is imported first."""
    for code in ("import jax\nimport mpc_throttle.model.params as m",
                 "import mpc_throttle.model.params as m\nimport mpc_throttle._jax"):
        loaded = _loaded_after(code + "\nfrom mpc_throttle.model.presets import preset\n"
                               "import jax\nassert len(jax.tree.leaves(preset('new'))) == 12")
        assert "jax" in loaded


def test_params_and_presets_do_not_import_each_other():
    """presets owns params: params names nothing of presets (not even lazily)."""
    mods = [m for m, _ in _imported_modules(ROOT / "mpc_throttle/model/params.py")]
    assert not [m for m in mods if m.endswith("presets")], mods


_TIME_NAMES = ("dt", "period", "hz")  # "rate" alone is too wide: a forgetting rate is not a period


def _is_time_name(name: str) -> bool:
    n = name.lower()
    return any(n == t or n.endswith("_" + t) or n.startswith(t + "_") or n == t + "_s" for t in _TIME_NAMES)


def _period_literals(path: Path):
    """Literals 0.002 / 500.0 standing for the loop period: a value or default of a name that says
    dt/period/rate, an argparse default of such an option, a time divided by it, or a count or a
    variable scaled by it (0.002·_DEG, a tempco 0.002·85 K are not the period)."""
    tree = ast.parse(path.read_text())

    def lit(node):
        return isinstance(node, ast.Constant) and type(node.value) in (float, int) and node.value in (0.002, 500.0) \
            and not (node.value == 500 and type(node.value) is int)

    for node in ast.walk(tree):
        pairs = []
        if isinstance(node, ast.Assign):
            pairs += [(t.id, node.value) for t in node.targets if isinstance(t, ast.Name)]
            pairs += [(t.attr, node.value) for t in node.targets if isinstance(t, ast.Attribute)]
        elif isinstance(node, ast.AnnAssign) and node.value is not None:
            pairs.append((getattr(node.target, "id", getattr(node.target, "attr", "")), node.value))
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            pos = a.posonlyargs + a.args
            pairs += [(arg.arg, d) for arg, d in zip(pos[len(pos) - len(a.defaults):], a.defaults)]
            pairs += [(arg.arg, d) for arg, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None]
        elif isinstance(node, ast.Call):
            pairs += [(k.arg, k.value) for k in node.keywords if k.arg]
            opt = [a.value for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, str)]
            if opt and any(_is_time_name(o.lstrip("-").replace("-", "_")) for o in opt):
                pairs += [("dt", k.value) for k in node.keywords if k.arg == "default"]
        elif isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Div, ast.Mult)):
            for mine, other in ((node.right, node.left), (node.left, node.right)):
                if lit(mine) and (isinstance(node.op, ast.Div) and mine is node.right
                                  or isinstance(node.op, ast.Mult) and not isinstance(other, ast.Constant)
                                  and not (isinstance(other, ast.Name) and "DEG" in other.id)):
                    yield mine.lineno, mine.value
        for name, value in pairs:
            if _is_time_name(name) and lit(value):
                yield value.lineno, value.value


def test_the_loop_period_is_one_named_constant(tmp_path):
    """No literal 0.002 s or 500.0 Hz in the packages stands for the loop period except the
    constant's definition (mpc_throttle/model/timing.py)."""
    bad = [f"{p.relative_to(ROOT)}:{line}: {value!r}" for p in _sources(*PACKAGES)
           if p.relative_to(ROOT).as_posix() != "mpc_throttle/model/timing.py"
           for line, value in _period_literals(p)]
    assert not bad, bad
    # the check finds what it is for
    probe = tmp_path / "probe.py"
    probe.write_text("def f(x, dt=0.002):\n    return x / 0.002 + len(x) * 0.002 + 0.002 * _DEG\nrate_hz = 500.0\n")
    assert len(list(_period_literals(probe))) == 4


def test_the_catalogue_builds_every_controller_in_both_forms():
    """Every entry's Pi form steps on plain floats, its JAX form on arrays, to the same u at the
    first step from rest on the reference (both start bumpless); mpc and empc share one JAX loop."""
    import math

    from mpc_throttle.control.catalog import CATALOG, controller, jax_law, loop_names, pi_law
    from mpc_throttle.model.presets import preset

    p = preset("new")
    y, r = math.radians(20.0), math.radians(25.0)
    for name in CATALOG:
        pi = pi_law(name)
        u_pi = (pi.step_py(pi.init_py(p, y, y), r, y)[1] if hasattr(pi, "step_py")
                else pi.step(pi.init(p, y, y), r, y)[1])
        law = jax_law(name, p)
        u_jax = float(law.step(law.init(p, y, y), r, y)[1])
        assert -100.0 <= u_pi <= 100.0 and abs(u_pi - u_jax) < 1e-3 * max(1.0, abs(u_pi)), (name, u_pi, u_jax)
    assert loop_names(["pid", "mpc", "empc", "pid"]) == ["pid", "mpc"]
    assert controller("EMPC").codegen == "explicit" and controller("mpc").codegen == "osqp"
