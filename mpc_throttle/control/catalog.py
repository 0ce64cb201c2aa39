"""The controller catalogue: every controller by name, with its builders and what it can do.

The benchmark CLI (``throttle-bench run --controllers``, ``throttle-bench list``), the benchmark
runs and ``deploy-pi`` read this table, so a new controller is one file (its law) plus one entry
here.  Each entry builds two forms of the same law:

* ``jax(p_ctrl, dt)``: the form for the JAX closed loop (``init/step/set_params`` on arrays, for
  ``jit``, ``lax.scan`` and ``vmap``), built for the calibration parameters ``p_ctrl``;
* ``pi(dt)``: the deployable form the Pi loop runs (``init_py/step_py`` on plain floats, or the
  online OSQP / explicit law), no JAX needed.

``loop`` names the JAX closed loop an entry runs: ``mpc`` and ``empc`` are the same QP in the JAX
loop (the explicit solution is exact in every critical region; tests/test_mpc_jax.py: same u as
OSQP to 1e-5), so a benchmark runs that loop once for both; they differ in their deployable form
and its compute time.

Builders import their law lazily: reading the table costs no JAX, SciPy or OSQP import.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.timing import CONTROL_PERIOD_S

__all__ = ["ControllerSpec", "CATALOG", "UnknownControllerError", "controller", "controller_names",
           "parse_controllers", "jax_law", "pi_law", "loop_names", "TuningFileError", "TUNING_FORMAT",
           "TUNABLE", "check_settings", "load_tuning", "explicit_table", "set_table_store"]

#: the ``format`` of a tuning file (written by ``throttle-bench tune``)
TUNING_FORMAT = "mpc-throttle tuning 1"
#: the settings a tuning file may give, per controller (keyword arguments of its law)
_MPC_TUNABLE = ("q_theta", "q_omega", "r_u", "r_du", "sigma_omega", "sigma_d")
TUNABLE: dict[str, tuple[str, ...]] = {"pid": ("gain_scale", "derivative_n", "ref_lead", "rate_lead", "trend"),
                                       "mpc": _MPC_TUNABLE, "empc": _MPC_TUNABLE}


class UnknownControllerError(ValueError):
    """A controller name the catalogue does not have."""


class TuningFileError(ValueError):
    """A tuning file or settings the controller cannot take (the message says what and how to fix it)."""


@dataclass(frozen=True)
class ControllerSpec:
    """One catalogue entry.

    Attributes:
        name: the name users type (``--controllers pid,mpc``).
        description: one line for ``list`` and reports.
        jax: ``(p_ctrl, dt) -> law``, the JAX form built for the calibration ``p_ctrl`` [SI], period dt [s];
            controllers in :data:`TUNABLE` also take ``settings=`` (a tuning file's settings).
        pi: ``(dt) -> law``, the deployable form (plain floats / OSQP / explicit table), period dt [s];
            ``settings=`` as for ``jax``.
        loop: the JAX closed loop it runs (entries with the same ``loop`` share one run).
        adaptive: the law adapts by itself (its own estimator inside the law).
        codegen: the C code the Pi build generates for it (``"osqp"``, ``"explicit"``) or None.
        explicit: the law is a precomputed piecewise-affine table.
        preview: the law's step takes ``target=`` (the α_ref the throttle task's setpoint limit
            heads to, at :data:`~mpc_throttle.control.setpoint.DEFAULT_REF_RATE_DEG_S`): it sees
            the shaped reference ahead, not only its present value.
    """

    name: str
    description: str
    jax: Callable[[ThrottleParams, float], Any]
    pi: Callable[[float], Any]
    loop: str
    adaptive: bool = False
    codegen: str | None = None
    explicit: bool = False
    preview: bool = False


def _pid(dt: float, settings: dict[str, Any] | None) -> Any:
    from .pid import PID, PIDError

    kw = check_settings("pid", settings or {})
    try:
        return PID(dt=dt, **kw)
    except PIDError as exc:
        raise TuningFileError(f"PID settings: {exc}") from None


def _pid_jax(p: ThrottleParams, dt: float, settings: dict[str, Any] | None = None) -> Any:
    return _pid(dt, settings)


def _pid_pi(dt: float, settings: dict[str, Any] | None = None) -> Any:
    return _pid(dt, settings)


def _str_jax(p: ThrottleParams, dt: float) -> Any:
    from .str_ import STR

    return STR(dt=dt)


def _str_pi(dt: float) -> Any:
    from .str_ import STR

    return STR(dt=dt)


def _mrac_jax(p: ThrottleParams, dt: float) -> Any:
    from .mrac import MRAC

    return MRAC(dt=dt)


def _mrac_pi(dt: float) -> Any:
    from .mrac import MRAC

    return MRAC(dt=dt)


def _mpc_settings(dt: float, settings: dict[str, Any] | None, name: str) -> Any:
    from .mpc import MPCError, MPCSettings

    kw = check_settings(name, settings) if settings else {}
    try:
        return MPCSettings(dt=dt, **kw)
    except MPCError as exc:
        raise TuningFileError(f"MPC settings: {exc}") from None


#: where explicit tables come from: ``store(params, settings) -> ExplicitLaw``, or None for the
#: in-process memo (:func:`mpc_throttle.control.mpc.cached_explicit`); the benchmarks install an
#: on-disk store (``benchmarks.cache.use_table_cache``).
_TABLE_STORE: Callable[[ThrottleParams, Any], Any] | None = None


def set_table_store(store: Callable[[ThrottleParams, Any], Any] | None) -> None:
    """Use ``store(params, ExplicitSettings) -> ExplicitLaw`` for every explicit table the
    catalogue's builders need (None: build, memoised in this process)."""
    global _TABLE_STORE
    _TABLE_STORE = store


