"""The adaptive loop in publication blocks gives the numbers of the per-step loop.

The online estimator publishes only at the last sample of every ``period``-sample block, so the
benchmark loops run a block of law + estimator sample + plant, then the estimator's RLS and offer
and one ``law.set_params`` (benchmarks.loop.kernel.close_block, benchmarks.loop.coupled.close_task_block).
Reference: the per-step form (the estimator's ``step`` and a ``set_params`` cond every period).
"""

import numpy as np
import pytest

import benchmarks.loop.closed_loop as cl
from benchmarks.loop.closed_loop import LoopInputs, LoopSettings, run_loops
from benchmarks.loop.coupled import close_task_block, throttle_task
from identification.experiment import simulate_closed_loop, wltc_like_reference
from identification.online_jax import jax_adaptation
from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.base import Estimator
from mpc_throttle.control.catalog import jax_law as make_law
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.plant import PlantState, pack
from mpc_throttle.model.presets import preset

DT = 0.002
NEW, AGED = preset("new"), preset("aged_350k")
PLANTS = ThrottleParams.stack([NEW, AGED])


@pytest.fixture(scope="module")
def estimator():
    return jax_adaptation(NEW, DT, sensor_age_s=LoopSettings(dt=DT).sample_age_s)


@pytest.fixture(scope="module")
def loop_inputs():
    """20 s of a WLTC-like reference on both lanes, seeded sensor noise (common to the lanes)."""
    r = wltc_like_reference(20.0, DT, seed=2)
    n = r.size
    noise = np.random.default_rng(7).standard_normal((n, 2))
    return LoopInputs(np.stack([r, r]), np.zeros((2, n)), np.stack([noise, noise]))


def test_publications_fall_on_the_last_sample_of_each_block(estimator):
    assert estimator.period == 250  # 0.5 s at 2 ms
    e = estimator.init
    step = jax.jit(estimator.step)
    due = []
    for _ in range(3 * estimator.period):  # since_publish: 0 → an offer when it reaches `period`
        e, _, _ = step(e, 10.0, 0.3)
        due.append(int(e.since_publish) == 0)
    assert np.nonzero(due)[0].tolist() == [249, 499, 749]


