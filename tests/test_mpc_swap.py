"""The MPC takes new parameters bumplessly in every form (online OSQP, explicit table, JAX).

A seeded fleet throttle runs under an MPC built for ``new``; mid-run the law takes the throttle's
true parameters (what the online estimator ends up publishing).  At the swap cycle the duty must
differ from the same run without the swap by ≤ 0.5 percentage points (issue 14), although the
compensation the new parameters bring moves by more than that: the disturbance estimate and the
last input beyond the compensation are rebased (``observer.rebase_disturbance``).  The swaps fall
at seeded cycles in the second half of each hold (a plate at its reference: during a fast move the
new prediction model plans a different move, which is the point of new parameters, not a bump).
"""

import math

import jax
import numpy as np
import pytest

from mpc_throttle.control.compensation import compensation
from mpc_throttle.control.mpc import MPC, ExplicitMPC, ExplicitMPCJax, clip_reference
from mpc_throttle.model.fleet import sample_fleet
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset

DEG = math.pi / 180.0
NEW = preset("new")
HOLD = 200  # cycles per hold (0.4 s: the plate settles in the first half)
TOL_PP = 0.5  # issue 14: the duty at the swap cycle within 0.5 percentage points


def _schedule(truth, seed):
    """Holds below, inside and above the limp-home band (shuffled) and one swap cycle per hold."""
    rng = np.random.default_rng(seed)
    lo, hi = NEW.theta_lh_minus, NEW.theta_lh_plus
    levels = np.array([lo - 2.5 * DEG, 0.5 * (lo + hi), hi + 6.0 * DEG, 35.0 * DEG])
    levels = levels[rng.permutation(len(levels))]
    swaps = [i * HOLD + int(rng.integers(HOLD // 2, HOLD)) for i in range(1, len(levels))]
    return np.repeat(levels, HOLD), swaps


def _run(init, step, swap, truth, refs, k_swap):
    s = init(NEW, float(refs[0]), float(refs[0]))
    th, om, us = float(refs[0]), 0.0, []
    for k in range(len(refs) if k_swap is None else k_swap + 1):
        if k == k_swap:
            s = swap(s, truth)
        s, u = step(s, float(refs[k]), th)
        u = float(u)
        th, om = step_py(truth, th, om, u)
        us.append(u)
    return np.array(us)


def _comp_change(settings, truth, r):
    """|Δu_c| the swap brings with the plate at the hold's reference r (the bump it must avoid)."""
    comp = settings.compensation
    return abs(compensation(truth, clip_reference(truth, settings, r), r, comp)
               - compensation(NEW, clip_reference(NEW, settings, r), r, comp))


def _online():
    law = MPC()
    return law.settings, law.init, law.step, law.set_params


def _explicit():
    law = ExplicitMPC()
    # the compensation and observer switch at once (what BackgroundRecompute.offer does); the table
    # for the new linear part follows later
    return law.settings.mpc, law.init, law.step, lambda s, p: law.swap(s, p)


def _jax():
    law = ExplicitMPCJax.from_params(NEW, batched=False)
    step = jax.jit(lambda s, r, y: law.step(s, r, y))
    swap = jax.jit(lambda s, p: law.set_params(s, p))  # traced: the compensation, no rebuild
    return law.settings.mpc, law.init, step, swap


FORMS = {"online": _online, "explicit": _explicit, "jax": _jax}


@pytest.mark.parametrize("form", sorted(FORMS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_swap_to_the_true_parameters_moves_the_duty_by_at_most_half_a_point(form, seed):
    settings, init, step, swap = FORMS[form]()
    fleet = sample_fleet(2, seed)
    checked = 0
    for m, truth in enumerate(fleet.members):
        refs, swaps = _schedule(truth, 100 * seed + m)
        u0 = _run(init, step, swap, truth, refs, None)
        for k in swaps:
            u1 = _run(init, step, swap, truth, refs, k)
            assert np.array_equal(u1[:k], u0[:k])  # nothing changes before the swap
            d_comp = _comp_change(settings, truth, float(refs[k]))
            assert abs(u1[k] - u0[k]) <= TOL_PP, (m, k, float(u1[k]), float(u0[k]), d_comp)
            checked += d_comp > TOL_PP
    # the test means something: most swaps move the compensation by more than the tolerance
    assert checked >= len(fleet.members) * 2


def test_the_rebase_keeps_the_qp_offset_and_previous_net_input():
    """Exactly: c = u_c − d̂ and w₋₁ = v_prev + d̂ at the last (r, θ̂) keep their values."""
    from mpc_throttle.control.mpc import MPCSettings, rebase_disturbance

    s = MPCSettings()
    rng = np.random.default_rng(7)
    for truth in sample_fleet(5, 3).members:
        th = float(rng.uniform(NEW.theta_min, NEW.theta_max))
        r = th + float(rng.normal(0.0, 0.5 * DEG))
        xhat, v_prev = (th, float(rng.normal(0, 1)), float(rng.normal(0, 3))), float(rng.normal(0, 10))
        (th2, om2, d2), v2 = rebase_disturbance(NEW, truth, s, xhat, v_prev, r)
        u_old = compensation(NEW, clip_reference(NEW, s, r), th, s.compensation)
        u_new = compensation(truth, clip_reference(truth, s, r), th, s.compensation)
        assert (th2, om2) == xhat[:2]
        assert u_new - d2 == pytest.approx(u_old - xhat[2], abs=1e-12)
        assert v2 + d2 == pytest.approx(v_prev + xhat[2], abs=1e-12)
