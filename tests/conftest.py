"""Test settings: float64 JAX (the plant's stiction test and the QP agreement need it)."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import mpc_throttle._jax  # noqa: E402,F401  (enables jax_enable_x64 before any test builds arrays)
