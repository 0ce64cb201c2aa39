"""Controllers with one interface (see :mod:`.base`)."""
