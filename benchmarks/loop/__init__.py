"""The closed-loop runs: the JAX kernel (controller, plant, sensors, reference → trace) and what
runs on it (the benchmark matrix, coupled vehicle runs, the step suite, sensitivity), with the
figures computed from the traces (:mod:`.metrics`) and the drift scenarios (:mod:`.scenarios`)."""
