"""The throttle reference α_ref(t) of a drive cycle, with an ideal throttle, cached on disk.

Every controller benchmark needs the same α_ref traces, and a trace depends only on the cycle data,
the chain settings, the output rate and the code that makes it.  :func:`reference_trace` hashes
exactly those (SHA-256 of the cycle samples, ``repr`` of the frozen :class:`ChainSettings`, the
rate and resampling method, the package version and :data:`MODEL_REVISION`) and keeps the trace
in ``$MPC_THROTTLE_CACHE``, else ``$XDG_CACHE_HOME/mpc-throttle``, else
``~/.cache/mpc-throttle``.  Files are written to a temporary name and renamed (atomic on POSIX),
so parallel runs never read half a file; an unreadable file is recomputed.

Setpoint shaping: the ECU of :mod:`.ecu` has no torque-rate shaping, so every controller tracking
the raw α_ref shows the same ≈ 0.75° RMS error (physics, not control).  The benchmark limits the
setpoint gradient as a production throttle task does
(:func:`mpc_throttle.control.setpoint.shape_reference`), tracks the shaped reference, and also
reports the error against the raw α_ref.

Resampling: the ECU computes α_ref once per model period h (100 Hz); ``method="hold"`` keeps each
value for its period (what a 2 ms throttle task sees from a 10 ms ECU task), ``"linear"``
interpolates between the period starts (smoother, but anticipates by up to h).
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from benchmarks.cache import cache_dir
from benchmarks.vehicle.cycles import DriveCycle, cycle
from mpc_throttle.model.timing import CONTROL_RATE_HZ

__all__ = ["ReferenceTrace", "reference_trace", "cache_dir", "cache_key", "resample_reference", "MODEL_REVISION"]

#: Bump when the chain's equations change, so cached traces of older code are not reused.
MODEL_REVISION = "chain-3"


class ReferenceTrace(NamedTuple):
    """Times [s] and plate-angle reference α_ref [rad] at the requested rate."""

    t: np.ndarray
    alpha_ref: np.ndarray


def _check_rate(rate_hz: float, method: str) -> None:
    if not (isinstance(rate_hz, (int, float)) and np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive number of samples per second (e.g. 500), got {rate_hz!r}")
    if method not in ("hold", "linear"):
        raise ValueError(f"method must be 'hold' or 'linear', got {method!r}")


def cache_key(c: DriveCycle, settings, rate_hz: float, method: str = "hold") -> str:
    """Hex SHA-256 of everything a trace depends on."""
    from mpc_throttle import __version__

    h = hashlib.sha256()
    for part in (b"alpha_ref", MODEL_REVISION.encode(), __version__.encode(), c.digest_bytes(),
                 repr(settings).encode(), repr(float(rate_hz)).encode(), method.encode()):
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h.hexdigest()


def resample_reference(t_model: np.ndarray, alpha_model: np.ndarray, model_rate_hz: float, rate_hz: float,
                       method: str = "hold") -> ReferenceTrace:
    """α_ref at rate_hz from the model-rate samples (value k applies on [t_k, t_k + h))."""
    _check_rate(rate_hz, method)
    duration = t_model[-1] - t_model[0] + 1.0 / model_rate_hz
    n = int(np.floor(duration * rate_hz + 1e-9))
    t = t_model[0] + np.arange(n) / rate_hz
    if method == "hold":
        idx = np.clip(np.floor((t - t_model[0]) * model_rate_hz + 1e-9).astype(int), 0, len(alpha_model) - 1)
        return ReferenceTrace(t, alpha_model[idx])
    return ReferenceTrace(t, np.interp(t, t_model, alpha_model))


def _write_atomic(path: Path, **arrays: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def reference_trace(c: DriveCycle | str, rate_hz: float = CONTROL_RATE_HZ, settings=None, method: str = "hold",
                    use_cache: bool = True) -> ReferenceTrace:
    """α_ref(t) [rad] of cycle c with an ideal throttle, at rate_hz, from the cache when present."""
    from benchmarks.vehicle.drive_sim import ChainSettings, simulate

    _check_rate(rate_hz, method)
    c = cycle(c) if not isinstance(c, DriveCycle) else c
    s = settings if settings is not None else ChainSettings()
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", c.name)[:40]
    path = cache_dir() / "alpha_ref" / f"{stem}-{cache_key(c, s, rate_hz, method)[:24]}.npz"
    if use_cache and path.exists():
        try:
            with np.load(path) as data:
                return ReferenceTrace(data["t"], data["alpha_ref"])
        except (OSError, ValueError, KeyError):
            pass  # unreadable or partial: recompute and overwrite below
    run = simulate(c, s)
    trace = resample_reference(run.t, run["alpha_ref"], s.rate_hz, rate_hz, method)
    if use_cache:
        _write_atomic(path, t=trace.t, alpha_ref=trace.alpha_ref)
    return trace
