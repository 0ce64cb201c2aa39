"""The fleet benchmark (benchmarks/loop/fleet.py, throttle-bench fleet): its figures, its noise
streams, in-process against Dask, and the CLI's outputs and bad input."""

import json
import math

import numpy as np
import pytest

from benchmarks.loop.fleet import (
    CRITERIA,
    FleetConfig,
    ShardTask,
    adaptive_law,
    build_law,
    cycle_noise,
    estimate_errors,
    oracle_law,
    run_fleet,
    run_shard,
    steps_noise_seed,
    summarise,
)
from mpc_throttle.model import preset

NEW = preset("new")
MOVES = ("10→80", "9→11")


def _doc(ad_factor, seed):
    """A synthetic run: oracle ratios drawn at random, adaptive = oracle × ad_factor[member]."""
    rng = np.random.default_rng(seed)
    n = len(ad_factor)
    orc = [{"member": i, "rms_deg": float(rng.uniform(0.5, 1)), "rms_settled_deg": float(rng.uniform(0.01, 0.1)),
            "steps": {mv: {"ratio": float(rng.uniform(1.0, 2.0))} for mv in MOVES}} for i in range(n)]
    ad = [{**o, "steps": {mv: {"ratio": o["steps"][mv]["ratio"] * ad_factor[i]} for mv in MOVES},
           "estimate": {"theta_lh_minus_err_deg": 0.1 * ad_factor[i] - 0.1, "J_K_rel_err": 0.01}}
          for i, o in enumerate(orc)]
    return {"criteria": dict(CRITERIA), "records": {"pid": {"adaptive": ad, "oracle": orc}}}


def _sample_quantile(x, q):
    """Inverted-CDF sample quantile, written independently: the ceil(q·n)-th smallest value."""
    s = sorted(x)
    return s[max(math.ceil(q * len(s)), 1) - 1]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_summary_quantiles_and_the_90_percent_rule(seed):
    n = 10 + seed  # n ≥ 10: the 90 % rule lets one member out
    base = [1.1] * n
    doc = _doc(base[:-1] + [1.4], seed)
    s = summarise(doc)["pid"]
    for way in ("adaptive", "oracle"):
        for mv in MOVES:
            x = [r["steps"][mv]["ratio"] for r in doc["records"]["pid"][way]]
            assert s[way]["ratio"][mv] == {"median": _sample_quantile(x, 0.5), "p90": _sample_quantile(x, 0.9),
                                           "worst": max(x)}
    a = s["adaptive_vs_oracle"]
    assert a["share_within"] == pytest.approx((n - 1) / n) and a["worst"] == pytest.approx(1.4) and a["pass"]
    assert not summarise(_doc(base[:-1] + [1.6], seed))["pid"]["adaptive_vs_oracle"]["pass"]  # worst > 1.5×
    two_out = summarise(_doc(base[:-2] + [1.2, 1.2], seed))["pid"]["adaptive_vs_oracle"]
    assert two_out["share_within"] == pytest.approx((n - 2) / n) and not two_out["pass"]  # < 90 %
    # estimate: θ_lh− off by 0.01° (0.04° on the last member), within 0.2°: all within → pass
    assert s["estimate"]["share_all_within"] == 1.0 and s["estimate"]["pass"]
    off = summarise(_doc(base[:-2] + [4.0, 4.0], seed))["pid"]["estimate"]  # 0.3° off on two members
    assert off["theta_lh_minus_err_deg"]["share_within"] == pytest.approx((n - 2) / n) and not off["pass"]


def test_a_move_that_never_settles_is_the_worst_not_a_nan():
    doc = _doc([1.0] * 10, 3)
    doc["records"]["pid"]["adaptive"][4]["steps"]["9→11"]["ratio"] = math.inf
    s = summarise(doc)["pid"]
    assert s["adaptive"]["ratio"]["9→11"]["worst"] == math.inf
    assert math.isfinite(s["adaptive"]["ratio"]["9→11"]["median"])
    assert s["adaptive_vs_oracle"]["share_within"] == pytest.approx(0.9)
    assert not s["adaptive_vs_oracle"]["pass"]


def test_estimate_errors_against_a_known_shift():
    truth = NEW
    held = NEW.replace(theta_lh_minus=NEW.theta_lh_minus + math.radians(0.15), J=NEW.J * 1.03, T_c=NEW.T_c * 0.96)
    e = estimate_errors(held, truth)
    assert e["theta_lh_minus_err_deg"] == pytest.approx(0.15) and e["theta_lh_plus_err_deg"] == 0.0
    assert e["J_K_rel_err"] == pytest.approx(0.03) and e["T_c_K_rel_err"] == pytest.approx(-0.04)
    assert e["K_fv_K_rel_err"] == pytest.approx(0.0, abs=1e-15)
    assert all(v == pytest.approx(0.0, abs=1e-15) for v in estimate_errors(truth, truth).values())


