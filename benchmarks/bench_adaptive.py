"""The adaptive benchmark loop: per-step form against the block form, per controller.

    python -m benchmarks.bench_adaptive                          # 120 s of wltc3b, pid str mrac mpc
    python -m benchmarks.bench_adaptive --seconds 60 --controllers pid,mrac
    python -m benchmarks.bench_adaptive --coupled ece15          # also the driveability chain

With the online estimator in the loop (``--adaptive on``), :func:`benchmarks.loop.closed_loop.run_loops`
used to run the estimator's ``step`` and a ``lax.cond`` around ``law.set_params`` at every control
period; under ``vmap`` the cond is a select, so the law re-tuned itself and the estimator
factorised its 7×7 information matrix (and inverted it for the offer) every period.  The block
form runs a publication period (0.5 s = 250 periods) of law + estimator sample + plant, then the
estimator's RLS on the block's accepted rows, its offer and one ``set_params``: the same numbers.

Both forms run in the same process on the same lanes (wltc3b cut to ``--seconds``, throttles
``new`` and ``aged_350k``, controller calibrated on ``new``, seeded sensor noise).  Printed per
controller and form: wall time of the run (compile included), the steady real-time factor
(lane-seconds simulated per wall second, over the chunks after the first, i.e. without the
compile), and the block form's speed-up; then the largest differences of θ and u between the forms.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mpc_throttle.control.catalog import CATALOG, loop_names
from mpc_throttle.model.timing import CONTROL_PERIOD_S

#: one run per JAX loop (mpc and empc share one)
CONTROLLERS = tuple(loop_names(list(CATALOG)))
_IDEAL: dict = {}


def _closed_loop(name: str, seconds: float, seed: int, per_step: bool):
    from benchmarks.loop.closed_loop import LoopInputs, LoopSettings, run_loops
    from benchmarks.vehicle.reference import reference_trace
    from identification.online_jax import jax_adaptation
    from mpc_throttle.control.catalog import jax_law
    from mpc_throttle.model.params import ThrottleParams
    from mpc_throttle.model.presets import preset

    dt = CONTROL_PERIOD_S
    s = LoopSettings(dt=dt)
    n = int(round(seconds / dt))
    r = np.asarray(reference_trace("wltc3b", rate_hz=1 / dt).alpha_ref, dtype=float)[:n]
    n = r.size
    lanes = 2
    rng = np.random.default_rng(seed)
    inputs = LoopInputs(np.stack([r] * lanes), np.zeros((lanes, n)), np.stack([rng.standard_normal((n, 2))] * lanes))
    calib = preset("new")
    plants = ThrottleParams.stack([preset("new"), preset("aged_350k")])
    law = jax_law(name, calib, dt)
    marks = []
    t0 = time.perf_counter()
    res = run_loops(law, calib, plants, plants, inputs, s, jax_adaptation(calib, dt=dt, sensor_age_s=s.sample_age_s),
                    progress=lambda k: marks.append((k, time.perf_counter())), per_step=per_step)
    wall = time.perf_counter() - t0
    if len(marks) >= 2:
        steady = lanes * (marks[-1][0] - marks[0][0]) * dt / (marks[-1][1] - marks[0][1])
    else:
        steady = float("nan")
    return res, wall, lanes * n * dt / wall, steady


def _coupled(name: str, cycle_name: str, seed: int, per_step: bool):
    from benchmarks.loop.coupled import coupled_runs, ideal_runs
    from benchmarks.loop.kernel import LoopSettings
    from benchmarks.vehicle.cycles import cycle
    from benchmarks.vehicle.drive_sim import ChainSettings
    from identification.online_jax import jax_adaptation
    from mpc_throttle.control.catalog import jax_law
    from mpc_throttle.model.presets import preset

    new, aged = preset("new"), preset("aged_350k")
    s = ChainSettings.for_throttle(new)
    c = cycle(cycle_name)
    marks = []
    if cycle_name not in _IDEAL:  # the ideal-throttle run, once (not part of the timing)
        _IDEAL[cycle_name] = ideal_runs([c], s)
    cache = {"ideal": _IDEAL[cycle_name]}
    law = jax_law(name, new)
    t0 = time.perf_counter()
    out = coupled_runs(law, new, [c], {"new": new, "aged": aged}, s, seed=seed, ideal_cache=cache,
                       progress=lambda: marks.append(time.perf_counter()),
                       adapt=jax_adaptation(new, sensor_age_s=LoopSettings().sample_age_s),
                       per_step=per_step)
    wall = time.perf_counter() - t0
    lanes, chunk_s = 2, 60.0
    steady = lanes * chunk_s * (len(marks) - 1) / (marks[-1] - marks[0]) if len(marks) >= 2 else float("nan")
    return out, wall, lanes * c.duration_s / wall, steady


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_adaptive", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=120.0, help="simulated seconds of wltc3b per lane (default 120)")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS),
                    help=f"comma-separated (default {','.join(CONTROLLERS)})")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--coupled", metavar="CYCLE", default=None,
                    help="also time the coupled driveability chain over this whole cycle (e.g. ece15)")
    args = ap.parse_args(argv)
    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    head = f"{'controller':>10} {'form':>9} {'wall s':>8} {'RTF':>8} {'steady RTF':>11} {'speed-up':>9}  "

    print(f"closed loop, adaptive: wltc3b {args.seconds:g} s × 2 lanes (new, aged_350k)")
    print(head + "max|Δθ| rad, max|Δu| %")
    for name in names:
        a, wa, ra, sa = _closed_loop(name, args.seconds, args.seed, per_step=True)
        b, wb, rb, sb = _closed_loop(name, args.seconds, args.seed, per_step=False)
        print(f"{name:>10} {'per-step':>9} {wa:8.2f} {ra:8.1f} {sa:11.1f}")
        print(f"{'':>10} {'block':>9} {wb:8.2f} {rb:8.1f} {sb:11.1f} {sb / sa:8.2f}×  "
              f"{np.max(np.abs(a.theta - b.theta)):.2e}, {np.max(np.abs(a.u - b.u)):.2e}")
    if args.coupled:
        print(f"\ncoupled driveability chain, adaptive: {args.coupled} × 2 lanes (new, aged_350k)")
        print(head + "speed rms km/h (new, aged)")
        for name in names:
            a, wa, ra, sa = _coupled(name, args.coupled, args.seed, per_step=True)
            b, wb, rb, sb = _coupled(name, args.coupled, args.seed, per_step=False)

            def rms(o):
                return ", ".join(f"{d['speed_rms_kmh']:.5f}" for d in o.values())

            print(f"{name:>10} {'per-step':>9} {wa:8.2f} {ra:8.1f} {sa:11.1f}            {rms(a)}")
            print(f"{'':>10} {'block':>9} {wb:8.2f} {rb:8.1f} {sb:11.1f} {sb / sa:8.2f}×  {rms(b)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
