"""STR's and MRAC's own adaptation: frozen (adapt=False) means the learnt figures never move, and
resume() starts a new run from what a law learnt."""

import math

import numpy as np
import pytest

from mpc_throttle._jax import jax, jnp
from mpc_throttle.model import preset
from mpc_throttle.model.fleet import sample_fleet
from mpc_throttle.model.plant import PlantState
from mpc_throttle.model.plant import step as plant_step

NEW = preset("new")


def _learnt(name, state):
    """The figures the law adapts: STR's RLS estimate and covariance, MRAC's ratios ρ."""
    if name == "str":
        return np.concatenate([np.ravel(state.rls.theta), np.ravel(state.rls.P)])
    return np.asarray(state.rho)


def _run(law, p_ctrl, plant, seed, seconds=4.0):
    """Seeded random steps (15°–70°, one every 0.25 s) in closed loop on ``plant``; final law state."""
    n = int(round(seconds / law.dt))
    levels = np.random.default_rng(seed).uniform(15.0, 70.0, n // 125 + 1)
    r = jnp.asarray(np.radians(np.repeat(levels, 125)[:n]))

    def body(carry, rk):
        x, s = carry
        s, u = law.step(s, rk, x.theta)
        return (plant_step(plant, x, u, law.dt, 10), s), None

    x0 = PlantState(jnp.asarray(r[0]), jnp.asarray(0.0))
    (_, s), _ = jax.jit(lambda c, rr: jax.lax.scan(body, c, rr))((x0, law.init(p_ctrl, r[0], r[0])), r)
    return s


@pytest.mark.parametrize("name", ["str", "mrac"])
@pytest.mark.parametrize("seed", [3, 8])
def test_frozen_law_does_not_move_its_learnt_figures_and_the_adaptive_one_does(name, seed):
    from mpc_throttle.control.mrac import MRAC
    from mpc_throttle.control.str_ import STR

    cls = {"str": STR, "mrac": MRAC}[name]
    plant = sample_fleet(seed + 1, seed).members[-1]  # a drifted throttle unlike the calibration
    start = _learnt(name, cls(adapt=False).init(NEW, 0.3, 0.3))
    frozen = _learnt(name, _run(cls(adapt=False), NEW, plant, seed))
    np.testing.assert_array_equal(frozen, start)
    moved = _learnt(name, _run(cls(), NEW, plant, seed))
    assert np.max(np.abs(moved - start)) > 1e-6, (name, moved, start)


@pytest.mark.parametrize("name", ["str", "mrac"])
def test_resume_keeps_what_was_learnt_and_resets_the_signals(name):
    from mpc_throttle.control.mrac import MRAC
    from mpc_throttle.control.str_ import STR

    law = {"str": STR, "mrac": MRAC}[name]()
    plant = sample_fleet(4, 21).members[-1]
    learnt = _run(law, NEW, plant, 21)
    y0 = math.radians(30.0)
    resumed = law.resume(learnt, y0, y0)
    np.testing.assert_array_equal(_learnt(name, resumed), _learnt(name, learnt))
    fresh = law.init(learnt.params, y0, y0)
    # everything but the learnt figures is a fresh start at (y0, y0) with the parameters in use
    keep = {"str": ("rls", "beta"), "mrac": ("rho",)}[name]
    for field in fresh._fields:
        if field not in keep:
            for a, b in zip(jax.tree.leaves(getattr(resumed, field)), jax.tree.leaves(getattr(fresh, field))):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
