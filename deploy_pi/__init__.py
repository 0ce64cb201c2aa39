"""The Raspberry Pi runtime and the ``deploy-pi`` command (docs/pi.md, docs/protocol.md).

Nothing is imported here: hardware modules load RPi.GPIO/smbus2 only when real hardware is
opened, so ``deploy_pi`` imports on any machine and ``--sim`` runs without them.
"""