def test_noise_streams_depend_only_on_seed_member_and_cycle():
    a = cycle_noise(5, 3, 0, 2000)
    np.testing.assert_array_equal(cycle_noise(5, 3, 0, 500), a[:500])  # prefix-stable: any length
    for other in (cycle_noise(5, 4, 0, 2000), cycle_noise(6, 3, 0, 2000), cycle_noise(5, 3, 1, 2000)):
        assert abs(np.corrcoef(a.ravel(), other.ravel())[0, 1]) < 0.05
    assert abs(a.mean()) < 0.05 and abs(a.std() - 1.0) < 0.05
    assert steps_noise_seed(5, 3) == steps_noise_seed(5, 3) != steps_noise_seed(5, 4)


def _figures(doc):
    out = {}
    for loop, ways in doc["records"].items():
        for way, recs in ways.items():
            for r in recs:
                vals = [r["rms_deg"], r["rms_settled_deg"], *(m["ratio"] for m in r["steps"].values())]
                vals += list(r.get("estimate", {}).values())
                out[(loop, way, r["member"])] = np.array(vals)
    return out


def test_fixed_and_oracle_agree_on_the_calibration_throttle():
    """On members equal to the calibration, the frozen law built from `new` and from the truth is
    the same law: every figure identical (the two ways differ only in what they are built from)."""
    cfg = FleetConfig(n=2, seed=4, controllers=("str",), max_seconds=2.0)
    recs = {way: run_shard(ShardTask("str", way, (0, 1), (NEW, NEW), NEW, cfg))["members"]
            for way in ("fixed", "oracle")}
    for a, b in zip(recs["fixed"], recs["oracle"]):
        assert a["cycles"] == b["cycles"] and a["steps"] == b["steps"]
    assert recs["fixed"][0]["cycles"] != recs["fixed"][1]["cycles"]  # members' noise differs


@pytest.mark.parametrize("seed", [3, 11])
def test_mpc_oracle_builds_each_members_own_qp_and_observer(seed):
    """The MPC's oracle law builds its QP and observer from each lane's true parameters: vmapped
    over seeded fleet members, every lane's H, F and observer gain are those of the NumPy builders
    (build_qp, build_observer) for that member, not the calibration's (whose explicit table the
    fixed and adaptive laws keep)."""
    from mpc_throttle._jax import jax, jnp
    from mpc_throttle.control.mpc.observer import build_observer
    from mpc_throttle.control.mpc.qp import build_qp
    from mpc_throttle.model.fleet import sample_fleet
    from mpc_throttle.model.params import ThrottleParams

    law = oracle_law("mpc", NEW, 0.002)
    s = law.settings
    members = sample_fleet(3, seed).members
    P = jax.tree.map(lambda a: jnp.asarray(a, dtype=float), ThrottleParams.stack(members))
    st = jax.jit(jax.vmap(law.init))(P, jnp.full(3, 0.2), jnp.full(3, 0.2))
    m = len(s.blocks)
    for i, p in enumerate(members):
        form = build_qp(p, s)
        np.testing.assert_allclose(np.asarray(st.H[i]), form.H[:m, :m], rtol=1e-9, atol=1e-12 * np.abs(form.H).max())
        np.testing.assert_allclose(np.asarray(st.F[i]), form.F[:m], rtol=1e-9, atol=1e-12 * np.abs(form.F).max())
        np.testing.assert_allclose(np.asarray(st.obs_L[i]), build_observer(p, s).L, rtol=1e-7)
        assert not np.allclose(np.asarray(st.H[i]), build_qp(NEW, s).H[:m, :m], rtol=1e-3)
    assert oracle_law("str", NEW, 0.002) is build_law("str", NEW, 0.002, adapt=False)


def test_dask_local_cluster_gives_the_in_process_figures():
    """Two Dask workers (threads, processes=False: a process per worker would compile JAX again in
    each), shards of one member against one in-process shard of two: the same figures, since every
    member's noise comes from the seed and its index, not from the shard or the order of work."""
    from distributed import Client, LocalCluster

    cfg = dict(n=2, seed=7, controllers=("str",), max_seconds=2.0)
    here = run_fleet(FleetConfig(**cfg, shard_size=2))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        there = run_fleet(FleetConfig(**cfg, shard_size=1), client=client)
    a, b = _figures(here), _figures(there)
    assert a.keys() == b.keys() and len(a) == 3 * 2
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=0, atol=1e-9, err_msg=str(k))
    assert here["records"]["str"]["adaptive"][0]["learnt"]["str_rls_theta"]
    assert here["summary"].keys() == there["summary"].keys()


# ------------------------------------------------------------------------------------ CLI
def _main(argv):
    from benchmarks.cli import main

    return main(argv)


