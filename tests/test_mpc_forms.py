"""The one QP, every form: online OSQP, explicit law, JAX, generated C and cvxpy agree on seeded points.

Also the formulation itself (the condensed QP against the problem written out with states in
cvxpy) and the preview of the shaped reference (forces by table = the direct sum; a ramp is
tracked closer with the preview than without, and the end of the ramp is not overshot).
"""

import math
from dataclasses import replace

import numpy as np
import pytest
from mpc_reference import cvxpy_condensed, cvxpy_uncondensed, daqp_solve, seeded_points

from mpc_throttle._jax import jax, jnp
from mpc_throttle.codegen.build import gcc_available
from mpc_throttle.control.compensation import PY
from mpc_throttle.control.mpc import (
    MPC,
    N_BASE,
    P_R,
    ExplicitMPC,
    ExplicitSettings,
    MPCSettings,
    OSQPSolver,
    build_qp,
    cached_explicit,
    evaluate,
    evaluate_jax,
    hull_index,
    jax_table,
    kink_index,
    preview_forces,
    preview_forces_dense,
    preview_map,
)
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset

TIGHT = MPCSettings(eps_abs=1e-9, eps_rel=1e-9)
#: the online law's QP with the target: the no-overshoot hull's bounds (a⁻, a⁺) and the kink
#: offsets κ as parameters, the hull at every step, the weights at the settle band's scale
TIGHT_HULL = TIGHT.with_target()


@pytest.mark.parametrize("name", ["new", "cold"])
def test_preview_forces_by_table_equal_the_direct_sum(name):
    s = MPCSettings()
    form = build_qp(preset(name), s)
    step = s.preview_rate * s.dt
    k = np.arange(1, s.horizon + 2)
    deltas = np.concatenate([np.linspace(-0.5, 0.5, 401), step * k, -step * k, step * k + 1e-12, [0.0]])
    pm_py, pm_np, pm_j = (preview_map(form.preview, s, xp) for xp in (PY, np, jnp))
    for d in deltas:
        ref = np.array(preview_forces_dense(form.preview, step, float(d), np))
        np.testing.assert_allclose(preview_forces(pm_py, float(d), PY), ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(preview_forces(pm_np, float(d), np), ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.array(preview_forces(pm_j, jnp.asarray(d), jnp)), ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name,preview,hull", [("new", True, True), ("aged_350k", True, True), ("new", False, True),
                                               ("new", True, False), ("cold", True, "target")])
def test_condensed_qp_is_the_mpc_problem_written_out_with_states(name, preview, hull):
    """build_qp (condensing, move blocking, preview forces, soft limits, no-overshoot hull, kink
    offsets) = the problem with states."""
    p = preset(name)
    s = MPCSettings(preview=preview).with_target() if hull == "target" else MPCSettings(preview=preview,
                                                                                          no_overshoot=hull)
    form = build_qp(p, s)
    ref = cvxpy_uncondensed(p, s, form.phi, form.gamma)
    P, targets = seeded_points(p, s, form, 60, seed=41)  # 5 variants: 300 Clarabel solves
    n_k = len(s.blocks) - 1 if s.kink_offsets else 0
    worst = 0.0
    for pv, t in zip(P, targets, strict=True):
        z = daqp_solve(form, pv)
        w0, _slack = ref(*pv[:N_BASE], t, pv[len(pv) - n_k:] if n_k else ())
        worst = max(worst, abs(z[0] - w0))
    assert worst < 1e-4  # Clarabel's tolerance (interior point, ≈ 1e-5 % inside an active bound)


@pytest.fixture(scope="module")
def forms_new(tmp_path_factory):
    """The QP for `new`, its explicit law and (with gcc) the generated OSQP and explicit C."""
    p = preset("new")
    form = build_qp(p, TIGHT)
    law = cached_explicit(p)
    c_osqp = c_emp = None
    if gcc_available():
        from mpc_throttle.codegen.explicit_c import ExplicitC, build_explicit_c
        from mpc_throttle.codegen.osqp_c import OSQPC, build_osqp, generate_osqp

        folder = tmp_path_factory.mktemp("forms")
        generate_osqp(form, folder / "osqp", settings=TIGHT)
        c_osqp = OSQPC(build_osqp(folder / "osqp"))
        c_emp = ExplicitC(build_explicit_c(law, folder / "empc"))
    return p, form, law, c_osqp, c_emp


