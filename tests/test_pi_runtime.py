"""The runtime assembled once (deploy_pi.runtime): LoopConfig refuses what it does not know,
build_loop wires the same loop for the CLI, the benchmark and the tests, health.json is truthful."""

import json
import math

import pytest
from pi_faults import RaisesAfter

from deploy_pi import protocol as P
from deploy_pi.cli import main
from deploy_pi.link import PiLink, open_pty_pair
from deploy_pi.runtime import LoopConfig, LoopConfigError, build_loop
from deploy_pi.safety import Fault, SafetySettings
from deploy_pi.sim import VirtualClock
from mpc_throttle.model.presets import preset

DEG = math.pi / 180


def test_an_unknown_key_in_loop_json_is_refused_with_one_line(tmp_path, capsys):
    cfg = tmp_path / "loop.json"
    cfg.write_text(json.dumps({"controller": "pid", "rt_prio": 50}), encoding="utf-8")
    with pytest.raises(LoopConfigError, match=r"unknown key 'rt_prio'; the keys are controller, .*rt_priority"):
        LoopConfig.from_json(cfg)
    rc = main(["run", "--sim", "--config", str(cfg), "--duration", "0.1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "rt_prio" in err[0] and str(cfg) in err[0] and "rt_priority" in err[0]


@pytest.mark.parametrize("key,value,expected", [
    ("rt_priority", "50", "integer 1…99"), ("rt_priority", 0, "integer 1…99"), ("lock_memory", 1, "true or false"),
    ("controller", "lqr", "one of"), ("rate_sps", 500, "475 or 860"), ("overrun_ms", -1, "> 0"),
    ("reference", "zigzag", "steps"), ("telemetry_every", 0.5, "integer ≥ 1"), ("port", "", "path"),
])
def test_a_bad_value_names_the_key_and_what_is_expected(key, value, expected):
    with pytest.raises(LoopConfigError, match=f"x.json: {key} must be .*{expected}"):
        LoopConfig.from_dict({key: value}, source="x.json")


def test_the_bundle_loop_json_is_a_valid_config(tmp_path):
    from deploy_pi.deploy import build_bundle

    build_bundle(tmp_path / "b", preset("new"), "pid", {"mode": "onboard"})
    cfg = LoopConfig.from_json(tmp_path / "b" / "loop.json")
    assert cfg.controller == "pid" and cfg.rt_priority == 50 and cfg.log == "run.csv"


def test_run_with_a_config_uses_its_values(tmp_path, capsys):
    (tmp_path / "params.json").write_text(preset("hot").to_json(), encoding="utf-8")
    (tmp_path / "loop.json").write_text(json.dumps({"controller": "pid", "params": "params.json",
                                                    "reference": "hold:40", "health": "health.json",
                                                    "overrun_ms": 500}), encoding="utf-8")
    rc = main(["run", "--sim", "--config", str(tmp_path / "loop.json"), "--duration", "1.0"])
    assert rc == 0, capsys.readouterr()
    h = json.loads((tmp_path / "health.json").read_text())  # relative to the config's directory
    assert h["faults"] == 0 and abs(h["theta_deg"] - 40.0) < 1.5


def test_health_json_is_truthful_after_a_law_exception(tmp_path):
    clock = VirtualClock()
    cfg = LoopConfig(health=str(tmp_path / "health.json"), reference="hold:30")
    law = RaisesAfter(100, KeyError("gain table"))
    rt = build_loop(cfg, sim=True, law=law, spin_s=0.0, freeze_gc=False, clock=clock, sleep=clock.sleep)
    rt.run(0.5)
    h = json.loads((tmp_path / "health.json").read_text())
    assert h["faults"] == int(Fault.OUTPUT) and h["fault_names"] == ["OUTPUT"] and h["armed"] is False
    assert "KeyError" in h["fault_reports"][0] and h["cycles"] == 250


def _sticky():
    p = preset("new")
    return p.replace(T_c=1.05 * max(p.m_lh_plus, p.m_lh_minus))


def test_the_return_check_at_loop_start_keeps_a_sticky_throttle_coasted():
    """return_check in the config: a throttle whose friction beats the springs latches RETURN
    before the first cycle, never drives, and CLEAR_FAULTS does not clear it."""
    clock = VirtualClock()
    host, pi_end, _ = open_pty_pair()
    duties = []

    def on_cycle(loop, k):
        duties.append(loop.rt_gpio.u)
        host.write(P.encode_reference(k, 40.0))
        if k == 100:
            host.write(P.encode_command(0, P.Command.CLEAR_FAULTS))

    rt = build_loop(LoopConfig(return_check=True), sim=True, params=preset("new"), sim_params=_sticky(),
                    link=PiLink(pi_end), safety=SafetySettings(link_timeout_s=0.1), spin_s=0.0,
                    freeze_gc=False, armed=True, clock=clock, sleep=clock.sleep, on_cycle=on_cycle)
    rt.loop.rt_gpio = rt.rig.gpio
    rt.run(0.6)
    host.close()
    assert rt.monitor.latched & Fault.RETURN and "limp-home return check failed" in rt.monitor.reports[0].detail
    assert duties and all(u == 0.0 for u in duties)
    # the same with a healthy throttle arms and drives
    clock = VirtualClock()
    rt = build_loop(LoopConfig(return_check=True, reference="hold:40"), sim=True, spin_s=0.0, freeze_gc=False,
                    clock=clock, sleep=clock.sleep)
    rt.run(1.0)
    assert rt.monitor.ok and rt.return_check_result.passed and abs(rt.rig.sim.theta / DEG - 40.0) < 1.0


def test_the_log_takes_its_name_only_when_the_run_ends(tmp_path):
    """While the loop runs the log grows under a temporary name; the previous run's log is not
    truncated by a new run (and a run that is discarded leaves it as it was)."""
    from deploy_pi.ring import LogDrain, LogRing

    log = tmp_path / "run.csv"
    log.write_text("previous run\n")
    ring = LogRing(64)
    drain = LogDrain(ring, str(log))
    ring.push(0.0, 1.0, 0.2)
    assert log.read_text() == "previous run\n"
    drain.discard()
    assert log.read_text() == "previous run\n" and sorted(p.name for p in tmp_path.iterdir()) == ["run.csv"]
    drain = LogDrain(ring, str(log))
    ring.push(0.002, 1.0, 0.2)
    drain.close()
    assert log.read_text().startswith("time_s,u_pct,theta_deg") and len(list(tmp_path.iterdir())) == 1
