"""The control period of the throttle loop, defined once.

The spec's loop runs at 500 Hz (§5.1): every controller, the Pi loop, the JAX closed loop and the
benchmarks default to this period.  A different rate is an argument (``dt``/``period_s``), never a
second copy of the number.
"""

from __future__ import annotations

__all__ = ["CONTROL_PERIOD_S", "CONTROL_RATE_HZ"]

#: Control rate of the throttle loop [Hz] (spec §5.1).
CONTROL_RATE_HZ = 500.0

#: Control period of the throttle loop [s]: 1 / :data:`CONTROL_RATE_HZ` = 2 ms.
CONTROL_PERIOD_S = 1.0 / CONTROL_RATE_HZ