def explicit_table(p: ThrottleParams, settings: Any = None) -> Any:
    """The explicit MPC table for the calibration ``p`` and ``ExplicitSettings`` (default: the
    catalogue's, at the loop period), from the installed store or built (memoised)."""
    from .mpc import ExplicitSettings, cached_explicit

    es = ExplicitSettings() if settings is None else settings
    return cached_explicit(p, es) if _TABLE_STORE is None else _TABLE_STORE(p, es)


def _mpc_jax(p: ThrottleParams, dt: float, settings: dict[str, Any] | None = None) -> Any:
    from .mpc import ExplicitMPCJax, ExplicitSettings

    es = ExplicitSettings(mpc=_mpc_settings(dt, settings, "mpc"))
    return ExplicitMPCJax(explicit_table(p, es), es)


def _mpc_pi(dt: float, settings: dict[str, Any] | None = None) -> Any:
    """The Pi's online MPC solves the QP without the target's hull and kink offsets
    (``with_target=False``), the QP that the C runtime's prep and the bundle's generated OSQP
    solve, with the target as the preview; the target QP's C is not in ``deploy-pi build`` yet,
    and on Python's OSQP its solve is over the 2 ms period in the tail (docs/mpc.md)."""
    from .mpc import MPC

    return MPC(_mpc_settings(dt, settings, "mpc"), with_target=False)


def _empc_pi(dt: float, settings: dict[str, Any] | None = None) -> Any:
    from .mpc import ExplicitMPC, ExplicitSettings

    return ExplicitMPC(ExplicitSettings(mpc=_mpc_settings(dt, settings, "empc")))


CATALOG: dict[str, ControllerSpec] = {s.name: s for s in (
    ControllerSpec("pid", "PID with friction/limp-home compensation, anti-windup, bumpless transfer, scheduling",
                   _pid_jax, _pid_pi, loop="pid", preview=True),
    ControllerSpec("str", "self-tuning regulator: RLS + pole placement (Åström–Wittenmark)",
                   _str_jax, _str_pi, loop="str", adaptive=True),
    ControllerSpec("mrac", "model-reference adaptive control, MIT rule with normalisation and projection",
                   _mrac_jax, _mrac_pi, loop="mrac", adaptive=True),
    ControllerSpec("mpc", "online MPC (OSQP); in the JAX loop the same QP solved explicitly",
                   _mpc_jax, _mpc_pi, loop="mpc", codegen="osqp", preview=True),
    ControllerSpec("empc", "explicit MPC: piecewise-affine law over critical regions",
                   _mpc_jax, _empc_pi, loop="mpc", codegen="explicit", explicit=True, preview=True),
)}


