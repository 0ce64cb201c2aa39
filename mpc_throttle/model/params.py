"""Throttle parameters: a frozen, typed, validated value that is also a JAX pytree.

Units are SI throughout (rad, rad/s, N·m, kg·m²); the only non-SI quantity is the input u,
a PWM duty cycle in percent (−100…100), so the motor gain K is in N·m per percent.

The model these parameters belong to (spec eq. 5–7, DESIGN.md):

    J·dω/dt = K·u − T_s(θ) − K_fv·ω − T_f,      dθ/dt = ω

with the limp-home spring T_s of eq. 6 and Coulomb friction with stiction T_f of eq. 7.

Identifiability: scaling every torque and J by the same factor leaves the map u → θ unchanged, so
from (u, θ) data only the K-normalised quantities of :class:`NormalisedParams` can be identified.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

__all__ = ["ThrottleParams", "NormalisedParams", "ParameterError", "FIELD_UNITS", "register_pytree", "IDENTIFIABLE"]


class ParameterError(ValueError):
    """A parameter set that cannot describe a throttle (the message says which value and why)."""


#: Unit and meaning of every field, in the order of the dataclass (also the JSON keys).
FIELD_UNITS: dict[str, tuple[str, str]] = {
    "J": ("kg·m²", "moment of inertia of plate, gears and rotor, referred to the plate"),
    "K": ("N·m/%", "motor torque per percent PWM duty (T_u = K·u)"),
    "K_fv": ("N·m·s/rad", "viscous friction plus back-EMF damping (spec eq. 5)"),
    "T_c": ("N·m", "Coulomb (and breakaway) friction torque (spec eq. 7)"),
    "theta_lh_minus": ("rad", "lower edge of the limp-home region"),
    "theta_lh_plus": ("rad", "upper edge of the limp-home region"),
    "m_lh_minus": ("N·m", "opening spring torque at the lower limp-home edge (≥ 0)"),
    "m_lh_plus": ("N·m", "closing spring torque (preload) at the upper limp-home edge (≥ 0)"),
    "k_minus": ("N·m/rad", "spring rate below the limp-home region"),
    "k_plus": ("N·m/rad", "spring rate above the limp-home region"),
    "theta_min": ("rad", "closed end stop"),
    "theta_max": ("rad", "open end stop"),
}

#: The figures identifiable from (u, θ) data, in the order of the estimators' parameter vectors:
#: torques and J over K (:class:`NormalisedParams` names) and the limp-home edges [rad].
IDENTIFIABLE = ("J_K", "K_fv_K", "T_c_K", "m_lh_minus_K", "m_lh_plus_K", "k_minus_K", "k_plus_K",
                "theta_lh_minus", "theta_lh_plus")

#: NormalisedParams name → (ThrottleParams field, divided by K in the normalised view).
_NORMALISED_FIELD = {"J_K": ("J", True), "K_fv_K": ("K_fv", True), "T_c_K": ("T_c", True),
                     "m_lh_minus_K": ("m_lh_minus", True), "m_lh_plus_K": ("m_lh_plus", True),
                     "k_minus_K": ("k_minus", True), "k_plus_K": ("k_plus", True),
                     "theta_lh_minus": ("theta_lh_minus", False), "theta_lh_plus": ("theta_lh_plus", False),
                     "theta_min": ("theta_min", False), "theta_max": ("theta_max", False)}

_POSITIVE = ("J", "K", "K_fv")
_NONNEGATIVE = ("T_c", "m_lh_minus", "m_lh_plus", "k_minus", "k_plus")


def _short(value: Any, limit: int = 60) -> str:
    from .jsonfile import short

    return short(value, limit)


def _is_concrete(value: Any) -> bool:
    """True for Python numbers and NumPy arrays; False for JAX tracers and other placeholders."""
    return isinstance(value, (int, float, np.ndarray, np.floating, np.integer))


@dataclass(frozen=True)
class ThrottleParams:
    """Physical parameters of one electronic throttle (SI units; u in percent duty).

    Attributes:
        J: moment of inertia referred to the plate [kg·m²].
        K: motor torque gain [N·m/%]; T_u = K·u with u the PWM duty in percent.
        K_fv: viscous friction + back-EMF coefficient [N·m·s/rad] (spec eq. 5).
        T_c: Coulomb friction torque, equal to the breakaway torque [N·m] (spec eq. 7).
        theta_lh_minus, theta_lh_plus: edges of the limp-home region [rad].
        m_lh_minus: opening spring torque at θ_lh- [N·m] (T_s(θ_lh-) = −m_lh-).
        m_lh_plus: closing spring torque at θ_lh+ [N·m] (T_s(θ_lh+) = +m_lh+).
        k_minus, k_plus: spring rates below / above the limp-home region [N·m/rad].
        theta_min, theta_max: closed and open end stops [rad] (inelastic).

    Every field may also be a NumPy/JAX array of one shape (a batch of throttles, for ``vmap``);
    validation then applies elementwise.  Construction validates; use :meth:`replace` to derive a
    changed copy, :meth:`to_json`/:meth:`from_json` to store one.
    """

    J: float
    K: float
    K_fv: float
    T_c: float
    theta_lh_minus: float
    theta_lh_plus: float
    m_lh_minus: float
    m_lh_plus: float
    k_minus: float
    k_plus: float
    theta_min: float
    theta_max: float

    def __post_init__(self) -> None:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        if not all(_is_concrete(v) for v in values.values()):
            return  # traced or placeholder leaves inside a JAX transformation: nothing to check
        arrays = {}
        for name, value in values.items():
            if isinstance(value, bool):
                raise ParameterError(f"{name} must be a number, got a bool ({_short(value)})")
            arr = np.asarray(value, dtype=float)
            if not np.all(np.isfinite(arr)):
                raise ParameterError(
                    f"{name} must be finite, got {_short(value)}; give it in {FIELD_UNITS[name][0]}"
                )
            arrays[name] = arr
        for name in _POSITIVE:
            if np.any(arrays[name] <= 0):
                raise ParameterError(
                    f"{name} ({FIELD_UNITS[name][1]}) must be > 0 {FIELD_UNITS[name][0]}, "
                    f"got {_short(values[name])}"
                )
        for name in _NONNEGATIVE:
            if np.any(arrays[name] < 0):
                raise ParameterError(
                    f"{name} ({FIELD_UNITS[name][1]}) must be ≥ 0 {FIELD_UNITS[name][0]}, "
                    f"got {_short(values[name])}; the sign convention is fixed by spec eq. 6"
                )
        a = arrays
        if np.any(a["theta_min"] >= a["theta_max"]):
            raise ParameterError(
                f"theta_min ({_short(values['theta_min'])} rad) must be below theta_max "
                f"({_short(values['theta_max'])} rad)"
            )
        if np.any(a["theta_lh_minus"] >= a["theta_lh_plus"]):
            raise ParameterError(
                f"theta_lh_minus ({_short(values['theta_lh_minus'])} rad) must be below theta_lh_plus "
                f"({_short(values['theta_lh_plus'])} rad): the limp-home region needs a width"
            )
        if np.any(a["theta_lh_minus"] <= a["theta_min"]) or np.any(
            a["theta_lh_plus"] >= a["theta_max"]
        ):
            raise ParameterError(
                "the limp-home region [theta_lh_minus, theta_lh_plus] = "
                f"[{_short(values['theta_lh_minus'])}, {_short(values['theta_lh_plus'])}] rad must lie strictly "
                f"inside the travel [theta_min, theta_max] = [{_short(values['theta_min'])}, "
                f"{_short(values['theta_max'])}] rad"
            )
        if np.any(np.abs(a["theta_max"] - a["theta_min"]) > 2 * math.pi):
            raise ParameterError(
                "the travel theta_max − theta_min exceeds 2π rad: angles are in radians, "
                "not degrees (use math.radians)"
            )

    # ------------------------------------------------------------------ construction helpers
    def replace(self, **changes: Any) -> ThrottleParams:
        """A copy with some fields changed (validated); unknown names are an error."""
        unknown = set(changes) - set(FIELD_UNITS)
        if unknown:
            raise ParameterError(
                f"unknown parameter(s) {sorted(unknown)}; the fields are {list(FIELD_UNITS)}"
            )
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """Field name → value (floats for a single throttle, lists for a batch)."""
        out = {}
        for name in FIELD_UNITS:
            v = np.asarray(getattr(self, name))
            out[name] = float(v) if v.ndim == 0 else v.tolist()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "the parameter set") -> ThrottleParams:
        """Build from a mapping with exactly the canonical keys (SI units)."""
        if not isinstance(data, dict):
            raise ParameterError(f"{source} must be a JSON object of parameters, got {type(data).__name__}")
        unknown = sorted(set(data) - set(FIELD_UNITS))
        missing = [k for k in FIELD_UNITS if k not in data]
        if unknown:
            shown = ", ".join(_short(k, 40) for k in unknown[:3])
            if len(unknown) > 3:
                shown += f" and {len(unknown) - 3} more"
            raise ParameterError(
                f"{source}: unknown key(s) {shown}; the keys are {', '.join(FIELD_UNITS)} (SI units)"
            )
        if missing:
            raise ParameterError(f"{source}: missing key(s) {missing}; every field is required")
        values = {}
        for k in FIELD_UNITS:
            v = data[k]
            if isinstance(v, bool) or not isinstance(v, (int, float, list)):
                raise ParameterError(f"{source}: {k} must be a number, got {_short(v)}")
            values[k] = np.asarray(v, dtype=float) if isinstance(v, list) else float(v)
        try:
            return cls(**values)
        except ParameterError as exc:
            if source == "the parameter set":
                raise
            raise ParameterError(f"{source}: {exc}") from None

    def to_json(self, path: str | os.PathLike[str] | None = None, *, indent: int = 2) -> str:
        """The parameters as JSON (keys = field names, SI units); also written to ``path`` if given."""
        text = json.dumps(self.as_dict(), indent=indent) + "\n"
        if path is not None:
            from .files import write_text_atomic

            write_text_atomic(path, text)
        return text

    @classmethod
    def from_json(cls, text_or_path: str | os.PathLike[str]) -> ThrottleParams:
        """Parse JSON text, or read a ``.json`` file when given a path.

        A file is one throttle: an object with every field once, each a finite number (a batch is
        built with :meth:`stack`, never read from a file).  Anything else — not UTF-8 (a byte-order
        mark is accepted), not JSON, a duplicate key, an integer of hundreds of digits, a list
        value, an unknown or missing key — is a :class:`ParameterError` of one line naming the file.
        """
        from .jsonfile import parse_json_object, read_json_object

        text = text_or_path if isinstance(text_or_path, str) else None
        if text is not None and text.lstrip("\ufeff \t\r\n").startswith("{"):
            source = "the JSON text"
            data = parse_json_object(text, source, ParameterError)
        else:
            source = os.fspath(text_or_path)
            data = read_json_object(source, ParameterError, "parameter file (ThrottleParams JSON)")
        for k, v in data.items():
            if isinstance(v, list):
                raise ParameterError(
                    f"{source}: {_short(k)} is a list; a parameter file holds one throttle, every value "
                    "a number (for a batch use ThrottleParams.stack of several files)"
                )
        return cls.from_dict(data, source=source)

    @classmethod
    def stack(cls, items: Any) -> ThrottleParams:
        """A batch (for ``jax.vmap`` with ``in_axes=0``): every field an array of len(items)."""
        items = list(items)
        if not items or not all(isinstance(it, cls) for it in items):
            raise ParameterError("stack needs a non-empty sequence of ThrottleParams")
        return cls(**{n: np.array([np.asarray(getattr(it, n), dtype=float) for it in items])
                      for n in FIELD_UNITS})

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The common shape of the fields: () for one throttle."""
        return np.broadcast_shapes(*(np.shape(getattr(self, n)) for n in FIELD_UNITS))

    def unstack(self) -> list[ThrottleParams]:
        """The single throttles of a 1-D batch made by :meth:`stack`."""
        shape = self.batch_shape
        if len(shape) != 1:
            raise ParameterError(f"unstack needs a 1-D batch, this one has shape {shape}")
        full = {n: np.broadcast_to(np.asarray(getattr(self, n), dtype=float), shape) for n in FIELD_UNITS}
        return [type(self)(**{n: float(full[n][i]) for n in FIELD_UNITS}) for i in range(shape[0])]

    # ------------------------------------------------------------------ derived quantities
    @property
    def theta_lh(self) -> Any:
        """Limp-home angle, the middle of the region [rad] (spec eq. 10)."""
        return 0.5 * (self.theta_lh_minus + self.theta_lh_plus)

    @property
    def k_lh(self) -> Any:
        """Slope of the spring inside the limp-home region [N·m/rad] (eq. 6, middle branch)."""
        return (self.m_lh_plus + self.m_lh_minus) / (self.theta_lh_plus - self.theta_lh_minus)

    def normalised(self) -> NormalisedParams:
        """The identifiable, K-normalised view (torques over K in %, J/K, K_fv/K)."""
        return NormalisedParams(
            J_K=self.J / self.K,
            K_fv_K=self.K_fv / self.K,
            T_c_K=self.T_c / self.K,
            m_lh_minus_K=self.m_lh_minus / self.K,
            m_lh_plus_K=self.m_lh_plus / self.K,
            k_minus_K=self.k_minus / self.K,
            k_plus_K=self.k_plus / self.K,
            theta_lh_minus=self.theta_lh_minus,
            theta_lh_plus=self.theta_lh_plus,
            theta_min=self.theta_min,
            theta_max=self.theta_max,
        )

    @classmethod
    def from_normalised(cls, n: NormalisedParams, K: float) -> ThrottleParams:
        """Absolute parameters from the normalised ones, with the motor gain K held at a value."""
        return cls(
            J=n.J_K * K,
            K=K,
            K_fv=n.K_fv_K * K,
            T_c=n.T_c_K * K,
            theta_lh_minus=n.theta_lh_minus,
            theta_lh_plus=n.theta_lh_plus,
            m_lh_minus=n.m_lh_minus_K * K,
            m_lh_plus=n.m_lh_plus_K * K,
            k_minus=n.k_minus_K * K,
            k_plus=n.k_plus_K * K,
            theta_min=n.theta_min,
            theta_max=n.theta_max,
        )

    def to_vector(self, names: tuple[str, ...] = IDENTIFIABLE, xp: Any = np) -> Any:
        """The normalised figures ``names`` (default :data:`IDENTIFIABLE`) as one vector.

        Torques and J are divided by K, angles are in rad; ``xp`` = ``jax.numpy`` for traced fields.
        """
        out = []
        for n in names:
            if n not in _NORMALISED_FIELD:
                raise ParameterError(f"unknown normalised figure {n!r}; the names are {list(_NORMALISED_FIELD)}")
            field, scaled = _NORMALISED_FIELD[n]
            v = getattr(self, field)
            out.append(v / self.K if scaled else v)
        return xp.stack([xp.asarray(v, dtype=float) for v in out])

    def with_vector(self, v: Any, names: tuple[str, ...] = IDENTIFIABLE) -> ThrottleParams:
        """A copy whose figures ``names`` are set from the normalised vector ``v`` (inverse of
        :meth:`to_vector`); K and every figure not named are kept exactly."""
        if len(names) != len(v):
            raise ParameterError(f"with_vector got {len(v)} values for {len(names)} names {list(names)}")
        changes = {}
        for i, n in enumerate(names):
            if n not in _NORMALISED_FIELD:
                raise ParameterError(f"unknown normalised figure {n!r}; the names are {list(_NORMALISED_FIELD)}")
            field, scaled = _NORMALISED_FIELD[n]
            changes[field] = v[i] * self.K if scaled else v[i]
        return dataclasses.replace(self, **changes)

    def describe(self) -> str:
        """A table of the values with units, in degrees where an angle reads better that way."""
        lines = []
        for name, (unit, meaning) in FIELD_UNITS.items():
            v = np.asarray(getattr(self, name))
            if unit == "rad" and v.ndim == 0:
                lines.append(f"{name:>15} = {float(v):10.5g} rad ({math.degrees(float(v)):7.3f}°)  {meaning}")
            else:
                lines.append(f"{name:>15} = {v!s:>10} {unit:<10} {meaning}")
        return "\n".join(lines)


