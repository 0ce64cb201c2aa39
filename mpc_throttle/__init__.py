"""mpc-throttle: an automotive electronic throttle from physical model to a 500 Hz loop.

Top-level names load lazily, so ``import mpc_throttle`` stays cheap (no JAX until it is needed):

>>> from mpc_throttle import preset
>>> p = preset("aged_350k")
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "ThrottleParams": "mpc_throttle.model.params",
    "NormalisedParams": "mpc_throttle.model.params",
    "ParameterError": "mpc_throttle.model.params",
    "preset": "mpc_throttle.model.presets",
    "CONTROL_PERIOD_S": "mpc_throttle.model.timing",
    "CONTROL_RATE_HZ": "mpc_throttle.model.timing",
    "preset_names": "mpc_throttle.model.presets",
    "PRESETS": "mpc_throttle.model.presets",
    "PlantState": "mpc_throttle.model.plant",
    "simulate": "mpc_throttle.model.plant",
    "PlantPy": "mpc_throttle.model.plant_py",
    "ControllerLaw": "mpc_throttle.control.base",
    "ControllerRunner": "mpc_throttle.control.base",
    "PID": "mpc_throttle.control.pid",
    "STR": "mpc_throttle.control.str_",
    "MRAC": "mpc_throttle.control.mrac",
    "MPC": "mpc_throttle.control.mpc",
    "ExplicitMPC": "mpc_throttle.control.mpc",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'mpc_throttle' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
