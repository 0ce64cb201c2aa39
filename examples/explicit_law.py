"""Build the explicit MPC law (piecewise-affine over critical regions) and emit it as C.

    python examples/explicit_law.py [out_dir]

Solves the MPC's multi-parametric QP off-line for a throttle, evaluates the law at a state, checks
it against the online MPC (OSQP) on the same state and writes the plain C the Pi compiles.
"""

import math
import sys
import tempfile
from pathlib import Path

from mpc_throttle.codegen.explicit_c import emit_explicit
from mpc_throttle.control.mpc import MPC, ExplicitMPC, ExplicitSettings, build_explicit
from mpc_throttle.model.presets import preset


def main(out_dir: str | None = None) -> tuple[float, float]:
    p = preset("new")
    law = build_explicit(p, ExplicitSettings())
    print(f"explicit law: {law.A.shape[0]} critical regions")
    y, r = math.radians(20.0), math.radians(35.0)
    e = ExplicitMPC()
    u_explicit = float(e.step(e.init(p, y, y), r, y)[1])
    m = MPC()
    u_online = float(m.step(m.init(p, y, y), r, y)[1])
    print(f"first duty towards 35° from 20°: explicit {u_explicit:.4f} %, online OSQP {u_online:.4f} %")
    out = Path(out_dir or tempfile.mkdtemp(prefix="empc_example_"))
    out.mkdir(parents=True, exist_ok=True)
    emit_explicit(law, out / "thr_empc.c")
    print(f"wrote {out / 'thr_empc.c'}")
    return u_explicit, u_online


if __name__ == "__main__":
    main(*sys.argv[1:2])
