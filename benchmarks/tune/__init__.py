"""Controller tuning by gradient through the closed loop of the smooth JAX model, over a fleet.

* :mod:`.space`: the tuned parameters of a controller family in an unconstrained space z ∈ ℝⁿ and
  the documented map z → settings (the hand rule is z = 0);
* :mod:`.smooth_loop`: the closed loop (law + a smooth plant: Coulomb friction with sticking in a
  smoothed time-stepping form, or the tanh model of :mod:`mpc_throttle.model.smooth`) as a
  checkpointed ``lax.scan``, vmapped over throttles × reference windows;
* :mod:`.mpc_law`: the MPC with traced weights and observer noise, its QP solved in JAX with the
  KKT derivative on the active set;
* :mod:`.cost`: the closed-loop cost (tracking, smoothed effort and reversals, step penalties, the
  stability bound on the linearised loop), mean or CVaR over the fleet;
* :mod:`.tuner`: optax on the cost (whole batch or minibatches), the Nelder–Mead baseline, and
  validation of the result on the exact plant (:mod:`benchmarks.loop.kernel`).

The hand rules stay in :mod:`mpc_throttle.control.tuning`; the tuner moves away from them.
"""
