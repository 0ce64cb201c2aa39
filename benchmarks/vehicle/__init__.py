"""The vehicle chain: drive cycles, driver, ECU, engine, driveline and vehicle, the whole chain in
JAX (:mod:`.drive_sim`) and the throttle reference α_ref it produces (:mod:`.reference`)."""
