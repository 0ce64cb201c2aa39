"""CasADi-generated C of the rest of an MPC period: observer, compensation, QP parameter.

Besides the QP (generated OSQP or the explicit law), one period of the MPC evaluates the
disturbance observer and the static compensation (spring feed-forward of spec eq. 6 at θ̂ and the
eq. 11 friction compensator) and forms p = (e₀, ω₀, w₋₁, c, r, π) (π: the preview forces of the
shaped reference toward the target, :mod:`mpc_throttle.control.mpc.preview`).  Those are the *same* Python
functions the laws use (:func:`~mpc_throttle.control.mpc.observer.observe`,
:func:`~mpc_throttle.control.mpc.qp.qp_parameter`, which take an array namespace): here they are
traced with CasADi symbols and CasADi writes them as plain C, so the Pi can run the whole period
in C with no second hand-written copy of the model to drift from the Python one.

    thr_prep(xhat[3], v_prev, r, y, theta[12], observer[15], target, preview[M·(N+1)])
        -> (xhat_new[3], p[NPAR], u_c)

``theta`` are the :class:`~mpc_throttle.model.params.ThrottleParams` fields in canonical order,
``observer`` is (Φ_a row-major 3×3, Γ_a, L) and ``preview`` the preview map Π of the QP
(row-major; ``form.preview`` or ``table.preview``); all are inputs, so new parameters are pushed
without regenerating.  ``target`` is the α_ref the setpoint limit heads to (r itself: no ramp).
The compensation settings, angle margin and setpoint limit are constants of the C.
"""

from __future__ import annotations

import ctypes
import os

import numpy as np

from ..control.mpc import MPCSettings, ObserverModel, PreviewMap, observe, step_parameter
from ..model.params import FIELD_UNITS, ThrottleParams
from .build import CodegenError, as_double_ptr, compile_shared, load_library

__all__ = ["prep_function", "build_prep", "CasadiPrep", "pack_params", "pack_observer"]


class _CasadiMath:
    """The array-namespace functions the laws use, on CasADi symbols."""

    def __init__(self):
        import casadi as ca

        self.ca = ca

    def where(self, cond, a, b):
        return self.ca.if_else(cond, a, b)

    def abs(self, x):
        return self.ca.fabs(x)

    def sign(self, x):
        return self.ca.sign(x)

    def clip(self, x, lo, hi):
        return self.ca.fmin(self.ca.fmax(x, lo), hi)

    def minimum(self, a, b):
        return self.ca.fmin(a, b)

    def maximum(self, a, b):
        return self.ca.fmax(a, b)


def _symbolic_params(theta):
    obj = object.__new__(ThrottleParams)  # symbolic leaves: no numeric validation
    for i, name in enumerate(FIELD_UNITS):
        object.__setattr__(obj, name, theta[i])
    return obj


def prep_function(settings: MPCSettings | None = None, name: str = "thr_prep"):
    """The CasADi Function of one period's observer + compensation + QP parameter."""
    import casadi as ca

    s = MPCSettings() if settings is None else settings
    xm = _CasadiMath()
    xhat = ca.SX.sym("xhat", 3)
    v_prev, r, y = ca.SX.sym("v_prev"), ca.SX.sym("r"), ca.SX.sym("y")
    theta = ca.SX.sym("theta", len(FIELD_UNITS))
    obs = ca.SX.sym("observer", 15)
    phi = ca.reshape(obs[:9], 3, 3).T  # row-major in, CasADi is column-major
    model = ObserverModel(phi, obs[9:12], obs[12:15])
    p_sym = _symbolic_params(theta)
    target = ca.SX.sym("target")
    m, n1 = len(s.blocks), s.horizon + 1
    pv = ca.SX.sym("preview", m * n1)
    matrix = [[pv[i * n1 + k] for k in range(n1)] for i in range(m)]
    pm = PreviewMap(float(s.preview_rate * s.dt), None, None, matrix)
    x_new = observe(model, (xhat[0], xhat[1], xhat[2]), v_prev, y)
    p, u_c, _ = step_parameter(p_sym, s, pm, x_new, v_prev, r, target, xm)
    return ca.Function(name, [xhat, v_prev, r, y, theta, obs, target, pv],
                       [ca.vertcat(*x_new), ca.vertcat(*p), u_c],
                       ["xhat", "v_prev", "r", "y", "theta", "observer", "target", "preview"],
                       ["xhat_new", "p", "u_c"])


