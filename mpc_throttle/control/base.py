"""The one controller interface shared by PID, STR, MRAC and MPC.

A controller is a *law* — a frozen settings value — plus pure functions on an explicit state:

    state = law.init(params, y0, r0)            # state carries the parameters in use
    state, u = law.step(state, r, y)            # r, y: reference and measured angle [rad]; u [%]
    state = law.set_params(state, params)       # new ThrottleParams, taken without a bump in u

``step`` must be a pure function of its arguments so that the same law runs inside ``jax.jit`` /
``lax.scan`` over a drive cycle and ``vmap`` over scenarios (state is a pytree, e.g. a NamedTuple)
and, through :class:`ControllerRunner`, in the Pi loop.  Where a law keeps a second, plain-Python
implementation for the Pi (no JAX on the target), a test shows both agree step by step.

Angles are in radians and u in percent duty, saturated to [−100, 100].

An *estimator* (:class:`Estimator`) is the other half of an adaptive loop: it watches (u, y) and
publishes parameters that reach the law through ``set_params``.  The protocol is structural, so
``identification`` implements it without importing this package.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

from ..model.params import ThrottleParams

__all__ = ["ControllerLaw", "ControllerRunner", "Estimator", "U_MAX"]

U_MAX = 100.0


@runtime_checkable
class ControllerLaw(Protocol):
    """What every controller law provides (settings are attributes of the law itself)."""

    name: str

    def init(self, params: ThrottleParams, y0: float, r0: float) -> Any:
        """The initial state for a plate at y0 [rad] with reference r0 [rad]."""
        ...

    def step(self, state: Any, r: Any, y: Any) -> tuple[Any, Any]:
        """One control period: (new state, u [%])."""
        ...

    def set_params(self, state: Any, params: ThrottleParams) -> Any:
        """Take new parameters (e.g. from an estimator) without a bump in u."""
        ...


@runtime_checkable
class Estimator(Protocol):
    """An online estimator as values and pure functions (jit/scan/vmap-compatible).

    Per-step form, every control period, after the law's step:

        state, params, publish = est.step(state, u, y)    # u [%] applied from now on, y [rad] now

    ``params`` is the :class:`ThrottleParams` published so far (the new one when ``publish``);
    a loop passes it to ``law.set_params`` when ``publish`` is true.

    Block form (same numbers, cheaper under ``vmap``): publications fall only on the last sample of
    every block of ``period`` samples counted from the start, so a loop may run

        state, row = est.sample(state, u, y)              # each of the block's ``period`` samples
        state, params, publish = est.close(state, rows)   # rows stacked over the block

    ``init`` is the state at the prior (a pytree; batch it with ``jax.vmap`` for a fleet).
    """

    init: Any
    period: int
    step: Callable[[Any, Any, Any], tuple[Any, ThrottleParams, Any]]
    sample: Callable[[Any, Any, Any], tuple[Any, Any]]
    close: Callable[[Any, Any], tuple[Any, ThrottleParams, Any]]


class ControllerRunner:
    """A thin stateful wrapper for a loop: ``u = runner.update(r, y)``.

    ``step_fn``, ``set_params_fn`` and ``init_fn`` may be the law's own ``step``/``set_params``/
    ``init`` or faster plain-Python forms of the same law.
    """

    def __init__(self, law: ControllerLaw, params: ThrottleParams, y0: float, r0: float | None = None,
                 step_fn: Any = None, set_params_fn: Any = None, init_fn: Any = None):
        self.law = law
        self.state = (init_fn or law.init)(params, y0, y0 if r0 is None else r0)
        self._step = step_fn or law.step
        self._set_params = set_params_fn or law.set_params

    def update(self, r: float, y: float, target: float | None = None) -> float:
        """One period; ``target``: the α_ref the setpoint limit heads to, for laws that take the
        preview (``step(state, r, y, target=)``: MPC, explicit MPC, PID), None: (r, y) only."""
        if target is None:
            self.state, u = self._step(self.state, r, y)
        else:
            self.state, u = self._step(self.state, r, y, target=target)
        return float(u)

    def set_params(self, params: ThrottleParams) -> None:
        self.state = self._set_params(self.state, params)