@pytest.mark.parametrize("argv, needle", [
    (["--n", "0"], "n (--n) must be an integer ≥ 1"),
    (["--seed", "-1"], "seed (--seed) must be an integer ≥ 0"),
    (["--controllers", "pid,lqg"], "unknown controller"),
    (["--seconds", "0.5"], "(--seconds) must be > 1 s"),
    (["--shard-size", "0"], "(--shard-size) must be"),
    (["--scheduler", "bogus"], "expected none, local[:N]"),
    (["--scheduler", "local:0"], "N ≥ 1"),
    (["--cycle", "nosuchcycle"], "nosuchcycle"),
    (["--calibration", "nosuchpreset"], "nosuchpreset"),
])
def test_bad_input_exits_2_with_one_line(argv, needle, tmp_path, capsys):
    assert _main(["fleet", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_out_that_is_a_file_is_refused_before_anything_runs(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("mine\n")
    assert _main(["fleet", "--out", str(f), "--n", "2"]) == 2
    assert "is a file" in capsys.readouterr().err and f.read_text() == "mine\n"
    (tmp_path / "d" / "fleet.json").mkdir(parents=True)
    assert _main(["fleet", "--out", str(tmp_path / "d"), "--n", "2"]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_cli_writes_json_csv_plot_and_prints_the_tables(tmp_path, capsys):
    out = tmp_path / "fleet"
    assert _main(["fleet", "--n", "2", "--seed", "3", "--controllers", "pid", "--seconds", "2",
                  "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "adaptive/oracle step ratio" in text and "estimate held at the end" in text and "wall time" in text
    doc = json.loads((out / "fleet.json").read_text())
    assert set(doc["records"]["pid"]) == {"fixed", "adaptive", "oracle"}
    assert {"fleet_draw", "references", "cycles_compute", "steps_compute", "total"} <= set(doc["wall_s"])
    rows = (out / "fleet.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * 2 and rows[0].startswith("controller,way,member")
    assert (out / "fleet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    # what each adaptive controller holds at the end, one params JSON per controller and member,
    # readable as --calibration (load_throttle is what --calibration calls)
    from mpc_throttle.model.params import ThrottleParams
    from mpc_throttle.model.presets import load_throttle

    assert doc["adapted_params"] == ["adapted/pid_member0.json", "adapted/pid_member1.json"]
    for rec in doc["records"]["pid"]["adaptive"]:
        f = out / "adapted" / f"pid_member{rec['member']}.json"
        assert ThrottleParams.from_json(f).as_dict() == rec["held"] == load_throttle(str(f)).as_dict()


@pytest.mark.parametrize("seed", [5, 13])
def test_adaptive_mpc_takes_new_parameters_bumplessly_into_its_qp(seed):
    """The adaptive way's MPC (online QP following the estimate): set_params with the parameters it
    holds changes nothing (the next duty is bit for bit the same); with a member's parameters its QP
    and observer are that member's (the NumPy builders'), and the next duty moves only through the
    new prediction model, far less than the compensation changed (bumpless)."""
    from mpc_throttle._jax import jax, jnp
    from mpc_throttle.control.mpc.observer import build_observer
    from mpc_throttle.control.mpc.qp import build_qp
    from mpc_throttle.model.fleet import sample_fleet

    law = adaptive_law("mpc", NEW, 0.002)
    s = law.qp.settings
    other = sample_fleet(1, seed).members[0]
    jp = lambda p: jax.tree.map(lambda a: jnp.asarray(a, dtype=float), p)  # noqa: E731
    step = jax.jit(lambda st, r, y: law.step(st, r, y, target=0.40))
    set_params = jax.jit(law.set_params)
    st = jax.jit(law.init)(jp(NEW), 0.30, 0.30)
    rng = np.random.default_rng(seed)
    for k in range(8):  # a few periods of a move, the plate lagging the reference, noisy readings
        st, _ = step(st, 0.30 + 0.002 * k, 0.30 + 0.0018 * k + 1e-4 * rng.standard_normal())
    y, r = 0.30 + 0.0018 * 8, 0.30 + 0.002 * 8
    _, u_ref = step(st, r, y)
    _, u_same = step(set_params(st, jp(NEW)), r, y)
    assert float(u_same) == float(u_ref)
    moved = set_params(st, jp(other))
    m = len(s.blocks)
    np.testing.assert_allclose(np.asarray(moved.qp.H), build_qp(other, s).H[:m, :m], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(moved.qp.obs_L), build_observer(other, s).L, rtol=1e-7)
    _, u_new = step(moved, r, y)
    from mpc_throttle.control.compensation import compensation
    from mpc_throttle.control.mpc.qp import clip_reference
    th = float(st.qp.xhat[0])
    comp = lambda p: float(compensation(p, clip_reference(p, s, r, np), th, s.compensation, np))  # noqa: E731
    assert abs(comp(other) - comp(NEW)) > 0.5  # the compensation changed by more than 0.5 % of duty
    assert abs(float(u_new) - float(u_ref)) < 0.5 * abs(comp(other) - comp(NEW))
