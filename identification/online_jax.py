"""The online estimator of :mod:`.online` bound to ``jax.numpy``: for loops under ``jit``/``scan``/``vmap``.

The algorithm, its constants and the regression row are those of :mod:`.online` (written once on an
array namespace); this module only binds them to JAX and packs them as an estimator in the shape
of :class:`mpc_throttle.control.base.Estimator` (a structural protocol: nothing here imports
``control``).  State is a pytree (:class:`~.online.OnlineState`), every function is pure and free
of Python control flow on traced values, so one estimator vmaps over a fleet of throttles inside
the closed-loop kernel (a batched state from ``jax.vmap(lambda _: est.init)``, or the same state
broadcast).

Per-step form: ``step(est, u, theta) -> (est, params, publish)``.

Block form (what the benchmark kernel runs; same numbers): the rows of a publication block are
formed without the estimate, so the RLS of a block can run after it on its accepted rows only:

    est, row = sample(est, u, theta)        # every sample: buffers, gate, regression row
    est, params, publish = close(est, rows) # after ``period`` samples: RLS on the rows, the offer

``period`` samples of ``sample`` and one ``close`` give the state and publication of ``period``
samples of ``step`` (a test checks it), while the 9×9 solves run once per accepted row instead of
every sample (under ``vmap`` a ``lax.cond`` evaluates both branches).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

from mpc_throttle._jax import jax, jnp
from mpc_throttle.model.params import ThrottleParams
from mpc_throttle.model.timing import CONTROL_PERIOD_S

from . import online as core
from .online import OnlineConstants, OnlineSettings, OnlineState, Row

__all__ = ["OnlineJax", "online_estimator", "jax_adaptation", "estimate", "estimate_std", "OnlineJaxError"]


class OnlineJaxError(ValueError):
    """Bad arguments for the JAX online estimator."""


class OnlineJax(NamedTuple):
    """The online estimator as values and pure functions (an ``Estimator`` of control.base).

    Attributes:
        init: the state at the prior.  period: samples per publication block.
        step, sample, close: see the module docstring.  constants: the :class:`OnlineConstants`.
        figures: names of the estimate vector (``mpc_throttle.model.params.IDENTIFIABLE``).
    """

    init: OnlineState
    step: Callable[[OnlineState, Any, Any], tuple[OnlineState, ThrottleParams, Any]]
    period: int
    sample: Callable[[OnlineState, Any, Any], tuple[OnlineState, Row]]
    close: Callable[[OnlineState, Row], tuple[OnlineState, ThrottleParams, Any]]
    constants: OnlineConstants
    figures: tuple[str, ...] = core.FIGURES


def online_estimator(prior: ThrottleParams, settings: OnlineSettings | None = None) -> OnlineJax:
    """The estimator for one prior throttle (its K and end stops are kept in what it publishes)."""
    if settings is None:
        settings = OnlineSettings()
    try:
        c = core.build_constants(prior, settings)
    except core.OnlineError as exc:
        raise OnlineJaxError(str(exc)) from None

    def params_of(v) -> ThrottleParams:
        return c.prior.with_vector(v, core.FIGURES)

    def run_if(pred, f, x):
        """f(x) where pred, else x; under vmap f runs only when some lane needs it (a cond would
        evaluate it for every lane)."""
        return jax.lax.while_loop(lambda cr: cr[0], lambda cr: (jnp.asarray(False), f(cr[1])),
                                  (jnp.asarray(pred), x))[1]

    def step(est: OnlineState, u, theta):
        est, publish = core.step(c, est, u, theta, jnp, run_if)
        return est, params_of(est.published), publish

    def sample(est: OnlineState, u, theta):
        est = core.shift(c, est, u, theta, jnp)
        row = core.regression_row(c, est, jnp)
        return core.count_rejected(c, est, row), row

    def close(est: OnlineState, rows: Row):
        ok = jnp.asarray(rows.ok)
        order = jnp.argsort(~ok, stable=True)  # the rows that passed the gates first, in order
        n_ok = jnp.sum(ok.astype(jnp.int64))

        def body(carry):
            i, st = carry
            j = order[i]
            return i + 1, core.update_row(c, st, jax.tree.map(lambda a: a[j], rows), jnp)

        _, est = jax.lax.while_loop(lambda cr: cr[0] < n_ok, body, (jnp.asarray(0, jnp.int64), est))
        est = run_if(jnp.any(core.search_due(c, est, jnp)), lambda x: core.kink_search(c, x, jnp), est)
        est, publish = core.close_block(c, core.judged(c, est, jnp), jnp)
        return est, params_of(est.published), publish

    return OnlineJax(core.init_state(c, jnp), step, c.publish_every, sample, close, c)


def jax_adaptation(prior: ThrottleParams, dt: float = CONTROL_PERIOD_S,
                   settings: OnlineSettings | None = None, sensor_age_s: float | None = None) -> OnlineJax:
    """:func:`online_estimator` for a loop of period ``dt`` [s] (``settings.dt`` must equal it) whose
    angle sample is ``sensor_age_s`` old at the control instant (default: ``settings``' value)."""
    if settings is None:
        settings = OnlineSettings(dt=float(dt))
    if sensor_age_s is not None and isinstance(settings, OnlineSettings):
        settings = dataclasses.replace(settings, sensor_age_s=float(sensor_age_s))
    if not isinstance(settings, OnlineSettings):
        raise OnlineJaxError(f"settings must be an OnlineSettings, got {type(settings).__name__}")
    elif settings.dt != dt:
        raise OnlineJaxError(f"settings.dt = {settings.dt!r} s but dt = {dt!r} s: pass dt=settings.dt "
                             "(or settings with the loop's period)")
    return online_estimator(prior, settings)


def estimate(est: OnlineJax, state: OnlineState) -> Any:
    """The current (unblended) estimate projected onto the physical box, order ``est.figures``."""
    return core.estimate(est.constants, state, jnp)


def estimate_std(est: OnlineJax, state: OnlineState) -> Any:
    """Standard deviations of the estimate (the sandwich covariance, :func:`~.online.covariance`),
    order ``est.figures``."""
    return core.std(est.constants, state, jnp)
