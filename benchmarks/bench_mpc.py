"""MPC compute figures: per-step solve time of every MPC form, regions, JAX closed loop over WLTC.

Run:  python -m benchmarks.bench_mpc [--seconds 20] [--cycle wltc3b] [--skip-jax] [--set no_overshoot=True]

1. A closed loop (MPC on the exact plant, preset ``new``) follows the first ``--seconds`` of the
   cycle's throttle reference α_ref at 500 Hz; the QP parameters p of every period are recorded.
2. Each form solves that same sequence of QPs in order (so warm starts and region hints behave as
   in the loop), timed per call with ``perf_counter_ns``: online OSQP from Python, the generated
   OSQP C through ctypes, the explicit law in NumPy and in C through ctypes.  Median and p99 [µs].
3. The explicit law in JAX closes the loop with the exact JAX plant over the whole cycle under
   ``jit`` + ``lax.scan``: the wall time after compilation and the real-time factor.

The figures are for this machine; rerun on the Pi for the target's (``-mcpu=cortex-a53`` for gcc).
"""

from __future__ import annotations

import argparse
import ast
import math
import tempfile
import time

import numpy as np

from benchmarks.vehicle.reference import reference_trace
from mpc_throttle.codegen.casadi_c import CasadiPrep, build_prep
from mpc_throttle.codegen.explicit_c import ExplicitC, build_explicit_c
from mpc_throttle.codegen.loop import explicit_c_step, full_c_step, with_generated_osqp
from mpc_throttle.codegen.osqp_c import OSQPC, build_osqp, generate_osqp
from mpc_throttle.control.compensation import PY
from mpc_throttle.control.mpc import (
    MPC,
    P_R,
    ExplicitMPC,
    ExplicitSettings,
    MPCError,
    MPCSettings,
    OSQPSolver,
    build_explicit,
    clip_reference,
    evaluate,
    kink_offsets,
    observe,
    step_parameter,
)
from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S, shape_reference
from mpc_throttle.model.plant_py import step_py
from mpc_throttle.model.presets import preset
from mpc_throttle.model.timing import CONTROL_PERIOD_S, CONTROL_RATE_HZ


def _stats(ns: list[int]) -> str:
    a = np.asarray(ns, dtype=float) / 1e3
    return f"median {np.median(a):8.2f} µs   p99 {np.percentile(a, 99):8.2f} µs   max {a.max():9.1f} µs"


