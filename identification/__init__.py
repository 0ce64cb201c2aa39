"""Throttle parameter identification (spec ch. 4 and 6); see docs/identification.md.

Modules (nothing is imported here, so ``import identification.online`` stays light on the Pi):
``logs`` (the CSV log), ``regressors`` (the linear regression of the throttle equation),
``hysteresis`` (spec ch. 4), ``batch_ls``, ``online`` (RLS for the loop), ``kalman`` (EKF/UKF),
``mhe``, ``experiment`` (inputs and simulated logs), ``result``, ``cli`` (``throttle-ident``).
"""
