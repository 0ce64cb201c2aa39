"""Where the benchmarks keep what they can reuse: the α_ref traces and JAX's compiled loops.

``$MPC_THROTTLE_CACHE``, else ``$XDG_CACHE_HOME/mpc-throttle``, else ``~/.cache/mpc-throttle``.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir", "use_compilation_cache"]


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
