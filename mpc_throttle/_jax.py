"""JAX import with 64-bit floats enabled.

Every module of the package that uses JAX imports it from here.  The plant's stiction test
compares the velocity with exactly zero, identification differentiates through long simulations,
and the MPC must agree with OSQP to 1e-5 in u: all of that wants float64, so importing any JAX
part of mpc-throttle switches JAX to 64-bit (``jax_enable_x64``), as diffrax's tests do.
"""

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

from mpc_throttle.model.params import register_pytree  # noqa: E402  (the pytree needs jax loaded)

register_pytree()

__all__ = ["jax", "jnp"]