def test_sample_and_close_equal_step_bit_for_bit():
    estimator = jax_adaptation(NEW, DT)  # the experiment's logs sample the angle at the instant
    logs = [simulate_closed_loop(NEW if i == 0 else AGED, wltc_like_reference(10.0, DT, seed=i), DT,
                                 seed=3 + i, prior=NEW) for i in range(2)]
    B = estimator.period
    n = (logs[0].u_pct.size // B) * B
    U = jnp.asarray(np.stack([lg.u_pct[:n] for lg in logs]))
    Y = jnp.asarray(np.stack([lg.theta_rad[:n] for lg in logs]))

    def per_step(us, ys):
        def body(e, x):
            e, q, pub = estimator.step(e, x[0], x[1])
            return e, (pub, q)
        return jax.lax.scan(body, estimator.init, (us, ys))

    def blocks(us, ys):
        def block(e, x):
            e, rows = jax.lax.scan(lambda e, xx: estimator.sample(e, xx[0], xx[1]), e, x)
            e, q, pub = estimator.close(e, rows)
            return e, (pub, q)
        return jax.lax.scan(block, estimator.init, (us.reshape(-1, B), ys.reshape(-1, B)))

    (e1, (pub1, q1)), (e2, (pub2, q2)) = jax.jit(jax.vmap(per_step))(U, Y), jax.jit(jax.vmap(blocks))(U, Y)
    pub1 = np.asarray(pub1)
    assert pub1.sum() >= 10 and not pub1[:, (np.arange(n) % B) != B - 1].any()
    np.testing.assert_array_equal(pub1[:, B - 1::B], np.asarray(pub2))
    for a, b in zip(jax.tree.leaves(q1), jax.tree.leaves(q2)):
        np.testing.assert_array_equal(np.asarray(a)[:, B - 1::B], np.asarray(b))
    for a, b in zip(jax.tree.leaves(e1), jax.tree.leaves(e2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("name", ["pid", "mrac"])
def test_block_loop_gives_the_per_step_traces(name, estimator, loop_inputs, monkeypatch):
    law = make_law(name, NEW, DT)
    s = LoopSettings(dt=DT)
    ref = run_loops(law, NEW, PLANTS, PLANTS, loop_inputs, s, estimator, per_step=True)
    used = []
    real = cl.close_block
    monkeypatch.setattr(cl, "close_block", lambda *a: used.append(1) or real(*a))
    got = run_loops(law, NEW, PLANTS, PLANTS, loop_inputs, s, estimator)
    assert used, "the block form was not used"
    np.testing.assert_allclose(got.theta, ref.theta, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.u, ref.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.published, ref.published, rtol=1e-9, atol=0)
    # the estimator did publish (both lanes moved away from the prior), so set_params was exercised
    prior = np.asarray(estimator.init.published)
    moved = np.abs(ref.published[:, -1] - prior) > 1e-2 * np.abs(prior)
    assert moved[1].sum() >= 3  # the aged lane


def test_a_chunk_that_is_not_a_multiple_of_the_period_falls_back_to_per_step(estimator, loop_inputs, monkeypatch):
    calls = []
    monkeypatch.setattr(cl, "close_block", lambda *a: calls.append(1))
    n = 2 * 1234
    inputs = LoopInputs(*(None if a is None else np.asarray(a)[:, :n] for a in loop_inputs))
    res = run_loops(make_law("pid", NEW, DT), NEW, PLANTS, PLANTS, inputs, LoopSettings(chunk=1234), estimator)
    assert not calls and np.all(np.isfinite(res.u))
    assert isinstance(estimator, Estimator)  # the one estimator shape (structural)


def test_coupled_throttle_loop_in_blocks_gives_the_per_step_angles(estimator):
    """The drive chain's throttle loop (coupled.throttle_task) per step and in blocks + close_task_block."""
    law = make_law("pid", NEW, DT)
    ls = LoopSettings(dt=DT)
    B = estimator.period
    n_blocks = 12
    alpha = jnp.asarray(wltc_like_reference(n_blocks * B * DT, DT, seed=5)[: n_blocks * B])
    noise = jnp.asarray(np.random.default_rng(1).standard_normal((n_blocks * B + 1, 2)))
    row0 = estimator.sample(estimator.init, jnp.asarray(0.0), jnp.asarray(0.3))[1]
    rows0 = jax.tree.map(lambda v: jnp.zeros((B, *jnp.shape(v)), jnp.result_type(v)), row0)

    a0 = float(alpha[0])

    def carry0(p, block):
        est = (estimator.init, rows0) if block else estimator.init
        return (law.init(NEW, a0, a0), PlantState(jnp.asarray(a0), jnp.asarray(0.0)), jnp.asarray(a0),
                pack(p), jnp.asarray(0, dtype=jnp.int32), est, jnp.asarray(a0))

    per_step = throttle_task(law, ls, estimator)(noise)
    in_blocks = throttle_task(law, ls, estimator, block=True)(noise)
    after = close_task_block(law, estimator)

    def run_per_step(p):
        return jax.lax.scan(per_step, carry0(p, False), alpha)[1]

    def run_blocks(p):
        def block(c, a):
            c, th = jax.lax.scan(in_blocks, c, a)
            return after(c), th
        c, th = jax.lax.scan(block, carry0(p, True), alpha.reshape(n_blocks, B))
        return c[-2][0].published, th.reshape(-1)

    ref = np.asarray(jax.jit(jax.vmap(run_per_step))(PLANTS))
    published, got = jax.jit(jax.vmap(run_blocks))(PLANTS)
    np.testing.assert_allclose(np.asarray(got), ref, rtol=0, atol=1e-9)
    assert not np.allclose(np.asarray(published), np.asarray(estimator.init.published), rtol=1e-6)