def controller_names() -> list[str]:
    """Every controller name, in the catalogue's order."""
    return list(CATALOG)


def controller(name: str) -> ControllerSpec:
    """The entry of ``name`` (case-insensitive)."""
    spec = CATALOG.get(str(name).strip().lower())
    if spec is None:
        raise UnknownControllerError(f"unknown controller {name!r}; choose from {', '.join(CATALOG)}")
    return spec


def parse_controllers(text: str) -> list[str]:
    """``"pid, MPC"`` → ``["pid", "mpc"]`` (order kept, duplicates dropped)."""
    names = [t.strip().lower() for t in str(text).split(",") if t.strip()]
    unknown = [n for n in names if n not in CATALOG]
    if unknown or not names:
        raise UnknownControllerError(f"unknown controller(s) {', '.join(unknown) if unknown else repr(text)}; "
                                     f"choose from {', '.join(CATALOG)}")
    return list(dict.fromkeys(names))


def loop_names(names: list[str]) -> list[str]:
    """The JAX closed loops the controllers ``names`` need, once each, in order."""
    return list(dict.fromkeys(controller(n).loop for n in names))


def jax_law(name: str, p_ctrl: ThrottleParams, dt: float = CONTROL_PERIOD_S,
            settings: dict[str, Any] | None = None) -> Any:
    """The JAX form of controller ``name`` (or of a loop name) for the calibration ``p_ctrl``,
    with a tuning file's ``settings`` (None: the hand rule)."""
    spec = controller(name)
    if settings is None:
        return spec.jax(p_ctrl, dt)
    check_settings(spec.name, settings)
    return spec.jax(p_ctrl, dt, settings=settings)


def pi_law(name: str, dt: float = CONTROL_PERIOD_S, settings: dict[str, Any] | None = None) -> Any:
    """The deployable form of controller ``name`` (no JAX needed for pid/str/mrac/mpc/empc), with
    a tuning file's ``settings`` (None: the hand rule)."""
    spec = controller(name)
    if settings is None:
        return spec.pi(dt)
    check_settings(spec.name, settings)
    return spec.pi(dt, settings=settings)


def check_settings(name: str, settings: Any) -> dict[str, Any]:
    """A tuning's settings for controller ``name`` as law keyword arguments (lists → tuples);
    :class:`TuningFileError` for a controller without tunable settings or an unknown key."""
    allowed = TUNABLE.get(name)
    if allowed is None:
        raise TuningFileError(f"controller {name!r} takes no tuned settings (tunable: {', '.join(TUNABLE)})")
    if not isinstance(settings, dict):
        raise TuningFileError(f"the settings of {name!r} must be a JSON object, got {type(settings).__name__}")
    unknown = sorted(set(settings) - set(allowed))
    if unknown:
        raise TuningFileError(f"unknown {name} setting(s) {', '.join(unknown)}; a tuning file may set "
                              f"{', '.join(allowed)}")
    out: dict[str, Any] = {}
    for k, v in settings.items():
        if isinstance(v, list):
            v = tuple(v)
        vals = v if isinstance(v, tuple) else (v,)
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in vals):
            raise TuningFileError(f"{name} setting {k} must be numbers, got {v!r}")
        out[k] = v
    return out


def load_tuning(path: Any) -> tuple[str, dict[str, Any]]:
    """(controller, settings) of a tuning file written by ``throttle-bench tune``."""
    from mpc_throttle.model.jsonfile import read_json_object

    doc = read_json_object(path, TuningFileError, "tuning file")
    if doc.get("format") != TUNING_FORMAT:
        raise TuningFileError(f"{path}: not a tuning file (format {doc.get('format')!r}, expected "
                              f"{TUNING_FORMAT!r}); write one with throttle-bench tune")
    name = doc.get("controller")
    if name not in TUNABLE:
        raise TuningFileError(f"{path}: controller {name!r} has no tuned settings (tunable: {', '.join(TUNABLE)})")
    settings = doc.get("settings")
    try:
        kw = check_settings(name, settings)
        controller(name).pi(CONTROL_PERIOD_S, settings=settings)  # the law takes them (e.g. N > 0)
    except TuningFileError as exc:
        raise TuningFileError(f"{path}: {exc}") from None
    return name, kw
