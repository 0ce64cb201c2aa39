"""PID, STR and MRAC take a new limp-home geometry (what the online estimator publishes) bumplessly.

The plate holds inside the limp-home band near its lower edge; new edges
(shifted by −0.8° and +0.5°) change that feed-forward by several percent of duty, and the next
duty must continue without the jump.  Reference: the duty before the change, and the size of the
feed-forward change at the same (r, y) (compensation of the old and the new parameters).
"""

import math

import numpy as np
import pytest

from mpc_throttle.control.compensation import compensation
from mpc_throttle.control.mrac import MRAC
from mpc_throttle.control.pid import PID
from mpc_throttle.control.str_ import STR
from mpc_throttle.model.fleet import sample_fleet
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset

DEG = math.pi / 180.0
NEW = preset("new")


def _moved_edges(p, d_minus_deg, d_plus_deg):
    return p.replace(theta_lh_minus=p.theta_lh_minus + d_minus_deg * DEG,
                     theta_lh_plus=p.theta_lh_plus + d_plus_deg * DEG)


@pytest.mark.parametrize("law", [PID(), STR(), MRAC()], ids=["pid", "str", "mrac"])
@pytest.mark.parametrize("seed", [0, 1])
def test_new_edges_are_taken_without_a_bump(law, seed):
    truth = sample_fleet(1, seed).members[0]
    r = NEW.theta_lh_minus + 0.4 * DEG  # inside the band, near its lower edge
    s = law.init_py(NEW, r, r)
    th, om, us = r, 0.0, []
    new = _moved_edges(NEW, -0.8, 0.5)
    for k in range(400):
        if k == 300:
            d_ff = compensation(new, r, th, law.comp) - compensation(NEW, r, th, law.comp)
            s = law.set_params_py(s, new)
        s, u = law.step_py(s, r, th)
        th, om = step_py(truth, th, om, u)
        us.append(u)
    jump = abs(us[300] - us[299])
    assert abs(d_ff) > 2.0  # the new geometry moves the feed-forward by more than 2 % duty …
    assert jump < 0.1 * abs(d_ff)  # … and the duty by a tenth of that at most
    assert max(abs(np.diff(us[301:]))) < 0.5 * abs(d_ff)
