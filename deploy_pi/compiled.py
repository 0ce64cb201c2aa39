"""Controllers whose heavy part runs in the C generated at ``deploy-pi build`` and compiled on the Pi.

:class:`GeneratedMPC` is the online MPC (:class:`mpc_throttle.control.mpc.online.MPC`) with its QP solved
by the embedded OSQP C (``lib/libthr_mpc.so``, loaded with ctypes through
:func:`mpc_throttle.codegen.loop.with_generated_osqp`); observer, compensation and saturation stay
the law's own.  On a Pi 3 B+ the Python OSQP call alone would use most of the 2 ms period
(benchmarks/bench_loop.py), the generated solver a fraction of it.
"""

from __future__ import annotations

import os
from typing import Any

from mpc_throttle.model.params import ThrottleParams

__all__ = ["GeneratedMPC", "GeneratedLibraryError", "build_generated_mpc"]

_HOW = ("expected a bundle's lib/libthr_mpc.so (deploy-pi build --controller mpc, compiled on the target by "
        "deploy-pi push); rebuild it, or drop --c-library (loop.json: c_library) for OSQP in Python")


class GeneratedLibraryError(ValueError):
    """The generated MPC library is missing or is not one (the message says what came and how to fix it)."""


class GeneratedMPC:
    """The online MPC law on the generated OSQP library (path to ``libthr_mpc.so``)."""

    def __init__(self, library: str | os.PathLike[str], prefix: str = "thr_", law: Any = None):
        from mpc_throttle.codegen.build import CodegenError
        from mpc_throttle.codegen.osqp_c import OSQPC
        from mpc_throttle.control.mpc import MPC

        path = os.fspath(library)
        if not os.path.isfile(path):
            what = "a directory" if os.path.isdir(path) else "no such file"
            raise GeneratedLibraryError(f"c_library {path!r}: {what}; {_HOW}")
        try:
            self.c = OSQPC(path, prefix)
        except (CodegenError, OSError, AttributeError) as exc:
            cause = " ".join(str(exc).split()).rsplit(": ", 1)[-1][:80]  # the loader's reason, not the path again
            raise GeneratedLibraryError(f"c_library {path!r} cannot be loaded as the generated MPC ({cause}); "
                                        f"{_HOW}") from None
        self.law = MPC(with_target=False) if law is None else law  # the QP the generated library solves
        self.name = f"{self.law.name} (generated OSQP C)"

    def init(self, params: ThrottleParams, y0: float, r0: float) -> Any:
        from mpc_throttle.codegen.loop import with_generated_osqp

        return with_generated_osqp(self.law.init(params, y0, r0), self.c)

    def step(self, state: Any, r: float, y: float, target: float | None = None, **kw: Any) -> tuple[Any, float]:
        """The law's step (``target``: the α_ref the setpoint limit heads to; further keywords go to
        the law's step as they are)."""
        return self.law.step(state, r, y, target=target, **kw)

    def set_params(self, state: Any, params: ThrottleParams) -> Any:
        return self.law.set_params(state, params)


def build_generated_mpc(params: ThrottleParams, folder: str | os.PathLike[str]) -> str:
    """Generate and gcc the MPC's OSQP C into ``folder`` (what build + push do); the library path."""
    from mpc_throttle.codegen.osqp_c import build_osqp, generate_osqp
    from mpc_throttle.control.mpc import MPCSettings, build_qp

    return build_osqp(generate_osqp(build_qp(params, MPCSettings()), folder))