def test_every_form_solves_the_same_qp_on_1000_seeded_points(forms_new):
    p, form, law, c_osqp, c_emp = forms_new
    assert np.allclose(build_qp(p, ExplicitSettings().mpc).H, form.H)  # the table's QP is this QP
    P, _ = seeded_points(p, TIGHT, form, 1000, seed=42)
    exact = np.array([daqp_solve(form, pv)[0] for pv in P])  # the tight active-set reference

    w_exp = np.array([evaluate(law, pv)[0] for pv in P])
    np.testing.assert_allclose(w_exp, exact, rtol=0, atol=1e-8)

    jt = jax_table(law)
    w_jax, _ = jax.vmap(lambda pv: evaluate_jax(jt, pv, jnp.asarray(0, dtype=jnp.int32)))(jnp.asarray(P))
    np.testing.assert_allclose(np.asarray(w_jax), exact, rtol=0, atol=1e-8)

    osqp = OSQPSolver(form, TIGHT)
    w_osqp = np.array([osqp.solve(pv)[0][0] for pv in P])
    np.testing.assert_allclose(w_osqp, exact, rtol=0, atol=1e-5)  # ADMM + polish at eps 1e-9

    if c_osqp is not None:
        w_c = np.array([c_osqp.solve(pv)[0][0] for pv in P])
        np.testing.assert_allclose(w_c, exact, rtol=0, atol=1e-5)
        w_ce = np.array([c_emp.evaluate(pv)[0] for pv in P])
        np.testing.assert_allclose(w_ce, exact, rtol=0, atol=1e-8)

    # cvxpy (Clarabel, an interior-point method) to its tolerance: the same optimal cost to its
    # duality-gap tolerance, and so nearly the same u (a flat cost along an active bound leaves
    # the interior point up to ~1e-5 relative away from the vertex)
    cvx = cvxpy_condensed(form)

    def cost(z, pv):
        return 0.5 * z @ form.H @ z + (form.F @ pv + form.f) @ z

    for pv in P:
        z_c, z_d = cvx(pv), daqp_solve(form, pv)
        j_c, j_d = cost(z_c, pv), cost(z_d, pv)
        assert abs(j_c - j_d) <= 1e-9 * (1.0 + abs(j_d)), (j_c, j_d)
        assert abs(z_c[0] - z_d[0]) <= 1e-2  # % duty: its u is the cost gap seen through a flat direction


def test_online_forms_solve_the_qp_with_the_target_on_1000_seeded_points(forms_new, tmp_path):
    """The online law's QP with the target (the no-overshoot hull's bounds a± and the kink
    offsets κ as parameters): OSQP (with its active-set rescue) and the generated OSQP C against
    DAQP wherever they report solved (≥ 98 % of the points for the C: on these random states the
    hull often cannot be kept, and ADMM at 1e-9 with the slack active exceeds its cap on a few; the
    law falls back there).  Its slice a± = the soft limits, κ = 0 is the QP of the same weights
    with the angle limits at the same steps, without hull or kink."""
    p, *_ = forms_new
    form = build_qp(p, TIGHT_HULL)
    P, _ = seeded_points(p, TIGHT_HULL, form, 1000, seed=43)
    exact = np.array([daqp_solve(form, pv)[0] for pv in P])
    osqp = OSQPSolver(form, TIGHT_HULL)
    sol = [osqp.solve(pv) for pv in P]
    ok = np.array([o for _, o in sol])
    assert ok.all()
    z_o = np.array([z for z, _ in sol])
    dw = np.abs(z_o[:, 0] - exact)
    # ADMM stops on its residuals at 1e-9: on the few points where polishing fails and the cost is
    # nearly flat along an active bound, u slides (≤ 1e-3 %) at the same optimal cost (≤ 1e-6)
    assert np.mean(dw <= 1e-5) >= 0.99 and dw.max() <= 1e-3, np.sort(dw)[-5:]
    for i in np.nonzero(dw > 1e-5)[0]:
        z_d, pv = daqp_solve(form, P[i]), P[i]
        j_o, j_d = (0.5 * z @ form.H @ z + (form.F @ pv + form.f) @ z for z in (z_o[i], z_d))
        assert j_o - j_d <= 1e-6 * (1.0 + abs(j_d)), (j_o, j_d)
    if gcc_available():
        from mpc_throttle.codegen.osqp_c import OSQPC, build_osqp, generate_osqp

        generate_osqp(form, tmp_path / "osqp", settings=TIGHT_HULL)
        c_osqp = OSQPC(build_osqp(tmp_path / "osqp"))
        sol_c = [c_osqp.solve(pv) for pv in P]
        ok_c = np.array([st == 1 for _, st in sol_c])
        assert ok_c.mean() >= 0.98
        np.testing.assert_allclose(np.array([z[0] for z, _ in sol_c])[ok_c], exact[ok_c], rtol=0, atol=1e-5)
    # the slice: a⁻ = θ_min + m − r, a⁺ = θ_max − m − r, κ = 0 is the QP without hull and kink
    plain = replace(TIGHT_HULL, no_overshoot=False, kink_offsets=False,
                    angle_steps=TIGHT_HULL.constrained_steps)
    form_slice = build_qp(p, plain)
    i_h = hull_index(TIGHT_HULL)
    r = P[:, P_R]
    wide = P.copy()
    wide[:, i_h] = p.theta_min + TIGHT_HULL.angle_margin - r
    wide[:, i_h + 1] = p.theta_max - TIGHT_HULL.angle_margin - r
    wide[:, kink_index(TIGHT_HULL):] = 0.0
    np.testing.assert_allclose([daqp_solve(form, pv)[0] for pv in wide],
                               [daqp_solve(form_slice, pv)[0] for pv in P[:, :i_h]], rtol=0, atol=1e-8)
    # and the hull binds: on the points whose plan leaves it, the hull's solution differs
    assert np.mean(np.abs(exact - np.array([daqp_solve(form_slice, pv)[0] for pv in P[:, :i_h]])) > 1e-3) > 0.02


