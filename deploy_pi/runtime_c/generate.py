"""Code generation of the C runtime's controller: the parameter set the C law reads and its C.

:func:`pack_params` packs a parameter set in the layout of ``ctrl.h`` from the Python law;
:func:`generate_sources` writes the controller's generated C for one parameter set: the PID and the
MPC's observer/compensation/QP parameter traced from the Python laws with CasADi (the same
expressions as the Python law), embedded OSQP from :func:`mpc_throttle.codegen.osqp_c.generate_osqp`,
the explicit table from :func:`mpc_throttle.codegen.explicit_c.emit_explicit`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from mpc_throttle.model.params import FIELD_UNITS, ThrottleParams

__all__ = ["generate_sources", "pack_params"]


# --------------------------------------------------------------------------- parameters
def _catalogue_law(controller: str) -> Any:
    """The law the Python loop deploys for this controller (mpc_throttle.control.catalog)."""
    from mpc_throttle.control.catalog import pi_law

    return pi_law("mpc" if controller == "mpc-daqp" else controller)


def _pid_law(law: Any) -> Any:
    return _catalogue_law("pid") if law is None else law


def _mpc_settings(controller: str, law: Any) -> Any:
    s = getattr(_catalogue_law(controller) if law is None else law, "settings", None)
    return getattr(s, "mpc", s)


def pack_params(controller: str, params: ThrottleParams, law: Any = None) -> np.ndarray:
    """The parameter set the C law reads (layout in ctrl.h) for these throttle parameters."""
    from . import CONTROLLERS, controller_of

    theta = [float(getattr(params, n)) for n in FIELD_UNITS]
    if controller_of(controller) == CONTROLLERS["pid"]:
        from mpc_throttle.control.compensation import PY

        g = _pid_law(law).gains(params, PY)
        return np.array(theta + [float(x) for row in g for x in row])
    from mpc_throttle.codegen.casadi_c import pack_observer
    from mpc_throttle.control.mpc import build_observer, build_qp

    s = _mpc_settings(controller, law)
    obs = build_observer(params, s)
    form = build_qp(params, s)
    parts = [np.array(theta), pack_observer(obs), np.asarray(form.K_lqr, dtype=float).ravel()]
    if controller != "empc":
        px = np.concatenate([form.H[: j + 1, j] for j in range(form.nz)])
        parts += [px, form.G.T.ravel(), np.asarray(form.F).ravel(), form.f, form.W, np.asarray(form.S).ravel()]
    parts.append(np.asarray(form.preview, dtype=float).ravel())  # Π, row-major (the prep's input)
    return np.concatenate(parts).astype(float)


# --------------------------------------------------------------------------- code generation
def _casadi_math() -> Any:
    import casadi as ca

    from mpc_throttle.codegen.casadi_c import prep_function  # noqa: F401  (CasADi is the codegen's)

    class _XM:
        where = staticmethod(lambda c, a, b: ca.if_else(c, a, b))
        abs = staticmethod(ca.fabs)
        sign = staticmethod(ca.sign)
        clip = staticmethod(lambda x, lo, hi: ca.fmin(ca.fmax(x, lo), hi))
        minimum = staticmethod(ca.fmin)
        maximum = staticmethod(ca.fmax)
        logical_and = staticmethod(ca.logic_and)
        logical_or = staticmethod(ca.logic_or)
        logical_not = staticmethod(ca.logic_not)
        sqrt = staticmethod(ca.sqrt)
        exp = staticmethod(ca.exp)
        pi = math.pi

        @staticmethod
        def asarray(x: Any, dtype: Any = None) -> Any:
            return x

    return _XM()


def _symbolic_params(theta: Any) -> ThrottleParams:
    obj = object.__new__(ThrottleParams)  # symbolic leaves: no numeric validation
    for i, name in enumerate(FIELD_UNITS):
        object.__setattr__(obj, name, theta[i])
    return obj


def _pid_functions(law: Any) -> list[Any]:
    """CasADi Functions of PID.init / PID.step (with the target α_ref: the ṙ feed-forward and the
    leads) / the compensation, traced from the Python law."""
    import casadi as ca

    from mpc_throttle.control.compensation import compensation
    from mpc_throttle.control.pid import PIDState

    from . import RuntimeError_

    if getattr(law, "trend", None) is not None:  # its predictor's state is not in the C's 8 numbers
        raise RuntimeError_("the C runtime's PID has no α_ref trend predictor (PID(trend=…)): run that law "
                            "in the Python loop (--runtime python), or build the C from a PID without trend")
    xm = _casadi_math()
    th, g, st = ca.SX.sym("theta", 12), ca.SX.sym("gains", 9), ca.SX.sym("st", 8)
    r, y, target = ca.SX.sym("r"), ca.SX.sym("y"), ca.SX.sym("target")
    p = _symbolic_params(th)
    gains = tuple(tuple(g[3 * i + j] for j in range(3)) for i in range(3))
    state = PIDState(p, gains, *[st[i] for i in range(8)])
    new, u = law.step(state, r, y, xp=xm, target=target)  # target = r: the step's target=None
    pack = lambda s: ca.vertcat(s.kp, s.ki, s.kd, s.integ, s.y_prev, s.yd, s.r_prev, s.u_prev)
    s0 = law.init(p, y, r, xp=xm)
    return [ca.Function("thr_pid_step", [th, g, st, r, y, target], [pack(new), u]),
            ca.Function("thr_pid_init", [th, g, y, r], [pack(s0)]),
            ca.Function("thr_pid_comp", [th, r, y], [compensation(p, r, y, law.comp, xm)])]


def _rebase_function(settings: Any) -> Any:
    """CasADi Function of the MPC's bumpless rebase (mpc.rebase_disturbance), traced from Python:
    thr_rebase(xhat[3], v_prev, r_prev, theta_old[12], theta_new[12]) -> (xhat_new[3], v_prev_new)."""
    import casadi as ca

    from mpc_throttle.control.mpc import rebase_disturbance

    xm = _casadi_math()
    xhat, v_prev, r = ca.SX.sym("xhat", 3), ca.SX.sym("v_prev"), ca.SX.sym("r_prev")
    old, new = ca.SX.sym("theta_old", len(FIELD_UNITS)), ca.SX.sym("theta_new", len(FIELD_UNITS))
    x2, v2 = rebase_disturbance(_symbolic_params(old), _symbolic_params(new), settings,
                                (xhat[0], xhat[1], xhat[2]), v_prev, r, xm)
    return ca.Function("thr_rebase", [xhat, v_prev, r, old, new], [ca.vertcat(*x2), v2],
                       ["xhat", "v_prev", "r_prev", "theta_old", "theta_new"], ["xhat_new", "v_prev_new"])


def _casadi_file(functions: list[Any], name: str, folder: Path) -> None:
    import casadi as ca

    cg = ca.CodeGenerator(f"{name}.c", {"with_header": True, "casadi_int": "int"})
    for f in functions:
        cg.add(f)
    cg.generate(str(folder) + os.sep)


def generate_sources(controller: str, params: ThrottleParams, folder: str | os.PathLike[str], law: Any = None) -> Path:
    """Write the controller's generated C into ``folder`` (created); returns it.

    ``law`` is the Python law whose settings the C must match (default: the package's default
    PID / MPCSettings).  Files: ``thr_gen.h`` (which controller, QP sizes) and
    ``thr_pid.c`` / ``thr_prep.c`` + ``osqp/`` or ``thr_empc.c`` or ``thr_qp`` sizes for DAQP."""
    from . import OSQP_EPS, controller_of

    kind = controller_of(controller)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    defs = [f"#define RT_CTRL_KIND {kind}"]
    if controller == "pid":
        _casadi_file(_pid_functions(_pid_law(law)), "thr_pid", out)
    else:
        from mpc_throttle.codegen.casadi_c import prep_function
        from mpc_throttle.control.mpc import build_qp

        s = _mpc_settings(controller, law)
        _casadi_file([prep_function(s), _rebase_function(s)], "thr_prep", out)
        form = build_qp(params, s)
        defs += [f"#define NZ {form.nz}", f"#define NC {form.m}", f"#define NPAR {form.F.shape[1]}",
                 f"#define NPV {int(np.asarray(form.preview).size)}"]
        if controller == "mpc":
            from mpc_throttle.codegen.osqp_c import generate_osqp

            generate_osqp(form, out / "osqp", settings=dataclasses.replace(
                s, eps_abs=OSQP_EPS, eps_rel=OSQP_EPS))
        elif controller == "empc":
            from mpc_throttle.codegen.explicit_c import emit_explicit
            from mpc_throttle.control.mpc import ExplicitSettings, cached_explicit

            es = getattr(law, "settings", None) or ExplicitSettings(mpc=s)
            emit_explicit(cached_explicit(params, es), out / "thr_empc.c")
    text = "/* Generated by deploy_pi.runtime_c.generate_sources. */\n#ifndef THR_GEN_H\n#define THR_GEN_H\n"
    text += "\n".join(defs) + "\n#endif\n"
    (out / "thr_gen.h").write_text(text, encoding="utf-8")
    (out / "controller.txt").write_text(controller + "\n", encoding="utf-8")
    return out
