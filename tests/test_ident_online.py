"""The online estimator (whole identifiable set, limp-home edges included): NumPy form, behaviour.

References: the true parameters of simulated throttles (closed loop through the limp-home band on
the exact plant with seeded sensor noise), the NumPy form against the JAX form sample for sample,
the block form against the per-step form, and the module's stated invariants (a refused row, a
gap or an hour at rest changes nothing).
"""

import math

import numpy as np
import pytest

from identification import online as core
from identification.experiment import simulate_closed_loop, wltc_like_reference
from identification.online import FIGURES, OnlineError, OnlineEstimator, OnlineSettings
from identification.online_jax import OnlineJaxError, jax_adaptation, online_estimator
from identification.regressors import Kernel
from mpc_throttle._jax import jax, jnp
from mpc_throttle.control.base import Estimator
from mpc_throttle.model.fleet import sample_fleet
from mpc_throttle.model.presets import preset

DT = 0.002
NEW = preset("new")
S0 = OnlineSettings(sensor_age_s=0.0)  # the experiment's closed loop samples the angle at the instant


def _shifted(p, dlh_deg=-0.8, width=0.85):
    """A throttle unlike the prior: band shifted down and narrower, springs and friction changed."""
    lo = p.theta_lh_minus + math.radians(dlh_deg)
    hi = lo + width * (p.theta_lh_plus - p.theta_lh_minus)
    return p.replace(theta_lh_minus=lo, theta_lh_plus=hi, J=1.15 * p.J, K_fv=1.15 * p.K_fv, T_c=1.2 * p.T_c,
                     m_lh_plus=1.1 * p.m_lh_plus, k_plus=0.9 * p.k_plus)


def _log(truth, seconds, seed):
    """Closed loop on a WLTC-like reference that dips through the limp-home band to idle."""
    r = wltc_like_reference(seconds, DT, seed=seed, lo_deg=4.0, hi_deg=35.0)
    return simulate_closed_loop(truth, r, DT, seed=100 + seed, prior=NEW)


@pytest.fixture(scope="module")
def logs():
    return {seed: (_shifted(NEW), _log(_shifted(NEW), 120.0, seed)) for seed in (1, 2)}


def _run_jax(est, u, y):
    def body(e, x):
        e, _, pub = est.step(e, x[0], x[1])
        return e, pub
    return jax.jit(lambda a, b: jax.lax.scan(body, est.init, (a, b)))(jnp.asarray(u), jnp.asarray(y))


def test_shifted_duty_kernel_is_the_kernel_at_zero_age():
    ker = Kernel.make(6, DT)
    wu = core.shifted_duty_weights(6, DT, 0.0)
    # the same weights; this one also integrates the kernel's last sliver of support (the duty held
    # from one sample before the window, lag ∈ (M·dt, (M+1)·dt]), which Kernel.wu leaves out
    np.testing.assert_allclose(wu[1:] / wu[1:].sum(), ker.wu, rtol=1e-12)
    assert 0 < wu[0] < 2e-4
    # an age shifts weight onto the earlier duty; the weights stay a unit-sum average
    wa = core.shifted_duty_weights(6, DT, 0.0012)
    assert wa[0] > 0 and wa.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("seed", [1, 2])
def test_learns_the_figures_of_a_throttle_unlike_its_prior(logs, seed):
    """J/K, K_fv/K, T_c/K, m_lh+/K and k+/K within 5 % after 2 min, from a prior 15–20 % off; the
    excitation monitor calls them identified.  (The limp-home edges are estimated too, but not yet
    reliably: see docs/identification.md.)"""
    truth, log = logs[seed]
    est = online_estimator(NEW, S0)
    fin, _ = _run_jax(est, log.u_pct, log.theta_rad)
    q = np.asarray(core.estimate(est.constants, fin))
    t = truth.to_vector(FIGURES)
    prior = NEW.to_vector(FIGURES)
    upper = [0, 1, 2, 4, 6]
    assert np.all(np.abs(prior[upper] / t[upper] - 1) > 0.08)
    np.testing.assert_array_less(np.abs(q[upper] / t[upper] - 1), 0.05)
    var = np.diag(np.linalg.inv(np.asarray(fin.R)))
    assert (var < S0.identified_ratio * est.constants.P0diag)[upper].all()


