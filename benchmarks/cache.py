"""Where the benchmarks keep what they can reuse: the α_ref traces, JAX's compiled loops and the
explicit MPC tables; and how XLA compiles the loops (:func:`use_loop_kernels`).

``$MPC_THROTTLE_CACHE``, else ``$XDG_CACHE_HOME/mpc-throttle``, else ``~/.cache/mpc-throttle``.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

__all__ = ["cache_dir", "use_compilation_cache", "use_table_cache", "TableStore", "use_loop_kernels",
           "loop_kernel_flags", "LOOP_KERNEL_BYTES"]

#: XLA:CPU's backend option: a while loop whose buffers total fewer bytes than this is compiled into
#: one kernel (XLA's small-while-loop hoisting) instead of one runtime call per operation and step
_SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
#: the threshold :func:`use_loop_kernels` sets [bytes]: above every closed loop of the benchmarks (a
#: chunk of 5000 periods × 300 lanes of inputs and outputs is ~100 MB), so each scan is one kernel
LOOP_KERNEL_BYTES = 10**9


def loop_kernel_flags(xla_flags: str) -> str:
    """``XLA_FLAGS`` with the one-kernel loops of :func:`use_loop_kernels` added; unchanged when the
    flags already set XLA's backend options (the user's choice stands)."""
    if "xla_backend_extra_options" in xla_flags:
        return xla_flags
    return f"{xla_flags} --xla_backend_extra_options={_SMALL_LOOP_OPTION}={LOOP_KERNEL_BYTES}".strip()


def use_loop_kernels() -> None:
    """Compile each closed-loop scan into one CPU kernel (must run before JAX's first computation).

    XLA:CPU runs a compiled program as a sequence of runtime calls, one per fused operation; a
    control period of the closed loop is some 70 of them (law, plant substeps, sensors), each
    costing far more than its arithmetic on a few lanes, so a sequential run is set by that fixed
    cost (measured, docs/benchmarks.md: the PID loop 10.1 → 0.8 µs of CPU per period on one lane,
    STR 53.6 → 10.8 µs on ten).  XLA hoists a while loop below a byte threshold into one kernel;
    this raises the threshold above the benchmarks' loops.  Loops holding a scatter or a custom call
    stay as they are.  The figures are the same closed loop to rounding (the two code paths round
    transcendental functions differently).
    """
    os.environ["XLA_FLAGS"] = loop_kernel_flags(os.environ.get("XLA_FLAGS", ""))


def cache_dir() -> Path:
    """The cache directory (see the module doc for the order of the environment variables)."""
    env = os.environ.get("MPC_THROTTLE_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "mpc-throttle"


def use_compilation_cache(enabled: bool = True) -> str | None:
    """Turn JAX's persistent compilation cache on (in the user's cache directory:
    ``$MPC_THROTTLE_CACHE``, else ``$XDG_CACHE_HOME/mpc-throttle``, else ``~/.cache/mpc-throttle``,
    subfolder ``jax``), so a second run of the same matrix loads its compiled loops instead of
    compiling them; returns the directory (None when ``enabled`` is False).  Every compiled function
    is kept (no minimum compile time or size): the loops of a run are few and each is worth it.
    """
    if not enabled:
        return None
    from mpc_throttle._jax import jax

    path = cache_dir() / "jax"
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return str(path)


class TableStore:
    """Explicit MPC tables on disk: ``store(params, settings) -> ExplicitLaw``.

    A table costs tens of seconds to build and depends only on the calibration, the
    ``ExplicitSettings`` and the code that builds it, so it is kept in ``<cache>/explicit`` as one
    ``.npz`` named by the SHA-256 of those inputs (the parameters' JSON, the settings' repr and the
    source of :mod:`mpc_throttle.control.mpc`: a change to the QP or the exploration builds anew).
    Written to a temporary file and renamed into place, so concurrent runs never read half a
    table; an unreadable file is rebuilt.  Tables are also kept in memory for the process.
    """

    _FIELDS = ("A", "b", "g", "g0", "centre", "half", "ratios", "neighbours", "preview")

    def __init__(self, path: Path):
        self.path = Path(path)
        self._memo: dict[str, Any] = {}

    @staticmethod
    def key(params: Any, settings: Any) -> str:
        import mpc_throttle.control.mpc as pkg

        h = hashlib.sha256()
        h.update(json.dumps(params.as_dict(), sort_keys=True).encode())
        h.update(repr(settings).encode())
        for f in sorted(Path(pkg.__file__).parent.glob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
        return h.hexdigest()

    def __call__(self, params: Any, settings: Any) -> Any:
        import numpy as np

        from mpc_throttle.control.mpc import ExplicitLaw, build_explicit
        from mpc_throttle.model.files import atomic_output

        k = self.key(params, settings)
        if k in self._memo:
            return self._memo[k]
        f = self.path / f"{k}.npz"
        law = None
        if f.is_file():
            try:
                with np.load(f, allow_pickle=False) as z:
                    flat, lens = z["active_flat"], z["active_len"]
                    ends = np.cumsum(lens)
                    active = tuple(tuple(int(v) for v in flat[e - n:e]) for e, n in zip(ends, lens))
                    law = ExplicitLaw(*(z[n] for n in self._FIELDS[:7]), active, z["neighbours"], z["preview"])
            except (OSError, KeyError, ValueError):
                law = None
        if law is None:
            law = build_explicit(params, settings)
            self.path.mkdir(parents=True, exist_ok=True)
            arrays = {n: np.asarray(getattr(law, n)) for n in self._FIELDS}
            arrays["active_flat"] = np.array([v for a in law.active_sets for v in a], dtype=np.int64)
            arrays["active_len"] = np.array([len(a) for a in law.active_sets], dtype=np.int64)
            with atomic_output(f) as tmp:
                np.savez(tmp, **arrays)
        self._memo[k] = law
        return law


def use_table_cache(enabled: bool = True) -> str | None:
    """Keep the explicit MPC tables the catalogue builds on disk (``<cache>/explicit``, see
    :class:`TableStore`); with ``enabled`` False they are built in the process (memoised).
    Returns the directory or None."""
    from mpc_throttle.control.catalog import set_table_store

    if not enabled:
        set_table_store(None)
        return None
    store = TableStore(cache_dir() / "explicit")
    set_table_store(store)
    return str(store.path)
