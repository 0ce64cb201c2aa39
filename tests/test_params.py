"""ThrottleParams: validation messages, JSON round trip, normalised view, presets, pytree."""

import json
import math

import numpy as np
import pytest

from mpc_throttle import ParameterError, ThrottleParams, preset, preset_names
from mpc_throttle._jax import jax

NEW = preset("new")


def test_presets_exist_and_differ_as_their_assumptions_say():
    assert set(preset_names()) == {"new", "aged_350k", "hot", "cold"}
    aged, hot, cold = preset("aged_350k"), preset("hot"), preset("cold")
    assert aged.T_c > NEW.T_c and aged.m_lh_plus < NEW.m_lh_plus and aged.theta_lh > NEW.theta_lh
    # Winding resistance +0.39 %/K: hot means less motor torque per percent, cold more.
    assert hot.K < NEW.K < cold.K
    assert NEW.K == pytest.approx(0.383 * 0.12 / 1.5)
    assert NEW.K_fv == pytest.approx(0.0088 + 0.383**2 / 1.5)
    for p in (NEW, aged, hot, cold):
        # Default-position requirement: springs beat friction, so coasting returns to limp-home.
        assert p.T_c < p.m_lh_plus and p.T_c < p.m_lh_minus


@pytest.mark.parametrize(
    "change,fragment",
    [
        ({"J": -1.0}, "J"),
        ({"K": 0.0}, "must be > 0"),
        ({"T_c": float("nan")}, "finite"),
        ({"k_plus": -0.1}, "≥ 0"),
        ({"theta_lh_minus": 0.3, "theta_lh_plus": 0.2}, "theta_lh_minus"),
        ({"theta_min": 2.0}, "theta_min"),
        ({"theta_lh_plus": 1.6}, "inside the travel"),
        ({"theta_max": 85.0}, "radians, not degrees"),
    ],
)
def test_validation_names_the_problem(change, fragment):
    with pytest.raises(ParameterError, match=fragment):
        NEW.replace(**change)


def test_replace_rejects_unknown_names():
    with pytest.raises(ParameterError, match="unknown parameter"):
        NEW.replace(Tc=0.3)


def test_frozen():
    with pytest.raises(AttributeError):
        NEW.J = 1.0  # type: ignore[misc]


def test_json_round_trip(tmp_path):
    for name in preset_names():
        p = preset(name)
        assert ThrottleParams.from_json(p.to_json()) == p
        f = tmp_path / f"{name}.json"
        p.to_json(f)
        assert ThrottleParams.from_json(f) == p
        assert json.loads(f.read_text())["T_c"] == p.T_c


def test_json_errors_name_the_key(tmp_path):
    d = NEW.as_dict()
    d["friction"] = 1.0
    with pytest.raises(ParameterError, match="unknown key.*friction"):
        ThrottleParams.from_json(json.dumps(d))
    d = NEW.as_dict()
    del d["k_minus"]
    with pytest.raises(ParameterError, match="missing key.*k_minus"):
        ThrottleParams.from_json(json.dumps(d))
    d = NEW.as_dict()
    d["J"] = "heavy"
    with pytest.raises(ParameterError, match="J must be a number"):
        ThrottleParams.from_json(json.dumps(d))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ParameterError, match="not valid JSON.*line 1"):
        ThrottleParams.from_json(bad)
    with pytest.raises(ParameterError, match="cannot read"):
        ThrottleParams.from_json(tmp_path / "missing.json")


def test_normalised_view_is_scale_invariant():
    """Scaling every torque and J by c leaves the identifiable quantities unchanged (DESIGN.md)."""
    c = 2.7
    scaled = NEW.replace(J=NEW.J * c, K=NEW.K * c, K_fv=NEW.K_fv * c, T_c=NEW.T_c * c,
                         m_lh_minus=NEW.m_lh_minus * c, m_lh_plus=NEW.m_lh_plus * c,
                         k_minus=NEW.k_minus * c, k_plus=NEW.k_plus * c)
    a, b = NEW.normalised().as_dict(), scaled.normalised().as_dict()
    for k in a:
        assert a[k] == pytest.approx(b[k], rel=1e-12)
    back = ThrottleParams.from_normalised(scaled.normalised(), K=NEW.K)
    for k, v in NEW.as_dict().items():
        assert getattr(back, k) == pytest.approx(v, rel=1e-12)
    assert NEW.normalised().T_c_K == pytest.approx(NEW.T_c / NEW.K)


def test_derived_quantities():
    assert NEW.theta_lh == pytest.approx(math.radians(10.0))
    assert NEW.k_lh == pytest.approx((NEW.m_lh_plus + NEW.m_lh_minus) / math.radians(4.0))


def test_is_a_pytree_and_batches():
    leaves, treedef = jax.tree.flatten(NEW)
    assert len(leaves) == 12
    assert jax.tree.unflatten(treedef, leaves) == NEW
    doubled = jax.tree.map(lambda x: 2 * x, NEW)
    assert doubled.J == 2 * NEW.J
    batch = ThrottleParams.stack([NEW, preset("aged_350k")])
    assert batch.batch_shape == (2,)
    assert batch.unstack() == [NEW, preset("aged_350k")]
    with pytest.raises(ParameterError, match="must be finite"):
        NEW.replace(T_c=np.array([0.2, np.inf]))
