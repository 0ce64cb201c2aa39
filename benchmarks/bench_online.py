"""The online estimator after one drive in the closed loop, on a seeded fleet, and its cost per sample.

    python -m benchmarks.bench_online                          # PID, 10 members, seed 1, whole WLTC 3b
    python -m benchmarks.bench_online --n 16 --seed 2 --controller mpc
    python -m benchmarks.bench_online --seconds 600 --cost-only
    python -m benchmarks.bench_online --n 6 --seconds 30 --key-off-check   # the lower spring's excitation

The closed loop is the fleet benchmark's adaptive way (:mod:`benchmarks.loop.fleet`: its reference,
its noise streams, the kernel's exact plant and default sensor chain, the 1.2 ms sample age passed
to the estimator), the controller built from ``new``.  Printed per member: the error of what the
controller holds at the end (K-normalised figures relative, the limp-home edges in degrees), which
figures the estimator reports identified (the others keep the prior's value, marked ``·``), and
over the fleet per figure: the share within issue 12's tolerances (5 %, 0.2°), the share
identified, and the coverage of the estimate's reported std — the share of members whose truth
lies within ±2 std — for the covariance the estimator reports (the sandwich plus the loss's
systematic share, :func:`identification.online.covariance`), for the sandwich alone and for
sqrt(diag R⁻¹).

``--key-off-check`` ends the drive with the throttle check an ECU runs in the after-run of a trip
(:func:`key_off_check`: slow closed-loop ramps to 2° above the closed stop and up to 18°, both ways
twice): the excitation of the lower spring that the WLTC lacks (it idles 0.2–0.4° below the lower
edge, docs/identification.md).  Printed then too: per member the rows accepted and the rows the
innovation gate refused, the figures' sandwich variance over the prior's.

Cost: the NumPy estimator (the Pi supervisor's form) replayed on the first member's logged (u, y),
CPU time per sample (``time.process_time``, so a loaded machine inflates it less than wall time).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from mpc_throttle.model.timing import CONTROL_PERIOD_S

#: The key-off throttle check.  Production ECUs check the throttle in the after-run of every trip:
#: they close the plate towards the lower stop (the potentiometers' zero) and move it through the
#: limp-home band and back (the springs' return), and keep what they learnt for the next start.  The
#: angles come from the travel and the published limp-home range of DV-E5-class throttles (5–16°
#: from the closed stop, mpc_throttle.model.fleet.FleetSpec), never from the throttle's own
#: parameters: down to ``low_deg`` above the closed stop (below any published lower edge, clear of
#: the estimator's 0.3° stop margin), up to ``high_deg``, at ``rate_deg_s`` (the plate slides through
#: both kinks, three times the estimator's motion threshold), both ways ``passes`` times (the
#: friction's sign flips with the direction), ``dwell_s`` at each end, then back to where the
#: drive ended.
KEY_OFF_CHECK = {"low_deg": 2.0, "high_deg": 18.0, "rate_deg_s": 5.0, "dwell_s": 0.5, "passes": 2}


def key_off_check(r_end: float, theta_min: float, dt: float) -> np.ndarray:
    """The reference [rad] of the key-off check (:data:`KEY_OFF_CHECK`) from ``r_end`` [rad] back to
    it, for a throttle whose closed stop is ``theta_min`` [rad]."""
    k = KEY_OFF_CHECK
    step = math.radians(k["rate_deg_s"]) * dt
    n_dwell = int(round(k["dwell_s"] / dt))
    parts, at = [], float(r_end)
    ends = [theta_min + math.radians(k["low_deg"]), theta_min + math.radians(k["high_deg"])]
    for target in ends * int(k["passes"]) + [float(r_end)]:
        n = max(int(math.ceil(abs(target - at) / step)), 1)
        parts += [at + (target - at) * np.arange(1, n + 1) / n, np.full(n_dwell, target)]
        at = target
    return np.concatenate(parts)


def closed_loop(n: int, seed: int, loop: str, seconds: float | None, check: bool = False):
    from benchmarks.loop.closed_loop import LoopInputs, LoopSettings, run_loops
    from benchmarks.loop.fleet import FleetConfig, build_law, cycle_noise, references, targets
    from identification.online_jax import jax_adaptation
    from mpc_throttle.control.catalog import controller
    from mpc_throttle.model.fleet import sample_fleet
    from mpc_throttle.model.params import ThrottleParams
    from mpc_throttle.model.presets import preset

    dt = CONTROL_PERIOD_S
    cfg = FleetConfig(n=n, seed=seed, controllers=(loop,))
    ls = LoopSettings(dt=dt)
    r, tg = references(cfg)["wltc3b"], targets(cfg)["wltc3b"]
    if seconds is not None:
        r, tg = r[: int(round(seconds / dt))], tg[: int(round(seconds / dt))]
    new = preset("new")
    if check:  # the noise streams are longer; their first samples, the drive's, are unchanged
        ck = key_off_check(float(r[-1]), float(new.theta_min), dt)
        r, tg = np.r_[r, ck], np.r_[tg, ck]
    members = sample_fleet(n, seed).members
    noise = np.stack([cycle_noise(seed, m, 0, r.size) for m in range(n)])
    est = jax_adaptation(new, dt, sensor_age_s=ls.sample_age_s)
    target = np.stack([tg] * n) if controller(loop).preview else None
    plants = ThrottleParams.stack(members)
    t0 = time.perf_counter()
    res = run_loops(build_law(loop, new, dt, adapt=True), new, plants, plants,
                    LoopInputs(np.stack([r] * n), 0.0, noise, target), ls, est)
    return members, est, res, time.perf_counter() - t0


def report(members, est, res) -> None:
    from identification import online as core
    from mpc_throttle._jax import jax
    from mpc_throttle.model.params import ThrottleParams

    c = est.constants
    names = core.FIGURES
    short = ("J/K", "Kfv/K", "Tc/K", "m-/K", "m+/K", "k-/K", "k+/K", "lh-°", "lh+°")
    err, ident, z_t, z_s, z_r = [], [], [], [], []
    for i, truth in enumerate(members):
        held = ThrottleParams(**{k: float(v[i]) for k, v in res.law_state.params.as_dict().items()})
        h, t = np.asarray(held.to_vector(names)), np.asarray(truth.to_vector(names))
        e = h / t - 1.0
        e[7:] = np.degrees(h[7:] - t[7:])
        st = jax.tree.map(lambda a, i=i: np.asarray(a[i]), res.est_state)
        q = np.asarray(core.estimate(c, st, np))
        err.append(e)
        ident.append(np.asarray(core.identified(c, st, np)))
        z_t.append((q - t) / np.asarray(core.std(c, st, np)))
        z_s.append((q - t) / np.asarray(core.std(c, st, np, systematic=False)))
        z_r.append((q - t) / np.sqrt(np.diag(np.linalg.inv(st.R))))
    err, ident, z_t, z_s, z_r = map(np.asarray, (err, ident, z_t, z_s, z_r))
    tol = np.r_[np.full(7, 0.05), 0.2, 0.2]
    print("held at the end: error (relative; edges °), · = not identified (the prior's value kept)")
    print("member " + " ".join(f"{s:>8}" for s in short))
    for i in range(len(members)):
        cells = [f"{v:+8.3f}" if j >= 7 else f"{100 * v:+7.2f}%" for j, v in enumerate(err[i])]
        cells = [cl if ident[i, j] else cl[:-1] + "·" for j, cl in enumerate(cells)]
        print(f"{i:6d} " + " ".join(cells))
    within = np.abs(err) <= tol
    print("within 5 % / 0.2°   " + " ".join(f"{100 * v:7.0f}%" for v in within.mean(0))
          + f"   all: {100 * np.mean(within.all(1)):.0f} % (issue 12 needs ≥ 90 %)")
    print("identified          " + " ".join(f"{100 * v:7.0f}%" for v in ident.mean(0)))
    print("|z| ≤ 2, reported   " + " ".join(f"{100 * v:7.0f}%" for v in (np.abs(z_t) <= 2).mean(0)))
    print("|z| ≤ 2, sandwich   " + " ".join(f"{100 * v:7.0f}%" for v in (np.abs(z_s) <= 2).mean(0)))
    print("|z| ≤ 2, R⁻¹ only   " + " ".join(f"{100 * v:7.0f}%" for v in (np.abs(z_r) <= 2).mean(0)))
    print("median |z| reported " + " ".join(f"{v:8.2f}" for v in np.median(np.abs(z_t), 0)))
    print("median |z| sandwich " + " ".join(f"{v:8.2f}" for v in np.median(np.abs(z_s), 0)))
    print("rows accepted / refused by the innovation gate, and the sandwich variance over the prior's:")
    for i in range(len(members)):
        st = jax.tree.map(lambda a, i=i: np.asarray(a[i]), res.est_state)
        ratio = np.diag(np.asarray(core.covariance(c, st, np))) / c.P0diag
        print(f"{i:6d} {int(st.rows):7d} / {int(st.outliers):6d}   " + " ".join(f"{v:8.3g}" for v in ratio))


def cost(u: np.ndarray, y: np.ndarray, sample_age_s: float, n: int = 30000) -> None:
    from identification.online import OnlineEstimator, OnlineSettings
    from mpc_throttle.model.presets import preset

    est = OnlineEstimator(preset("new"), OnlineSettings(sensor_age_s=sample_age_s))
    uu, yy = u[:n].tolist(), y[:n].tolist()
    t0 = time.process_time()
    for a, b in zip(uu, yy):
        est.update(a, b)
    dt = time.process_time() - t0
    print(f"NumPy estimator: {1e6 * dt / len(uu):.1f} µs CPU per sample over {len(uu)} samples "
          f"({est.rows} rows accepted, {100 * est.rows / len(uu):.1f} %), "
          f"{100 * dt / len(uu) * 500:.1f} % of one core at 500 Hz")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_online", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10, help="fleet size (default 10)")
    ap.add_argument("--seed", type=int, default=1, help="fleet and noise seed (default 1)")
    ap.add_argument("--controller", default="pid", help="catalogue loop: pid, str, mrac, mpc (default pid)")
    ap.add_argument("--seconds", type=float, default=None, help="the first S seconds of the WLTC (default: all)")
    ap.add_argument("--cost-only", action="store_true", help="only the NumPy estimator's cost (one member)")
    ap.add_argument("--key-off-check", action="store_true",
                    help="end the drive with the ECU's key-off throttle check (slow ramps through the band)")
    args = ap.parse_args(argv)
    if args.n < 1 or (args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 1.0)):
        ap.error("--n must be ≥ 1 and --seconds > 1")
    members, est, res, wall = closed_loop(1 if args.cost_only else args.n, args.seed, args.controller, args.seconds,
                                      args.key_off_check)
    print(f"{args.controller}, {len(members)} members, seed {args.seed}, "
          f"{res.u.shape[1] * CONTROL_PERIOD_S:.0f} s of WLTC 3b"
          f"{' and the key-off check' if args.key_off_check else ''}: closed loop {wall:.0f} s wall")
    if not args.cost_only:
        report(members, est, res)
    from benchmarks.loop.closed_loop import LoopSettings

    cost(res.u[0], res.y[0], LoopSettings(dt=CONTROL_PERIOD_S).sample_age_s)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
