"""The result every estimator returns: K-normalised figures with uncertainty, and ThrottleParams.

Only K-normalised quantities are identifiable from (u, θ) data (DESIGN.md); the result holds them
with their standard deviations, says which ones the data determined (the rest are the prior's),
and turns them into :class:`ThrottleParams` with K held at a given value (default: the prior's).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, fields
from typing import Any

from mpc_throttle.model.params import NormalisedParams, ThrottleParams

__all__ = ["IdentResult", "NORMALISED_UNITS", "normalised_from", "relative_errors"]

#: Unit of each normalised figure (torques over K are in % duty).
NORMALISED_UNITS = {
    "J_K": "%·s²/rad", "K_fv_K": "%·s/rad", "T_c_K": "%", "m_lh_minus_K": "%", "m_lh_plus_K": "%",
    "k_minus_K": "%/rad", "k_plus_K": "%/rad", "theta_lh_minus": "rad", "theta_lh_plus": "rad",
    "theta_min": "rad", "theta_max": "rad",
}


def normalised_from(prior: ThrottleParams, **values: float) -> NormalisedParams:
    """The prior's normalised figures with some replaced (unknown names are an error)."""
    base = prior.normalised().as_dict()
    unknown = set(values) - set(base)
    if unknown:
        raise ValueError(f"unknown normalised figure(s) {sorted(unknown)}; known: {list(base)}")
    base.update({k: float(v) for k, v in values.items()})
    return NormalisedParams(**base)


@dataclass(frozen=True)
class IdentResult:
    """What an identification returns.

    Attributes:
        method: the estimator's name.
        normalised: the K-normalised figures (identified ones from the data, others the prior's).
        std: standard deviation of each identified figure, same units.
        identified: names of the figures the data determined.
        K: the motor gain [N·m/%] used to build absolute parameters.
        diagnostics: method-specific extras (residual RMS, sample counts, fitted lines...).
    """

    method: str
    normalised: NormalisedParams
    std: dict[str, float]
    identified: tuple[str, ...]
    K: float
    diagnostics: dict[str, Any] = field(default_factory=dict)

    @property
    def params(self) -> ThrottleParams:
        """Absolute parameters with K held at :attr:`K`."""
        return ThrottleParams.from_normalised(self.normalised, self.K)

    def figure(self, name: str) -> float:
        return float(getattr(self.normalised, name))

    @property
    def not_identifiable(self) -> tuple[str, ...]:
        """Figures the method tried to estimate that the log did not determine (the prior's kept)."""
        tried = self.diagnostics.get("estimated", ())
        return tuple(n for n in tried if n not in self.identified)

    def describe(self) -> str:
        """A table of the figures, with ±1σ, in degrees for angles, then what the log could not give
        and which samples were rejected."""
        lines = [f"method: {self.method}   (torques over K, K held at {self.K:.5g} N·m/%)"]
        unident = set(self.not_identifiable)
        for f in fields(NormalisedParams):
            name = f.name
            v = self.figure(name)
            unit = NORMALISED_UNITS[name]
            src = ("" if name in self.identified else
                   "   (NOT IDENTIFIABLE from this log: prior's value)" if name in unident else
                   "   (prior, not estimated)")
            s = self.std.get(name)
            if unit == "rad":
                sd = f" ± {math.degrees(s):.4f}" if s is not None else ""
                lines.append(f"{name:>15} = {math.degrees(v):10.3f}{sd} °{src}")
            else:
                sd = f" ± {s:.3g} ({100 * s / abs(v):.1f} %)" if s is not None and v != 0 else ""
                lines.append(f"{name:>15} = {v:10.5g}{sd} {unit}{src}")
        for key in ("not_identified", "screen"):
            text = self.diagnostics.get(key)
            if isinstance(text, str) and text:
                lines += text.splitlines()
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary: normalised figures, std, identified, K and the absolute parameters."""
        diag = {k: v for k, v in self.diagnostics.items() if isinstance(v, (int, float, str, bool))}
        return {"method": self.method, "K": self.K, "normalised": self.normalised.as_dict(),
                "std": dict(self.std), "identified": list(self.identified),
                "params": self.params.as_dict(), "diagnostics": diag}

    def write_report(self, path: str | os.PathLike[str]) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(self.to_dict(), fh, indent=2)
            fh.write("\n")


def relative_errors(result: IdentResult, truth: ThrottleParams) -> dict[str, float]:
    """Relative error of every identified figure (absolute error in rad for angles)."""
    t = truth.normalised()
    out = {}
    for name in result.identified:
        ref = float(getattr(t, name))
        v = result.figure(name)
        out[name] = v - ref if NORMALISED_UNITS[name] == "rad" else (v - ref) / ref
    return out