def build_prep(folder: str | os.PathLike[str], settings: MPCSettings | None = None, *,
               name: str = "thr_prep", cflags: tuple[str, ...] = ("-O2",)) -> str:
    """Generate the C with CasADi and gcc it into ``folder``; returns the library path."""
    import casadi as ca

    if not name.isidentifier():
        raise CodegenError(f"name must be a C identifier such as 'thr_prep', got {name!r}")
    folder = os.fspath(folder)
    os.makedirs(folder, exist_ok=True)
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": True, "casadi_int": "int"})
    cg.add(prep_function(settings, name))
    cg.generate(folder + os.sep)
    return compile_shared([os.path.join(folder, f"{name}.c")], os.path.join(folder, f"lib{name}.so"),
                          cflags=cflags)


def pack_params(params: ThrottleParams) -> np.ndarray:
    return np.array([float(getattr(params, n)) for n in FIELD_UNITS])


def pack_observer(obs: ObserverModel) -> np.ndarray:
    return np.concatenate([np.asarray(obs.phi).ravel(), obs.gamma, obs.L]).astype(float)


class CasadiPrep:
    """The generated prep function through ctypes (CasADi's C calling convention)."""

    def __init__(self, library: str | os.PathLike[str], name: str = "thr_prep"):
        lib = load_library(library)
        self._f = getattr(lib, name)
        self._f.restype = ctypes.c_int
        sizes = getattr(lib, f"{name}_sparsity_in")
        sizes.restype = ctypes.POINTER(ctypes.c_int)
        n_pv = int(sizes(7)[0])  # the preview input's length (a dense column: its row count)
        n_p = getattr(lib, f"{name}_sparsity_out")
        n_p.restype = ctypes.POINTER(ctypes.c_int)
        self.n_par = int(n_p(1)[0])
        work = getattr(lib, f"{name}_work")
        sz = [ctypes.c_int() for _ in range(4)]
        work(*[ctypes.byref(v) for v in sz])
        self._iw = (ctypes.c_int * max(sz[2].value, 1))()
        self._w = np.zeros(max(sz[3].value, 1))
        self._in = [np.zeros(3), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(len(FIELD_UNITS)), np.zeros(15),
                    np.zeros(1), np.zeros(max(n_pv, 1))]
        self._out = [np.zeros(3), np.zeros(self.n_par), np.zeros(1)]
        n_arg, n_res = max(sz[0].value, 8), max(sz[1].value, 3)
        self._arg = (ctypes.POINTER(ctypes.c_double) * n_arg)(*[as_double_ptr(a) for a in self._in])
        self._res = (ctypes.POINTER(ctypes.c_double) * n_res)(*[as_double_ptr(a) for a in self._out])
        self._wp = as_double_ptr(self._w)

    def set_model(self, params: ThrottleParams, obs: ObserverModel, preview: np.ndarray | None = None) -> None:
        """Push the parameters, the observer model and the QP's preview map Π (``form.preview`` or
        ``table.preview``; after a parameter change or a new table)."""
        self._in[4][:] = pack_params(params)
        self._in[5][:] = pack_observer(obs)
        if preview is not None:
            pv = np.asarray(preview, dtype=float).ravel()
            if pv.size != self._in[7].size:
                raise CodegenError(f"the preview map has {pv.size} entries, the prep was generated for "
                                   f"{self._in[7].size}; regenerate it for these MPC settings")
            self._in[7][:] = pv

    def __call__(self, xhat, v_prev: float, r: float, y: float, target: float | None = None):
        """(x̂ new, p, u_c) of one period; ``target`` None: r itself (no ramp ahead)."""
        self._in[0][:] = xhat
        self._in[1][0], self._in[2][0], self._in[3][0] = v_prev, r, y
        self._in[6][0] = r if target is None else target
        if self._f(self._arg, self._res, self._iw, self._wp, 0) != 0:
            raise CodegenError("the generated prep function returned an error")
        return tuple(self._out[0]), tuple(self._out[1]), float(self._out[2][0])