def _ramp_run(law, p, preview: bool, a0: float, a1: float, n: int = 300):
    """A step of the target α from a0 to a1 [rad] through the 400 °/s setpoint limit; returns
    (θ [rad], shaped r [rad]) of every period."""
    s = law.settings if isinstance(law, MPC) else law.settings.mpc
    step = s.preview_rate * s.dt
    y, om = a0, 0.0
    st = law.init(p, y, y)
    r = a0
    th, rs = [], []
    for k in range(n):
        alpha = a0 if k < 10 else a1
        r = r + min(max(alpha - r, -step), step)
        st, u = law.step(st, r, y, alpha if preview else None)
        th.append(y)
        rs.append(r)
        y, om = step_py(p, y, om, u)
    return np.array(th), np.array(rs)


@pytest.mark.parametrize("a0,a1", [(10.0, 60.0), (70.0, 25.0), (12.0, 14.0)])
def test_preview_tracks_the_shaped_ramp_closer_without_overshooting_its_end(a0, a1):
    p = preset("new")
    law = MPC()
    a0, a1 = math.radians(a0), math.radians(a1)
    th_p, r = _ramp_run(law, p, True, a0, a1)
    th_n, _ = _ramp_run(law, p, False, a0, a1)
    rms_p, rms_n = (float(np.sqrt(np.mean((t - r) ** 2))) for t in (th_p, th_n))
    assert rms_p < rms_n, (math.degrees(rms_p), math.degrees(rms_n))
    if abs(a1 - a0) > MPC().settings.preview_rate * MPC().settings.dt * MPC().settings.horizon:
        # a ramp longer than the horizon: without the preview the plate lags the whole ramp
        assert rms_p < 0.5 * rms_n, (math.degrees(rms_p), math.degrees(rms_n))
    beyond = np.sign(a1 - a0) * (th_p - a1)
    # the end of a 400 °/s ramp is not overshot by more than the step suite's bound (measured:
    # ≤ 0.12° at the end of the long ramps, friction and the 2 ms sampling against 7 rad/s)
    assert math.degrees(beyond.max()) <= 0.2


def test_explicit_law_with_preview_runs_the_same_loop_as_online_osqp(forms_new):
    p, _form, law, *_ = forms_new
    a0, a1 = math.radians(15.0), math.radians(70.0)
    th_o, _ = _ramp_run(MPC(TIGHT, with_target=False), p, True, a0, a1, 150)  # the table's QP
    th_e, _ = _ramp_run(_Explicit(law), p, True, a0, a1, 150)
    np.testing.assert_allclose(th_e, th_o, rtol=0, atol=1e-7)


class _Explicit(ExplicitMPC):
    """ExplicitMPC on a given table (init without the memoised build)."""

    def __init__(self, table):
        super().__init__()
        object.__setattr__(self, "_table", table)

    def init(self, params, y0, r0, table=None):
        return super().init(params, y0, r0, table=self._table)


def test_the_controller_runner_passes_the_target_to_the_law():
    from mpc_throttle.control.base import ControllerRunner

    p = preset("new")
    law = MPC()
    runner = ControllerRunner(law, p, 0.3)
    st = law.init(p, 0.3, 0.3)
    for r, y, a in ((0.3, 0.3, None), (0.31, 0.3, 0.8), (0.32, 0.301, 0.8)):
        st, u = law.step(st, r, y, a)
        assert runner.update(r, y, target=a) == pytest.approx(u, abs=1e-12)
    st2 = law.init(p, 0.3, 0.3)
    assert law.step(st2, 0.31, 0.3, 0.8)[1] != pytest.approx(law.step(st2, 0.31, 0.3)[1])  # it matters
