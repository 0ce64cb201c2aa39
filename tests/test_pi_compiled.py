"""The loop's MPC on the generated OSQP C agrees with the Python OSQP law step by step."""

import math
import shutil

import numpy as np
import pytest

from deploy_pi.compiled import GeneratedLibraryError, GeneratedMPC, build_generated_mpc
from mpc_throttle import MPC
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset

#: the Pi's online MPC (the catalogue's deployable form): the QP the C runtime solves, the target as its preview
MPC_PI = MPC(with_target=False)

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")


def test_generated_mpc_matches_the_python_law_in_closed_loop(tmp_path):
    p = preset("new")
    lib = build_generated_mpc(p, tmp_path / "osqp")
    c_law, py_law = GeneratedMPC(lib), MPC_PI
    y0 = float(p.theta_lh)
    sc, sp = c_law.init(p, y0, y0), py_law.init(p, y0, y0)
    th, om = y0, 0.0
    us_c, us_py = [], []
    for k in range(400):
        r = math.radians(20.0 if k < 150 else (70.0 if k < 300 else 5.0))
        sc, uc = c_law.step(sc, r, th)
        sp, up = py_law.step(sp, r, th)
        us_c.append(uc)
        us_py.append(up)
        th, om = step_py(p, th, om, uc)  # the plant driven by the C law
    us_c, us_py = np.array(us_c), np.array(us_py)
    assert np.max(np.abs(us_c - us_py)) < 1e-3  # same QP solution (both polished to the active set)
    assert abs(math.degrees(th) - 5.0) < 1.0
    with pytest.raises(GeneratedLibraryError, match="deploy-pi build"):
        GeneratedMPC(tmp_path / "missing.so")
