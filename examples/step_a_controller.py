"""Import a controller from the catalogue and step it on the plant: a 10° → 80° move.

    python examples/step_a_controller.py [pid|str|mrac|mpc|empc]

The deployable (Pi) form runs on plain floats; the plant is the exact model on plain floats too
(``step_py``).  Change the throttle (``preset("aged_350k")``, or ``ThrottleParams.from_json``)
or the controller name and run again.
"""

import math
import sys

from mpc_throttle.control.catalog import pi_law
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset
from mpc_throttle.model.timing import CONTROL_RATE_HZ


def main(name: str = "pid") -> float:
    p = preset("new")
    law = pi_law(name)
    start, target = math.radians(10.0), math.radians(80.0)
    init, step = (law.init_py, law.step_py) if hasattr(law, "step_py") else (law.init, law.step)
    state = init(p, start, start)
    theta, omega = start, 0.0
    for _ in range(int(0.5 * CONTROL_RATE_HZ)):  # 0.5 s of the 500 Hz loop
        state, u = step(state, target, theta)
        theta, omega = step_py(p, theta, omega, float(u))
    print(f"{name}: after 0.5 s the plate is at {math.degrees(theta):.2f}° (target 80°), last duty {float(u):.1f} %")
    return math.degrees(theta)


if __name__ == "__main__":
    main(*sys.argv[1:2])