def _record(params, settings: MPCSettings, ref: np.ndarray, target: np.ndarray,
            slice_settings: MPCSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """QP parameters and measured angles of every period of an online-MPC loop on the exact plant
    (ref: the shaped reference, target: the α_ref it heads to): (P, P_slice, Y), P_slice the
    parameter of the explicit law's QP (``slice_settings``: no hull) at the same states."""
    law = MPC(settings)
    y, om = float(ref[0]), 0.0
    st = law.init(params, y, y)
    ts = st.t_settings or settings
    P = np.empty((len(ref), ts.n_parameters))
    P_slice = np.empty((len(ref), slice_settings.n_parameters))
    Y = np.empty(len(ref))
    for k, (r, a) in enumerate(zip(ref, target, strict=True)):
        Y[k] = y
        xhat = observe(st.observer, st.xhat, st.v_prev, y)
        form, pm = (st.t_form, st.t_preview) if st.t_settings is not None else (st.form, st.preview)
        kappa = ()
        if ts.kink_offsets:
            kappa = kink_offsets(params, ts, form, xhat, float(clip_reference(params, ts, float(r))), st.plan)
        P[k] = step_parameter(params, ts, pm, xhat, st.v_prev, float(r), float(a), PY, kappa=kappa)[0]
        P_slice[k] = step_parameter(params, slice_settings, st.preview, xhat, st.v_prev, float(r), float(a))[0]
        st, u = law.step(st, float(r), y, float(a))
        y, om = step_py(params, y, om, u)
    return P, P_slice, Y


def _widen(params, settings: MPCSettings, P_slice: np.ndarray) -> np.ndarray:
    """The online QP's parameter on the explicit law's slice: the hull's bounds a± at the soft
    angle limits (the QP without the hull)."""
    if not settings.no_overshoot:
        return P_slice
    r = P_slice[:, P_R]
    cols = [P_slice, params.theta_min + settings.angle_margin - r, params.theta_max - settings.angle_margin - r]
    if settings.kink_offsets:
        cols.append(np.zeros((len(P_slice), len(settings.blocks) - 1)))
    return np.column_stack(cols)


def _time_steps(step, state, ref: np.ndarray, target: np.ndarray, Y: np.ndarray) -> list[int]:
    """Whole periods (observer, compensation, solve) replayed on the recorded measurements."""
    out = []
    clock = time.perf_counter_ns
    for r, a, y in zip(ref, target, Y, strict=True):
        t0 = clock()
        state, _u = step(state, float(r), float(y), float(a))
        out.append(clock() - t0)
    return out


def _time_calls(fn, P: np.ndarray) -> list[int]:
    out = []
    clock = time.perf_counter_ns
    for p in P:
        t0 = clock()
        fn(p)
        out.append(clock() - t0)
    return out


# Timing inside C: the generated law called through a function pointer, each call timed with
# clock_gettime (≈ 20 ns of it in the figure), with no Python between the calls: what the C runtime
# on the Pi pays per period (the ctypes figures add Python's per-call cost and the copy of p).
_HARNESS = r"""
#include <time.h>
typedef double (*empc_fn)(const double *, int *);
typedef int (*osqp_fn)(const double *, double *);
static long long now_ns(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}
void time_empc(void *fn, const double *P, int n, int npar, long long *ns, double *w) {
  empc_fn f = (empc_fn)fn;
  int k, region = 0;
  for (k = 0; k < n; ++k) {
    long long t0 = now_ns();
    w[k] = f(P + (long)k * npar, &region);
    ns[k] = now_ns() - t0;
  }
}
void time_osqp(void *fn, const double *P, int n, int npar, long long *ns, double *z, int nz) {
  osqp_fn f = (osqp_fn)fn;
  int k;
  for (k = 0; k < n; ++k) {
    long long t0 = now_ns();
    f(P + (long)k * npar, z + (long)k * nz);
    ns[k] = now_ns() - t0;
  }
}
"""


def _in_c(folder: str, library, symbol: str, P: np.ndarray, nz: int = 0) -> list[int]:
    """Per-call times [ns] of ``symbol`` of ``library`` (a ctypes CDLL) over the rows of P, timed in C."""
    import ctypes
    import os

    from mpc_throttle.codegen.build import compile_shared, load_library

    src = os.path.join(folder, "harness.c")
    with open(src, "w", encoding="utf-8") as fh:
        fh.write(_HARNESS)
    h = load_library(compile_shared([src], os.path.join(folder, "libharness.so")))
    P = np.ascontiguousarray(P, dtype=float)
    ns = np.zeros(len(P), dtype=np.int64)
    fn = ctypes.cast(getattr(library, symbol), ctypes.c_void_p)
    dp = ctypes.POINTER(ctypes.c_double)
    lp = ctypes.POINTER(ctypes.c_longlong)
    if nz:
        out = np.zeros((len(P), nz))
        h.time_osqp(fn, P.ctypes.data_as(dp), len(P), P.shape[1], ns.ctypes.data_as(lp),
                    out.ctypes.data_as(dp), nz)
    else:
        out = np.zeros(len(P))
        h.time_empc(fn, P.ctypes.data_as(dp), len(P), P.shape[1], ns.ctypes.data_as(lp), out.ctypes.data_as(dp))
    return [int(v) for v in ns]


def _jax_cycle(params, table, es: ExplicitSettings, ref: np.ndarray, lanes: int = 0) -> tuple[float, float, float]:
    """(wall time [s], compile + first run [s], cycle length [s]) of the JAX closed loop."""
    from mpc_throttle._jax import jax, jnp
    from mpc_throttle.control.mpc import ExplicitMPCJax
    from mpc_throttle.model.plant import PlantState
    from mpc_throttle.model.plant import step as plant_step

    law = ExplicitMPCJax(table, es, batched=False)  # one lane: the cond form
    law_b = ExplicitMPCJax(table, es)  # vmapped lanes: the loop form

    @jax.jit
    def run(p, rs):
        x0 = PlantState(rs[0], jnp.asarray(0.0))
        s0 = law.init(p, rs[0], rs[0])

        def body(carry, r):
            x, s = carry
            s, u = law.step(s, r, x.theta)
            x = plant_step(p, x, u)
            return (x, s), jnp.abs(r - x.theta)

        _, err = jax.lax.scan(body, (x0, s0), rs)
        return jnp.max(err), jnp.mean(err), jnp.percentile(err, 99.0)

    rs = jnp.asarray(ref)
    t0 = time.perf_counter()
    jax.block_until_ready(run(params, rs))  # compile (and a first run)
    t_compile = time.perf_counter() - t0
    if lanes:
        from mpc_throttle.model.presets import preset as _preset

        names = ["new", "aged_350k", "hot", "cold"][:lanes]
        plants = jax.tree_util.tree_map(lambda *v: jnp.asarray(v), *[_preset(n) for n in names])

        @jax.jit
        def many(plants, rs):
            def lane(pp):
                x0 = PlantState(rs[0], jnp.asarray(0.0))
                s0 = law_b.init(params, rs[0], rs[0])

                def body(carry, r):
                    x, s = carry
                    s, u = law_b.step(s, r, x.theta)
                    return (plant_step(pp, x, u), s), jnp.abs(r - x.theta)

                return jnp.mean(jax.lax.scan(body, (x0, s0), rs)[1])

            return jax.vmap(lane)(plants)

        jax.block_until_ready(many(plants, rs))
        t1 = time.perf_counter()
        e = jax.block_until_ready(many(plants, rs))
        w = time.perf_counter() - t1
        t_all = len(names) * len(ref) * CONTROL_PERIOD_S
        print(f"  vmap over {len(names)} plants {names} (controller built for new): {t_all:.0f} s of cycle in "
              f"{w:.2f} s ({t_all / w:.0f}× real time aggregate); mean |α_ref − θ| "
              + ", ".join(f"{math.degrees(float(v)):.3f}°" for v in e))
    t0 = time.perf_counter()
    e_max, e_mean, e_99 = jax.block_until_ready(run(params, rs))
    wall = time.perf_counter() - t0
    print(f"  |α_ref − θ|: mean {math.degrees(float(e_mean)):.3f}°, p99 {math.degrees(float(e_99)):.3f}°, "
          f"max {math.degrees(float(e_max)):.1f}° (at the ECU's 10 ms reference steps)")
    return wall, t_compile, len(ref) * CONTROL_PERIOD_S


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycle", default="wltc3b")
    ap.add_argument("--seconds", type=float, default=20.0, help="loop length for the solve timings [s]")
    ap.add_argument("--skip-jax", action="store_true", help="skip the whole-cycle JAX closed loop")
    ap.add_argument("--lanes", type=int, default=4, choices=range(0, 5),
                    help="also run this many plants (new, aged_350k, hot, cold) under vmap (0: none)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="an MPCSettings field (Python literal), repeatable: e.g. no_overshoot=True")
    args = ap.parse_args(argv)
    try:
        overrides = {k.strip(): ast.literal_eval(v.strip()) for k, v in (x.split("=", 1) for x in args.set)}
        settings = MPCSettings(**overrides)
    except (ValueError, TypeError, SyntaxError, MPCError) as exc:
        ap.error(f"--set takes NAME=VALUE with an MPCSettings field and a Python literal: {exc}")

    params = preset("new")
    es = ExplicitSettings(mpc=settings)
    trace = reference_trace(args.cycle, rate_hz=CONTROL_RATE_HZ)
    ref = np.asarray(trace.alpha_ref)
    n = int(args.seconds / CONTROL_PERIOD_S)
    # start where the cycle moves the throttle (skip the idle start)
    moving = np.nonzero(np.abs(np.diff(ref)) > 1e-6)[0]
    k0 = max(int(moving[0]) - int(CONTROL_RATE_HZ), 0) if len(moving) else 0
    alpha = ref[k0:k0 + n]
    seg = shape_reference(alpha, DEFAULT_REF_RATE_DEG_S, settings.dt)  # the throttle task's setpoint limit

    t0 = time.perf_counter()
    table = build_explicit(params, es)
    t_build = time.perf_counter() - t0
    print(f"MPC: horizon N = {settings.horizon} periods ({1e3 * settings.horizon * settings.dt:.0f} ms), "
          f"{len(settings.blocks)} moves {settings.blocks}, dt = {1e3 * settings.dt:.0f} ms")
    print(f"explicit law: {table.n_regions} regions over the parameter box, built in {t_build:.1f} s")

    P, P_e, Y = _record(params, settings, seg, alpha, es.mpc)
    print(f"\nper-step solve time over {len(P)} periods of {args.cycle} from t = {k0 * CONTROL_PERIOD_S:.1f} s "
          "(same QP sequence for every form)")
    st0 = MPC(settings).init(params, 0.0, 0.0)
    ts = st0.t_settings or settings
    which = "its target QP, settings.with_target()" if st0.t_settings else "the QP of the settings"
    n_rows = st0.t_form.m if st0.t_form is not None else st0.form.m
    print(f"  (the online law given the target: {which}, {ts.n_parameters} parameters, {n_rows} rows)")
    py = OSQPSolver(st0.t_form if st0.t_form is not None else st0.form, ts)
    print(f"  online OSQP, Python      {_stats(_time_calls(py.solve, P))}  ({py.n_rescued} solves by the "
          "active-set rescue)")
    with tempfile.TemporaryDirectory() as tmp:
        generate_osqp(py.form, f"{tmp}/osqp", settings=ts)
        c_osqp = OSQPC(build_osqp(f"{tmp}/osqp"))
        c_emp = ExplicitC(build_explicit_c(table, f"{tmp}/empc"))
        print(f"  generated OSQP C, ctypes {_stats(_time_calls(c_osqp.solve, P))}")
        hint = [0]

        def np_eval(p):
            hint[0] = evaluate(table, p, hint[0])[1]

        print(f"  explicit law, NumPy      {_stats(_time_calls(np_eval, P_e))}")
        c_emp.evaluate(P_e[0], 0)
        print(f"  explicit law C, ctypes   {_stats(_time_calls(c_emp.evaluate, P_e))}")
        print(f"  generated OSQP C, in C   {_stats(_in_c(tmp, c_osqp.library, 'thr_mpc_solve', P, py.form.nz))}")
        print(f"  explicit law C, in C     {_stats(_in_c(tmp, c_emp.library, 'thr_empc_eval', P_e))}")
        sub = P_e[:: max(len(P_e) // 500, 1)]
        plain = None
        if st0.t_form is not None:  # the QP without the target (a loop that passes none; the explicit law's)
            generate_osqp(st0.form, f"{tmp}/osqp_plain", settings=settings)
            plain = OSQPC(build_osqp(f"{tmp}/osqp_plain"))
            print(f"  generated OSQP C, in C, the QP without the target "
                  f"{_stats(_in_c(tmp, plain.library, 'thr_mpc_solve', _widen(params, settings, P_e), st0.form.nz))}")
        c_cmp = plain if plain is not None else c_osqp
        worst = max(abs(c_cmp.solve(pw)[0][0] - evaluate(table, pe)[0])
                    for pw, pe in zip(_widen(params, settings, sub), sub, strict=True))
        print(f"  generated OSQP (the QP without the target) vs explicit C on the explicit law's QP: max |Δw₀| = "
              f"{worst:.2e} % on 500 of the states")

        print("\nwhole period (observer + compensation + QP), replayed on the recorded measurements")
        mpc, emp = MPC(settings), ExplicitMPC(es)
        y0 = float(Y[0])
        st_py = mpc.init(params, y0, y0)
        print(f"  MPC.step, Python OSQP          {_stats(_time_steps(mpc.step, st_py, seg, alpha, Y))}")
        st_c = mpc.init(params, y0, y0)
        st_c = (with_generated_osqp(st_c, plain, target=c_osqp) if plain is not None
                else with_generated_osqp(st_c, c_osqp))
        print(f"  MPC.step, generated OSQP C     {_stats(_time_steps(mpc.step, st_c, seg, alpha, Y))}")
        st_e = emp.init(params, y0, y0, table=table)
        print(f"  ExplicitMPC.step, NumPy        {_stats(_time_steps(emp.step, st_e, seg, alpha, Y))}")
        law_c = explicit_c_step(emp, c_emp)
        print(f"  ExplicitMPC, law in C          {_stats(_time_steps(law_c, st_e, seg, alpha, Y))}")
        full = full_c_step(emp, CasadiPrep(build_prep(f"{tmp}/prep", es.mpc)), c_emp)
        print(f"  ExplicitMPC, whole period in C {_stats(_time_steps(full, st_e, seg, alpha, Y))}")

    if not args.skip_jax:
        print(f"\nJAX closed loop (explicit law + exact plant, jit + lax.scan) over all of {args.cycle}:")
        wall, t_c, t_real = _jax_cycle(params, table, es, ref, args.lanes)
        print(f"  {t_real:.0f} s of cycle in {wall:.2f} s wall ({t_real / wall:.0f}× real time; "
              f"compile {t_c:.1f} s)")


if __name__ == "__main__":
    main()
