"""Vmapped coupled runs agree with the single-lane drive simulation of the same throttle loop."""

import numpy as np
import pytest

from benchmarks.loop.closed_loop import LoopSettings
from benchmarks.loop.coupled import coupled_runs
from benchmarks.vehicle.cycles import cycle
from benchmarks.vehicle.drive_sim import ChainSettings, controller_loop, driveability, idle_point, simulate
from mpc_throttle.control.catalog import jax_law as make_law
from mpc_throttle.model import preset


def test_vmapped_coupled_runs_match_drive_sim_with_an_ideal_sensor():
    new, aged = preset("new"), preset("aged_350k")
    s = ChainSettings.for_throttle(new)
    c = cycle("ece15")
    law = make_law("pid", new)
    # no noise, no conversion age: the only difference left is the ADC's 187.5 µV quantisation
    ls = LoopSettings(noise=False, age_substeps=0)
    got = coupled_runs(law, new, [c], {"new": new, "aged": aged}, s, loop_settings=ls)
    ideal = simulate(c, s)
    theta0 = idle_point(s)[1]
    for name, plant in (("new", new), ("aged", aged)):
        ref = driveability(ideal, simulate(c, s, controller_loop(law, new, theta0, plant_params=plant)))
        d = got[("ece15", name)]
        assert d["speed_rms_kmh"] == pytest.approx(ref["speed_rms_kmh"], abs=5e-3)
        assert d["torque_rms_nm"] == pytest.approx(ref["torque_rms_nm"], rel=0.1)
        assert d["band_coupled"] == pytest.approx(ref["band_coupled"], abs=1e-3)
        assert d["band_ideal"] == pytest.approx(ideal.band_fraction(), abs=1e-9)
    assert np.isfinite(got[("ece15", "aged")]["speed_max_kmh"])


def test_setpoint_limit_in_the_chain_is_the_benchmark_shaping():
    """The drive chain's throttle task with ``ref_rate_deg_s`` gives exactly the angles of the same
    loop fed with :func:`mpc_throttle.control.setpoint.shape_reference` of the raw α_ref."""
    import jax
    import jax.numpy as jnp

    from benchmarks.loop.coupled import throttle_task
    from mpc_throttle.control.setpoint import shape_reference
    from mpc_throttle.model.plant import PlantState, pack

    new = preset("new")
    law = make_law("pid", new)
    ls = LoopSettings()
    rng = np.random.default_rng(2)
    alpha = np.repeat(rng.uniform(0.1, 1.3, 12), 150)  # jumps of up to 69°, held 0.3 s
    noise = jnp.asarray(rng.standard_normal((len(alpha) + 1, 2)))
    a0 = float(alpha[0])
    carry = (law.init(new, a0, a0), PlantState(jnp.asarray(a0), jnp.asarray(0.0)), jnp.asarray(a0), pack(new),
             jnp.asarray(0, dtype=jnp.int32), jnp.asarray(0.0), jnp.asarray(a0))
    limited = throttle_task(law, ls, ref_rate_deg_s=400.0)(noise)
    raw = throttle_task(law, ls)(noise)
    got = jax.jit(lambda c, a: jax.lax.scan(limited, c, a)[1])(carry, jnp.asarray(alpha))
    want = jax.jit(lambda c, a: jax.lax.scan(raw, c, a)[1])(carry, jnp.asarray(shape_reference(alpha, 400.0, ls.dt)))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=1e-12)
    unshaped = jax.jit(lambda c, a: jax.lax.scan(raw, c, a)[1])(carry, jnp.asarray(alpha))
    assert np.max(np.abs(np.asarray(unshaped) - np.asarray(got))) > 0.1  # the limit did act


class _RecordsTarget:
    """A law whose state is the last ``target`` it was given (−1 without one); u = 0."""

    def init(self, p, y0, r0):
        import jax.numpy as jnp

        return jnp.asarray(-1.0)

    def step(self, state, r, y, target=None):
        import jax.numpy as jnp

        return (jnp.asarray(-1.0) if target is None else jnp.asarray(target, dtype=float)), jnp.asarray(0.0)

    def set_params(self, state, p):
        return state


@pytest.mark.parametrize("preview", [False, True])
def test_throttle_task_passes_the_ecu_reference_as_the_preview_target(preview):
    """The coupled runs give laws with the catalogue's preview the ECU's α_ref as ``target=`` (the
    value the setpoint limit heads to), as the cycle runs do; without it they get (r, y) only."""
    import jax.numpy as jnp

    from benchmarks.loop.coupled import throttle_task
    from benchmarks.loop.kernel import LoopSettings
    from mpc_throttle.model.plant import PlantState, pack
    from mpc_throttle.model.presets import load_throttle

    p = load_throttle("new")
    step = throttle_task(_RecordsTarget(), LoopSettings(), ref_rate_deg_s=400.0, preview=preview)(
        jnp.zeros((10, 2)))
    th0 = 0.2
    carry = (jnp.asarray(-1.0), PlantState(jnp.asarray(th0), jnp.asarray(0.0)), jnp.asarray(th0), pack(p),
             jnp.asarray(0, dtype=jnp.int32), jnp.asarray(0.0), jnp.asarray(th0))
    alpha = 0.9  # far above: the shaped r moves by one rate-limited step, the target is α itself
    carry, _ = step(carry, jnp.asarray(alpha))
    assert float(carry[0]) == (alpha if preview else -1.0)
    assert float(carry[6]) < alpha  # r, the shaped reference, is not the target