def test_numpy_and_jax_agree_sample_for_sample(logs):
    truth, log = logs[2]
    n = 15000
    u, y = log.u_pct[:n], log.theta_rad[:n]
    np_est = OnlineEstimator(NEW, S0)
    est = online_estimator(NEW, S0)
    step = jax.jit(est.step)
    st = est.init
    for k in range(n):
        out = np_est.update(float(u[k]), float(y[k]))
        st, params, pub = step(st, u[k], y[k])
        assert bool(pub) == (out is not None), k
        if k % 500 == 0 or out is not None:
            np.testing.assert_allclose(np.asarray(st.q), np_est.state.q, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(np.asarray(st.published), np_est.state.published, rtol=1e-9, atol=1e-12)
    assert int(st.rows) == np_est.rows > 1000
    assert int(np.sum(np_est.state.recentred)) >= 1  # a kink search moved an edge in both forms
    np.testing.assert_array_equal(np.asarray(st.recentred), np_est.state.recentred)
    np.testing.assert_allclose(np.asarray(st.R), np_est.state.R, rtol=1e-8)


def test_block_form_gives_the_per_step_numbers(logs):
    _, log = logs[2]
    est = online_estimator(NEW, S0)
    B = est.period
    n = (len(log.u_pct) // B) * B
    u, y = jnp.asarray(log.u_pct[:n]), jnp.asarray(log.theta_rad[:n])
    ref, pubs_ref = _run_jax(est, u, y)

    def block(e, x):
        e, rows = jax.lax.scan(lambda ee, xx: est.sample(ee, xx[0], xx[1]), e, x)
        e, _, pub = est.close(e, rows)
        return e, pub

    got, pubs = jax.jit(lambda a, b: jax.lax.scan(block, est.init, (a.reshape(-1, B), b.reshape(-1, B))))(u, y)
    np.testing.assert_array_equal(np.asarray(pubs), np.asarray(pubs_ref).reshape(-1, B)[:, -1])
    for name in ("q", "published", "R", "log_s"):
        np.testing.assert_allclose(np.asarray(getattr(got, name)), np.asarray(getattr(ref, name)), rtol=1e-9,
                                   atol=1e-12, err_msg=name)
    assert int(got.rows) == int(ref.rows) and int(got.rejected) == int(ref.rejected)


def test_an_hour_at_rest_changes_nothing():
    """A plate held still for an hour (noise only): no rows, the estimate and R stay put."""
    est = online_estimator(NEW, S0)
    n = int(3600.0 / DT)
    rng = np.random.default_rng(3)
    y = 0.3 + math.radians(0.004) * rng.standard_normal(n)
    u = np.full(n, 20.0)
    fin, pubs = _run_jax(est, u, y)
    assert int(fin.rows) == 0 and not np.asarray(pubs).any()
    np.testing.assert_array_equal(np.asarray(fin.q), np.asarray(est.init.q))
    np.testing.assert_array_equal(np.asarray(fin.R), np.asarray(est.init.R))


def _published_after(est, u, y):
    fin, _ = _run_jax(est, u, y)
    return np.asarray(fin.published), fin


@pytest.mark.parametrize("seed", [1, 2])
def test_noise_burst_and_held_dropout_do_not_move_the_estimate(logs, seed):
    """0.1° RMS noise for 2 s, or the angle held for 5 s, in the middle of the drive: J/K and the
    figures of the upper spring move < 5 % against the clean run."""
    _, log = logs[seed]
    est = online_estimator(NEW, S0)
    u, y = log.u_pct, log.theta_rad
    k0 = len(y) // 2
    clean, _ = _published_after(est, u, y)
    burst = y.copy()
    burst[k0:k0 + 1000] += math.radians(0.1) * np.random.default_rng(seed).standard_normal(1000)
    held = y.copy()
    held[k0:k0 + 2500] = y[k0 - 1]
    for corrupted in (burst, held):
        got, fin = _published_after(est, u, corrupted)
        assert abs(got[0] / clean[0] - 1) < 0.05
        upper = [0, 1, 2, 4, 6]
        np.testing.assert_array_less(np.abs(got[upper] / clean[upper] - 1), 0.05)


def test_a_gap_restarts_the_buffer_and_moves_nothing(logs):
    _, log = logs[1]
    est = OnlineEstimator(NEW, S0)
    for k in range(3000):
        est.update(float(log.u_pct[k]), float(log.theta_rad[k]))
    before = est.state.q.copy(), est.rows
    est.update(float("nan"), 0.2)
    assert est.state.count == 0 and est.state.gaps == 1
    for k in range(3000, 3000 + est.constants.nbuf - 1):
        est.update(float(log.u_pct[k]), float(log.theta_rad[k]))
    np.testing.assert_array_equal(est.state.q, before[0])
    assert est.rows == before[1]


def test_vmaps_over_a_fleet():
    """One estimator, a batch of throttles' logs under vmap: each lane as when run alone."""
    fleet = sample_fleet(3, 4)
    logs = [_log(p, 10.0, seed=i) for i, p in enumerate(fleet.members)]
    U = np.stack([lg.u_pct for lg in logs])
    Y = np.stack([lg.theta_rad for lg in logs])
    est = online_estimator(NEW, S0)

    def run(us, ys):
        return jax.lax.scan(lambda e, x: est.step(e, x[0], x[1])[::2], est.init, (us, ys))[0].q

    batched = np.asarray(jax.jit(jax.vmap(run))(jnp.asarray(U), jnp.asarray(Y)))
    for i in range(3):
        np.testing.assert_allclose(batched[i], np.asarray(jax.jit(run)(U[i], Y[i])), rtol=1e-10)


def test_is_an_estimator_and_publishes_throttle_params():
    est = jax_adaptation(NEW, DT, S0)
    assert isinstance(est, Estimator)
    _, params, pub = est.step(est.init, jnp.asarray(10.0), jnp.asarray(0.3))
    assert not bool(pub) and float(params.K) == NEW.K


def test_bad_input_is_a_clear_error():
    with pytest.raises(OnlineError, match="invalid online settings"):
        OnlineSettings(forgetting=1.5)
    with pytest.raises(OnlineError, match="invalid online settings"):
        OnlineSettings(sensor_age_s=-0.001)
    with pytest.raises(OnlineError, match="exceeds"):
        OnlineEstimator(NEW, OnlineSettings(sensor_age_s=0.0045))
    with pytest.raises(OnlineJaxError, match="settings.dt"):
        jax_adaptation(NEW, 0.001, OnlineSettings(dt=0.002))
    with pytest.raises(OnlineError, match="batch"):
        OnlineEstimator(sample_fleet(2, 0).stacked)


def _synthetic_coverage(rho: float, seeds: int = 40, blocks: int = 60, B: int = 250):
    """Rows of (R1) with the plate in the upper spring region, the truth's output plus noise that is
    white (rho = 0) or AR(1) with coefficient rho, the regressors slowly varying (AR(1), 0.95) as in
    driving.  Returns (|error| / sandwich std, |error| / sqrt(diag R⁻¹)) of J/K, K_fv/K, T_c/K."""
    c = core.build_constants(NEW, OnlineSettings(innovation_gate=1e9))
    q_true = jnp.asarray(c.q0)
    W = c.W

    def lane(key):
        k1, k2 = jax.random.split(key)
        zs = jax.random.normal(k1, (blocks * B, 4))
        es = 0.3 * jax.random.normal(k2, (blocks * B,))

        def gen(carry, x):
            x1, x2, th, e = carry
            z, ez = x
            x1 = 0.95 * x1 + math.sqrt(1 - 0.95**2) * z[0]
            x2 = 0.95 * x2 + math.sqrt(1 - 0.95**2) * z[1]
            th = jnp.clip(th + 0.01 * z[2], 0.4, 1.2)
            e = rho * e + math.sqrt(1 - rho**2) * ez
            return (x1, x2, th, e), (x1, x2, th, jnp.sign(z[3]), e)

        _, (x1, x2, th, sg, e) = jax.lax.scan(gen, (0.0, 0.0, 0.8, 0.0), (zs, es))

        def one(st, x):
            a2, a1, t, s_, ee = x
            w = t + 0.002 * jnp.linspace(-1.0, 1.0, W)
            row = core.Row(w, 300.0 * a2, 3.0 * a1, s_, 0.0, jnp.asarray(True))
            h, _ = core.linearise(c, row, q_true, jnp)
            return core.update_row(c, st, row._replace(y=h + ee), jnp), None

        def block(st, xb):
            st, _ = jax.lax.scan(one, st, xb)
            st, _ = core.close_block(c, st, jnp)
            return st, None

        xs = tuple(a.reshape(blocks, B) for a in (x1, x2, th, sg, e))
        st, _ = jax.lax.scan(block, core.init_state(c, jnp), xs)
        err = jnp.abs(st.q[:3] - q_true[:3])
        return err / core.std(c, st, jnp)[:3], err / jnp.sqrt(jnp.diag(jnp.linalg.inv(st.R)))[:3]

    keys = jax.random.split(jax.random.PRNGKey(7), seeds)
    z_s, z_r = jax.jit(jax.vmap(lane))(keys)
    return np.asarray(z_s), np.asarray(z_r)


def test_sandwich_std_covers_the_truth_with_correlated_row_errors():
    """Over 40 seeded runs (120 draws: J/K, K_fv/K, T_c/K) the truth lies within ±2 std in ≥ 85 %
    of cases with white row errors; with AR(1) errors of coefficient 0.9 on slowly varying
    regressors in ≥ 75 % (measured 81 %: the batch means miss the correlation across block
    boundaries), where sqrt(diag R⁻¹) alone covers < 50 % (measured 27 %: the failure the sandwich
    corrects; with white errors too R⁻¹ is small, by the rows taken in while the measured scale was
    still at its start, the sensor's noise)."""
    z_s, _ = _synthetic_coverage(0.0)
    assert np.mean(z_s <= 2.0) >= 0.85
    z_s, z_r = _synthetic_coverage(0.9)
    assert np.mean(z_s <= 2.0) >= 0.75
    assert np.mean(z_r <= 2.0) < 0.5


def _ramp_rows(c, truth, low_deg=2.0, high_deg=18.0, rate_deg_s=5.0, passes=2, seed=0):
    """The rows of a drive above the band (ramps between 20° and 40° at 20–80 °/s), then slow ramps
    through both limp-home edges (the key-off check's motion): windows of the ramps, their
    filtered derivatives, and the duty the truth's row model (R1) gives plus noise at the rows'
    measured scale (0.07 %, docs/identification.md) with 1 % of gross outliers."""
    rng = np.random.default_rng(seed)
    path = []
    for rate in (20.0, 40.0, 80.0, 30.0, 60.0):
        up = np.arange(math.radians(20.0), math.radians(40.0), math.radians(rate) * DT)
        path += [up, up[::-1]]
    step = math.radians(rate_deg_s) * DT
    for _ in range(passes):
        up = np.arange(math.radians(low_deg), math.radians(high_deg), step)
        path += [up, up[::-1]]
    q_true = np.asarray(truth.to_vector(FIGURES))
    rows = []
    for leg in path:
        for k in range(leg.size - c.W):
            w = leg[k:k + c.W]
            row = core.Row(w, c.w2 @ w, c.w1 @ w, float(np.sign(w[-1] - w[0])), 0.0, True)
            h, _ = core.linearise(c, row, q_true, np)
            e = 0.07 * rng.standard_normal() + (rng.random() < 0.01) * 5.0 * rng.standard_normal()
            rows.append(row._replace(y=float(h + e)))
    return rows


def _feed(c, rows, search=True):
    """The rows through the NumPy form as OnlineEstimator feeds them (the search and the offer at
    each publication instant)."""
    st = core.init_state(c, np)
    for k, row in enumerate(rows):
        st = core.update_row(c, st, row, np)
        if (k + 1) % c.publish_every == 0:
            if search and np.any(core.search_due(c, st, np)):
                st = core.kink_search(c, st, np)
            st, _ = core.close_block(c, core.judged(c, st, np), np)
    return st


@pytest.mark.parametrize("seed", [5, 6])
def test_kink_search_finds_edges_the_recursion_cannot_reach(seed):
    """Fleet throttles whose limp-home edges lie 0.3–1.5° from the prior's, seen through a drive above
    the band and then slow ramps:
    with the kink search both edges end within issue 12's 0.2° (measured ≤ 0.11°) and the torques at them,
    m±/K, within 5 %, on every member whose edges the recursion alone leaves > 0.2° off (at least
    one per seed: what the search is for).  The slopes k±/K are not asserted here: ramps at one
    speed make K_fv/K·θ' and T_c/K·sign(θ') collinear, and the slopes share their error (the
    closed-loop drive, bench_online, measures them)."""
    c = core.build_constants(NEW, S0)
    lost = 0
    for i, truth in enumerate(sample_fleet(3, seed).members):
        t = np.asarray(truth.to_vector(FIGURES))
        rows = _ramp_rows(c, truth, seed=10 * seed + i)
        plain = np.asarray(core.estimate(c, _feed(c, rows, search=False)))
        if np.max(np.abs(np.degrees(plain[7:] - t[7:]))) <= 0.2:
            continue
        lost += 1
        st = _feed(c, rows)
        q = np.asarray(core.estimate(c, st))
        assert int(np.sum(st.recentred)) >= 1
        np.testing.assert_array_less(np.abs(np.degrees(q[7:] - t[7:])), 0.2)
        np.testing.assert_array_less(np.abs(q[3:5] / t[3:5] - 1.0), 0.05)
    assert lost >= 1
