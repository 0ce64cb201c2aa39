"""The gradient tuner against the derivative-free baseline, on the same wall-time budget.

    python -m benchmarks.bench_tune [--controller pid|mpc] [--leads | --trend] [--fleet 4] [--seconds 5]
                                    [--budget 240] [--seed 1]

Both start from the hand rule (z = 0) on the same tuning problem (fleet seed S, the busiest
``--seconds`` of wltc3b and us06, the step moves; :mod:`benchmarks.tune`): Adam with ``jax.grad``
through the smooth closed loop, and scipy's Nelder–Mead on the cost's value alone.  Each gets
``--budget`` seconds of wall time, compile included.  Printed: at fractions of the budget, each
method's best tuning cost so far and that iterate's held-out cost (fleet seed S + 1, the busiest
``--seconds`` of nedc, ftp75 and hwfet, normalised by the hand rule there: 1.0 = the hand
rule's cost is Σ weights, as on the tuning set).  At the end, the hand rule and both end points
on the exact plant with the sensor chain, held out.

    python -m benchmarks.bench_tune --fidelity [--fleet 4] [--seed 1]

prints instead how well the tuning loop predicts the exact plant: for the hand PID and PID gains
moved off it, the median member's plain and settled RMS on the held-out fleet and cycles (busiest
30 s) from the exact plant with the sensor chain and from the smooth loop with either friction
model (``stick``, the default, and ``tanh``).

    python -m benchmarks.bench_tune --where [--fleet 4] [--seed 1] [--bound-seconds 5]

prints where the hand PID's and the hand MPC's plain RMS comes from (exact plant with the sensor
chain, held-out fleet and cycles, busiest 30 s): the share of the squared error in the first 10 ms
of each stretch where the shaped reference moves at the setpoint limit, the rest of those
stretches, the 100 ms after them and the rest; how long those stretches are (the cycles' α_ref is
a 100 Hz staircase: most last one or two periods); and two bounds on the new throttle: on single
ramps and on the busiest ``--bound-seconds`` of each held-out cycle, the least squared error any
input sequence reaches knowing the whole reference (L-BFGS over the duty through the sticking
loop), against the hand PID's in the same loop.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from benchmarks.tune.cost import CostSettings, hand_norms
    from benchmarks.tune.smooth_loop import SmoothLoop
    from benchmarks.tune.space import space
    from benchmarks.tune.tuner import (
        build_batch,
        cycle_windows,
        loss_and_grad,
        tune,
        tune_nelder_mead,
        unit_norms,
        validate,
    )
    from mpc_throttle._jax import jnp
    from mpc_throttle.model.fleet import sample_fleet
    from mpc_throttle.model.presets import load_throttle

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", choices=("pid", "mpc"), default="pid")
    ap.add_argument("--fleet", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--budget", type=float, default=240.0, help="wall time per method [s]")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--leads", action="store_true", help="PID: its reference leads tuned too (six parameters)")
    ap.add_argument("--trend", action="store_true",
                    help="with the α_ref trend predictor (PID: leads + predictor, four parameters; MPC: eight); "
                         "'hand' is then the hand rule with the trend")
    ap.add_argument("--fidelity", action="store_true", help="the smooth loops against the exact plant")
    ap.add_argument("--where", action="store_true", help="where the plain RMS comes from, and its bounds")
    ap.add_argument("--bound-seconds", type=float, default=5.0, help="--where: window of the cycle bound [s]")
    a = ap.parse_args(argv)
    if not (a.fleet >= 1 and a.seconds >= 1.0 and a.budget > 0 and a.seed >= 0):
        print("bench_tune: error: --fleet ≥ 1, --seconds ≥ 1, --budget > 0 and --seed ≥ 0 are needed")
        return 2
    if a.leads and a.controller != "pid":
        print("bench_tune: error: --leads is a PID option (its reference leads)")
        return 2
    if a.leads and a.trend:
        print("bench_tune: error: give --leads or --trend (the trend space has the leads already)")
        return 2
    if a.fidelity:
        return fidelity(a.fleet, a.seed)
    if a.where:
        if not 1.0 <= a.bound_seconds <= 60.0:
            print("bench_tune: error: --bound-seconds must be in [1, 60] s")
            return 2
        return where(a.fleet, a.seed, a.bound_seconds)
    s = SmoothLoop(chunk=250)
    cs = CostSettings()
    sp = space(a.controller, leads=a.leads, trend=a.trend)
    calib = load_throttle("new")
    R, A, L = cycle_windows(["wltc3b", "us06"], a.seconds, s.dt)
    train = build_batch(sample_fleet(a.fleet, a.seed).members, calib, R, A, L, s)
    Rh, Ah, Lh = cycle_windows(["nedc", "ftp75", "hwfet"], a.seconds, s.dt)
    held_members = sample_fleet(a.fleet, a.seed + 1).members
    held = build_batch(held_members, calib, Rh, Ah, Lh, s)

    t0 = time.perf_counter()
    vg = loss_and_grad(sp, s, cs)  # the held-out evaluation (outside both budgets)
    one = unit_norms(int(train.step_end.shape[0]))
    held_norms = {k: jnp.asarray(np.asarray(v, dtype=float)) for k, v in
                  hand_norms(vg(jnp.asarray(sp.zero()), held, one)[0][1][1]).items()}

    def held_cost(z):
        return float(vg(jnp.asarray(z), held, held_norms)[0][0])

    train_norms = hand_norms(vg(jnp.asarray(sp.zero()), train, one)[0][1][1])
    print(f"held-out evaluator and the hand rule's norms ready in {time.perf_counter() - t0:.0f} s (not counted)")
    # each method compiles its own function inside its budget (Adam: value and gradient; Nelder–Mead: value)
    runs = {"gradient (Adam)": tune(sp, train, s, cs, iters=100_000, lr=0.05, budget_s=a.budget),
            "Nelder–Mead": tune_nelder_mead(sp, train, s, cs, budget_s=a.budget, norms=train_norms)}
    print(f"{a.controller.upper()} ({sp.size} parameters), {a.fleet} throttles, busiest {a.seconds:g} s; "
          f"budget {a.budget:g} s per method (compile included)")
    print(f"{'method':16s} {'wall s':>7s} {'evals':>6s} {'tuning cost':>12s} {'held-out cost':>14s}")
    for name, res in runs.items():
        for frac in (0.25, 0.5, 0.75, 1.0):
            t_lim = frac * a.budget
            done = [(k, t, z) for k, (t, z) in enumerate(res.path) if t <= t_lim]
            if not done:
                print(f"{name:16s} {t_lim:7.0f} {0:6d} {'(compiling)':>12s}")
                continue
            k, t, z = done[-1]
            best = min(res.history[: k + 1])
            print(f"{name:16s} {t:7.0f} {k + 1:6d} {best:12.4f} {held_cost(z):14.4f}")
        print(f"{'':16s} settings {res.settings}")
    # the end points on the exact plant with the sensor chain, held out (seed S + 1, held-out cycles)
    zs = {"hand": sp.zero(), **{name: res.z for name, res in runs.items()}}
    v = validate(zs, held_members, calib, Rh, Ah, Lh, 0, s.dt, sp)
    print("exact plant, held out: median / worst member plain RMS, median settled RMS [deg]")
    for name, fig in v.items():
        print(f"{name:16s} {fig['median_rms_deg']:.4f} / {fig['worst_rms_deg']:.4f}   {fig['median_settled_deg']:.4f}")
    return 0


def fidelity(fleet: int, seed: int) -> int:
    """The smooth loops' RMS figures against the exact plant's, for PID settings around the hand rule."""
    from benchmarks.tune.cost import CostSettings, member_terms
    from benchmarks.tune.smooth_loop import SmoothLoop
    from benchmarks.tune.space import PIDSpace
    from benchmarks.tune.tuner import build_batch, cycle_windows, validate
    from mpc_throttle._jax import jax, jnp
    from mpc_throttle.model.fleet import sample_fleet
    from mpc_throttle.model.presets import load_throttle

    sp = PIDSpace()
    calib = load_throttle("new")
    members = sample_fleet(fleet, seed + 1).members
    R, A, L = cycle_windows(["nedc", "ftp75", "hwfet"], 30.0, 0.002)
    moved = {"K_I x1.65": (1, 0.5), "K_P x1.35": (0, 0.3), "K_D x1.35": (2, 0.3), "K_I x0.6": (1, -0.5)}
    zs = {"hand": sp.zero(), **{k: np.eye(sp.size)[i] * v for k, (i, v) in moved.items()}}
    ex = validate(zs, members, calib, R, A, L, 0, 0.002, sp)
    rows = {k: [ex[k]["median_rms_deg"], ex[k]["median_settled_deg"]] for k in zs}
    for fr, sub, age in (("stick", 10, 6), ("tanh", 5, 3)):
        s = SmoothLoop(friction=fr, substeps=sub, age_substeps=age, chunk=500)
        b = build_batch(members, calib, R, A, L, s)
        f = jax.jit(lambda z, b, s=s: member_terms(sp.law(z, s.dt), b, s, CostSettings()))
        for k, z in zs.items():
            t = f(jnp.asarray(z), b)
            rows[k] += [float(np.median(np.sqrt(t["track"]))), float(np.median(np.sqrt(t["settled"])))]
    print(f"PID, {fleet} throttles of fleet seed {seed + 1}, busiest 30 s of nedc, ftp75, hwfet; median member [deg]")
    print(f"{'settings':12s} {'exact plain':>11s} {'settled':>8s} {'stick plain':>11s} {'settled':>8s} "
          f"{'tanh plain':>10s} {'settled':>8s}")
    for k, v in rows.items():
        print(f"{k:12s} {v[0]:11.4f} {v[1]:8.4f} {v[2]:11.4f} {v[3]:8.4f} {v[4]:10.4f} {v[5]:8.4f}")
    return 0


def _phases(e: np.ndarray, r: np.ndarray, dt: float, rate_deg_s: float) -> tuple[np.ndarray, list[int]]:
    """Phase of every sample (0 rest or slow, 1 first 10 ms at the setpoint limit, 2 the rest of
    it, 3 the 100 ms after it) and the lengths of the stretches at the limit [periods]."""
    rate = np.degrees(np.diff(r, axis=1, prepend=r[:, :1])) / dt
    sat = np.abs(rate) > 0.99 * rate_deg_s
    ph = np.zeros(e.shape, dtype=int)
    lengths = []
    n_on, n_after = int(round(0.010 / dt)), int(round(0.100 / dt))
    for j in range(r.shape[0]):
        k_on = k_off = -(10 ** 9)
        for k in range(r.shape[1]):
            if sat[j, k] and (k == 0 or not sat[j, k - 1]):
                k_on = k
            if not sat[j, k] and k > 0 and sat[j, k - 1]:
                k_off = k
                lengths.append(k - k_on)
            ph[j, k] = (1 if k - k_on < n_on else 2) if sat[j, k] else (3 if k - k_off < n_after else 0)
    return ph, lengths


class _AgedMPCSpace:
    """The MPC space's hand point with the observer given the reading's age (:class:`QPMPC` ``sample_age``)."""

    def __init__(self, age_s: float):
        from benchmarks.tune.space import MPCSpace

        self.base, self.age_s = MPCSpace(), float(age_s)
        self.size = self.base.size

    def zero(self) -> np.ndarray:
        return self.base.zero()

    def law(self, z, dt):
        from benchmarks.tune.mpc_law import QPMPC
        from mpc_throttle.control.mpc import MPCSettings

        return QPMPC(self.base.settings(z), MPCSettings(dt=dt), sample_age=self.age_s)


def where(fleet: int, seed: int, bound_s: float) -> int:
    """Where the hand laws' plain RMS comes from on the exact plant, and what bounds it."""
    import math

    import scipy.optimize

    from benchmarks.tune.smooth_loop import SmoothLoop, rollout, stick_step
    from benchmarks.tune.space import space
    from benchmarks.tune.tuner import ExactRunner, cycle_windows
    from mpc_throttle._jax import jax, jnp
    from mpc_throttle.control.pid import PID
    from mpc_throttle.control.setpoint import DEFAULT_REF_RATE_DEG_S, shape_reference
    from mpc_throttle.model.fleet import sample_fleet
    from mpc_throttle.model.params import ThrottleParams
    from mpc_throttle.model.presets import load_throttle
    from mpc_throttle.model.timing import CONTROL_PERIOD_S

    dt = CONTROL_PERIOD_S
    calib = load_throttle("new")
    members = sample_fleet(fleet, seed + 1).members
    R, A, L = cycle_windows(["nedc", "ftp75", "hwfet"], 30.0, dt)
    names = ("rest or slower than the limit", "first 10 ms at the limit", "rest of the stretch at the limit",
             "100 ms after it")
    print(f"exact plant with the sensor chain, {fleet} throttles of fleet seed {seed + 1}, busiest 30 s of nedc, "
          "ftp75, hwfet; share of Σe² by phase of the shaped reference")
    lanes = [(i, w) for i in range(fleet) for w in range(R.shape[0])]
    Rl, Al = np.stack([R[w] for _, w in lanes]), np.stack([A[w] for _, w in lanes])
    noise = np.random.default_rng(0).standard_normal((len(lanes), R.shape[1], 2))
    cast = lambda p: jax.tree.map(lambda a: jnp.asarray(a, dtype=float), p)  # noqa: E731
    pt = cast(ThrottleParams.stack([members[i] for i, _ in lanes]))
    pc = cast(ThrottleParams.stack([calib] * len(lanes)))
    lengths: list[int] = []
    aged = _AgedMPCSpace(1.2e-3)  # the observer given the ADS1115's 1.2 ms conversion age (the kernel's)
    runs = {"PID": space("pid"), "MPC": space("mpc"), "MPC, observer with the reading's age": aged}
    for label, sp in runs.items():
        run = ExactRunner(sp, dt)
        e = np.degrees(run(sp.zero(), pc, pt, Rl, Al, noise) - Rl)
        ph, lengths = _phases(e, Rl, dt, DEFAULT_REF_RATE_DEG_S)
        tot = float(np.sum(e ** 2))
        shares = ", ".join(f"{nm} {np.sum(e[ph == c] ** 2) / tot:.2f} ({np.mean(ph == c):.3f} of the samples)"
                           for c, nm in enumerate(names))
        own = np.degrees(run(sp.zero(), pc, pc, Rl, Al, noise) - Rl)  # the calibration's own throttle
        print(f"  hand {label}: plain RMS {math.sqrt(np.mean(e ** 2)):.4f}° (on new itself "
              f"{math.sqrt(np.mean(own ** 2)):.4f}°); {shares}", flush=True)
    hist = np.histogram(lengths, bins=[1, 2, 3, 5, 10, 20, 10 ** 6])[0]
    print(f"  stretches at the limit: {len(lengths)}; lasting 1, 2, 3-4, 5-9, 10-19, >= 20 periods: "
          + ", ".join(str(int(h)) for h in hist))

    p = cast(calib)
    s = SmoothLoop(chunk=50)

    def optimum(r, u0):
        """min over the duty sequence of Σe² [deg²], from the hand PID's duty (L-BFGS, 2000 iterations:
        an upper estimate of the least)."""
        def sim(v):
            def body(x, uk):
                return stick_step(p, x, uk, dt, s.substeps, s.smooth.eps_theta, s.stick_width), x[0]
            return jax.lax.scan(body, jnp.array([r[0], 0.0]), 100.0 * jnp.tanh(v))[1]

        f = jax.jit(jax.value_and_grad(lambda v: jnp.sum(jnp.degrees(sim(v) - r) ** 2)))
        v0 = np.arctanh(np.clip(np.asarray(u0) / 100.0, -0.99, 0.99))
        res = scipy.optimize.minimize(lambda v: [np.asarray(x, dtype=float) for x in f(jnp.asarray(v))], v0,
                                      jac=True, method="L-BFGS-B", options={"maxiter": 2000})
        return float(res.fun)

    print("bounds on new, the sticking loop: Σe² [deg²] of the hand PID against the least any input reaches "
          "knowing the whole reference")
    n = 150
    for a0, a1 in ((20.0, 40.0), (10.0, 14.0), (30.0, 60.0), (40.0, 20.0)):
        alpha = np.radians(np.where(np.arange(n) < 10, a0, a1))
        r = shape_reference(alpha, DEFAULT_REF_RATE_DEG_S, dt)
        th, u = rollout(PID(dt=dt), p, p, jnp.asarray(r), jnp.asarray(alpha), s)
        e_pid = float(np.sum(np.degrees(np.asarray(th) - r) ** 2))
        e_mpc = [float(np.sum(np.degrees(np.asarray(rollout(sp.law(sp.zero(), dt), p, p, jnp.asarray(r),
                                                             jnp.asarray(alpha), s)[0]) - r) ** 2))
                 for sp in (space("mpc"), aged)]
        print(f"  ramp {a0:g}→{a1:g}° (0.3 s): hand PID {e_pid:.2f}, hand MPC {e_mpc[0]:.2f} (observer with the "
              f"age {e_mpc[1]:.2f}), optimum {optimum(r, u):.2f}", flush=True)
    s = SmoothLoop(chunk=250)
    Rb, Ab, _ = cycle_windows(["nedc", "ftp75", "hwfet"], bound_s, dt)
    for w, name in enumerate(("nedc", "ftp75", "hwfet")):
        r = Rb[w, : (Rb.shape[1] // s.chunk) * s.chunk]
        th, u = rollout(PID(dt=dt), p, p, jnp.asarray(r), jnp.asarray(Ab[w, : len(r)]), s)
        rms_pid = math.sqrt(np.mean(np.degrees(np.asarray(th) - r) ** 2))
        print(f"  busiest {bound_s:g} s of {name}: plain RMS hand PID {rms_pid:.4f}°, "
              f"optimum knowing the future {math.sqrt(optimum(r, u) / len(r)):.4f}°", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