@dataclass(frozen=True)
class NormalisedParams:
    """The identifiable quantities: torques over the motor gain K, so in percent duty.

    Attributes:
        J_K: J/K [%·s²/rad].  K_fv_K: K_fv/K [%·s/rad].  T_c_K: T_c/K [%].
        m_lh_minus_K, m_lh_plus_K: m_lh±/K [%].  k_minus_K, k_plus_K: k±/K [%/rad].
        theta_*: angles [rad], as in :class:`ThrottleParams`.
    """

    J_K: float
    K_fv_K: float
    T_c_K: float
    m_lh_minus_K: float
    m_lh_plus_K: float
    k_minus_K: float
    k_plus_K: float
    theta_lh_minus: float
    theta_lh_plus: float
    theta_min: float
    theta_max: float

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


_REGISTERED: list[bool] = []


def register_pytree() -> None:
    """Register both dataclasses as JAX pytrees (idempotent).

    This module does not import JAX (a Pi running the NumPy laws loads parameter files without
    it): it registers at import when JAX is already loaded, and :mod:`mpc_throttle._jax`, through
    which every JAX part of the package imports JAX, calls this when it loads.  Unflattening
    bypasses ``__init__`` so transformations may carry tracers or placeholders.
    """
    if _REGISTERED:
        return
    import jax

    for cls in (ThrottleParams, NormalisedParams):
        names = tuple(f.name for f in fields(cls))

        def flatten(p, names=names):
            return tuple(getattr(p, n) for n in names), None

        def unflatten(_aux, children, cls=cls, names=names):
            obj = object.__new__(cls)
            for n, c in zip(names, children):
                object.__setattr__(obj, n, c)
            return obj

        jax.tree_util.register_pytree_node(cls, flatten, unflatten)
    _REGISTERED.append(True)


if "jax" in sys.modules:
    register_pytree()
