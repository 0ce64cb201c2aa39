"""Regenerate the MPC's C for a throttle: ``python -m mpc_throttle.codegen --preset new --out gen``.

Writes, under ``--out``:

* ``osqp/``  — embedded OSQP (matrices mode) + ``thr_mpc.c`` wrapper  → ``libthr_mpc.so``
* ``empc/``  — the explicit law ``thr_empc.c``                         → ``libthr_empc.so``
* ``prep/``  — CasADi C of observer + compensation ``thr_prep.c``      → ``libthr_prep.so``
* ``params.json`` — the parameters the code was generated for

``--no-build`` only writes the C (to build it on the Pi: ``gcc -O2 -mcpu=cortex-a53 -shared -fPIC``,
see docs/mpc.md).  ``--params`` takes a ThrottleParams JSON file instead of a preset.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mpc_throttle.codegen", description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--preset", default="new", help="throttle preset (new, aged_350k, hot, cold)")
    src.add_argument("--params", help="ThrottleParams JSON file (SI units)")
    ap.add_argument("--out", default="gen", help="output folder")
    ap.add_argument("--no-build", action="store_true", help="write the C only, do not run gcc")
    ap.add_argument("--cflags", default="-O2", help="gcc flags, e.g. '-O2 -mcpu=cortex-a53' on a Pi 3")
    args = ap.parse_args(argv)

    from ..control.mpc import ExplicitSettings, MPCSettings, build_qp, cached_explicit
    from ..model.params import ParameterError, ThrottleParams
    from ..model.presets import preset
    from .build import CodegenError
    from .casadi_c import build_prep, prep_function
    from .explicit_c import build_explicit_c, emit_explicit
    from .osqp_c import build_osqp, generate_osqp

    try:
        params = ThrottleParams.from_json(args.params) if args.params else preset(args.preset)
    except ParameterError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    settings = MPCSettings()
    cflags = tuple(args.cflags.split())
    os.makedirs(args.out, exist_ok=True)
    params.to_json(os.path.join(args.out, "params.json"))
    try:
        t0 = time.perf_counter()
        osqp_dir = generate_osqp(build_qp(params, settings), os.path.join(args.out, "osqp"), settings=settings)
        es = ExplicitSettings(mpc=settings)
        table = cached_explicit(params, es)
        empc_dir = os.path.join(args.out, "empc")
        os.makedirs(empc_dir, exist_ok=True)
        prep_dir = os.path.join(args.out, "prep")
        if args.no_build:
            emit_explicit(table, os.path.join(empc_dir, "thr_empc.c"))
            import casadi as ca

            os.makedirs(prep_dir, exist_ok=True)
            cg = ca.CodeGenerator("thr_prep.c", {"with_header": True, "casadi_int": "int"})
            cg.add(prep_function(es.mpc))  # the explicit law's period (the table's QP parameter: no hull)
            cg.generate(prep_dir + os.sep)
        else:
            print(build_osqp(osqp_dir, cflags=cflags))
            print(build_explicit_c(table, empc_dir, cflags=cflags))
            print(build_prep(prep_dir, es.mpc, cflags=cflags))
    except CodegenError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"generated for {args.params or args.preset}: {table.n_regions} regions, "
          f"{time.perf_counter() - t0:.1f} s, in {os.path.abspath(args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
