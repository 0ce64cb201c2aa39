"""The throttle model: parameters, the exact plant, the smooth JAX model, sensors, static map.

Light on import: the parameter and preset modules need only NumPy; the JAX modules
(:mod:`.plant`, :mod:`.smooth`) load when first used.
"""

from .params import FIELD_UNITS, NormalisedParams, ParameterError, ThrottleParams
from .presets import PRESETS, load_throttle, preset, preset_names
from .spring import spring_torque, spring_torque_scalar
from .timing import CONTROL_PERIOD_S, CONTROL_RATE_HZ

__all__ = [
    "CONTROL_PERIOD_S",
    "CONTROL_RATE_HZ",
    "FIELD_UNITS",
    "NormalisedParams",
    "ParameterError",
    "ThrottleParams",
    "PRESETS",
    "preset",
    "preset_names",
    "load_throttle",
    "spring_torque",
    "spring_torque_scalar",
]
