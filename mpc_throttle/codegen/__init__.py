"""C code generation of the throttle MPC for the Raspberry Pi loop.

* :mod:`.osqp_c` — OSQP 1.x ``codegen(..., parameters='matrices', compile=False)`` plus a small C
  wrapper that maps the QP parameter p to (q, u) and pushes new matrices; built with gcc.
* :mod:`.explicit_c` — the explicit (piecewise-affine) law emitted as plain C.
* :mod:`.casadi_c` — CasADi-generated C of the observer, compensation and QP parameter (the rest
  of a period), from the same Python functions the laws use.
* :mod:`.build` — gcc and ctypes: compile a shared library and load it.
* :mod:`.loop` — run the generated C from the Python loop behind the laws' interfaces.

Nothing here is imported by ``mpc_throttle`` at import time.
"""
