"""The online estimator inside the closed loop (issue 12 point 1): the figures a controller holds
after one whole WLTC with adaptation on, on ten seeded fleet throttles for each of two seeds.

References: each member's true parameters, and the same estimator replayed open loop on the very
(u, y) the closed loop logged (the estimator in the loop is no different from the one on a log:
no coupling the replay would not see).  The drive: the fleet benchmark's WLTC 3b reference, its
noise streams, the benchmark kernel's exact plant and default sensor chain (two potentiometers,
ADS1115 quantisation and seeded noise, the 1.2 ms sample age passed to the estimator), the
adaptive PID from `new` (benchmarks.loop.fleet, as `throttle-bench fleet` runs it).
"""

import numpy as np
import pytest

from benchmarks.loop.closed_loop import LoopInputs, LoopSettings, run_loops
from benchmarks.loop.fleet import FleetConfig, build_law, cycle_noise, references, targets
from identification.online import FIGURES
from identification.online_jax import jax_adaptation
from mpc_throttle._jax import jax, jnp
from mpc_throttle.model.fleet import sample_fleet
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.presets import preset

pytestmark = pytest.mark.slow

DT = 0.002
NEW = preset("new")
N_MEMBERS = 10
SEEDS = (1, 2)
#: the figures one WLTC identifies (the lower spring's are not: test_unidentified_figures_keep_the_prior)
WELL = ("J_K", "K_fv_K", "T_c_K", "m_lh_plus_K", "k_plus_K")


@pytest.fixture(scope="module")
def drive():
    """Both seeds' fleets in one vmapped run (lanes: seed-major, then member)."""
    cfg = FleetConfig(n=N_MEMBERS, controllers=("pid",))
    ls = LoopSettings(dt=DT)
    n = (references(cfg)["wltc3b"].size // ls.chunk) * ls.chunk  # whole chunks: no padded periods
    r, tg = references(cfg)["wltc3b"][:n], targets(cfg)["wltc3b"][:n]
    members, noise = [], []
    for seed in SEEDS:
        members += sample_fleet(N_MEMBERS, seed).members
        noise += [cycle_noise(seed, m, 0, r.size) for m in range(N_MEMBERS)]
    lanes = len(members)
    plants = ThrottleParams.stack(members)
    est = jax_adaptation(NEW, DT, sensor_age_s=ls.sample_age_s)
    res = run_loops(build_law("pid", NEW, DT, adapt=True), NEW, plants, plants,
                    LoopInputs(np.stack([r] * lanes), 0.0, np.stack(noise), np.stack([tg] * lanes)), ls, est)
    return members, est, res


def _held(res, i):
    return ThrottleParams(**{k: float(v[i]) for k, v in res.law_state.params.as_dict().items()})


def test_held_figures_match_the_truth_on_the_fleet(drive):
    """J/K, K_fv/K, T_c/K, m_lh+/K, k+/K held by the adaptive PID within 5 % of the truth on ≥ 90 %
    of each seed's fleet: no drift in closed loop (before the estimator's rewrite K_fv/K ended
    39 % low and J/K 11 % high).  The upper edge is reported, not asserted: within 0.2° on 17 of
    these 20 members (docs/identification.md), short of issue 12's 90 %."""
    members, _, res = drive
    ok = []
    for i, truth in enumerate(members):
        held, t = _held(res, i).normalised(), truth.normalised()
        rel = [abs(float(getattr(held, f)) / float(getattr(t, f)) - 1.0) for f in WELL]
        ok.append(max(rel) <= 0.05)
    for k in range(len(SEEDS)):
        assert np.mean(ok[k * N_MEMBERS:(k + 1) * N_MEMBERS]) >= 0.9, ok


def test_closed_loop_estimator_is_the_open_loop_replay(drive):
    """The estimator's end state in the loop = the estimator run open loop on the logged (u, y)."""
    _, est, res = drive
    B = est.period
    n = (res.u.shape[1] // B) * B

    def lane(u, y):
        def block(e, x):
            e, rows = jax.lax.scan(lambda ee, xx: est.sample(ee, xx[0], xx[1]), e, x)
            return est.close(e, rows)[0], None
        return jax.lax.scan(block, est.init, (u.reshape(-1, B), y.reshape(-1, B)))[0]

    assert n == res.u.shape[1]
    end = jax.jit(jax.vmap(lane))(jnp.asarray(res.u), jnp.asarray(res.y))
    for name in ("q", "published", "R", "G"):
        np.testing.assert_allclose(np.asarray(getattr(end, name)), np.asarray(getattr(res.est_state, name)),
                                   rtol=1e-9, atol=1e-12, err_msg=name)


def test_unidentified_figures_keep_the_prior(drive):
    """What the drive does not identify is not published: the held value is the prior's (to the
    round-off of the conversion through K); the lower edge and m_lh−/K count as identified
    together, and only with k−/K."""
    from identification import online as core

    members, est, res = drive
    c = est.constants
    for i in range(len(members)):
        st = jax.tree.map(lambda a, i=i: np.asarray(a[i]), res.est_state)
        ident = np.asarray(core.identified(c, st, np))
        held = np.asarray(_held(res, i).to_vector(FIGURES))
        prior = np.asarray(NEW.to_vector(FIGURES))
        np.testing.assert_allclose(held[~ident], prior[~ident], rtol=1e-12)  # through K and back
        assert ident[7] == ident[3] and (not ident[7] or ident[5])
