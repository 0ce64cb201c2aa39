"""The explicit MPC table on disk (benchmarks.cache.TableStore): what is loaded is what was built,
the key follows the inputs, a damaged file is rebuilt, and the catalogue's builders use the store."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.cache import TableStore
from mpc_throttle.control import catalog
from mpc_throttle.control.mpc import ExplicitSettings, MPCSettings, build_explicit
from mpc_throttle.model.presets import load_throttle


@pytest.fixture(scope="module")
def settings():
    # a short horizon: a small table, quick to build
    return ExplicitSettings(mpc=MPCSettings(blocks=(1, 1, 2), preview=False), n_check=2000)


def _same(a, b) -> None:
    for name in ("A", "b", "g", "g0", "centre", "half", "ratios", "neighbours", "preview"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.active_sets == b.active_sets


def test_round_trip_and_key(tmp_path, settings):
    p = load_throttle("new")
    store = TableStore(tmp_path)
    built = store(p, settings)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and not list(tmp_path.glob(".*tmp*"))  # renamed into place
    _same(built, build_explicit(p, settings))  # the build is deterministic: the store adds nothing
    loaded = TableStore(tmp_path)(p, settings)  # a new process: read from disk
    _same(loaded, built)
    assert TableStore.key(p, settings) != TableStore.key(load_throttle("aged_350k"), settings)
    other = ExplicitSettings(mpc=MPCSettings(blocks=(1, 1, 3), preview=False), n_check=2000)
    assert TableStore.key(p, settings) != TableStore.key(p, other)


def test_damaged_file_is_rebuilt(tmp_path, settings):
    p = load_throttle("new")
    f = tmp_path / f"{TableStore.key(p, settings)}.npz"
    f.write_bytes(b"not a table")
    law = TableStore(tmp_path)(p, settings)
    _same(law, build_explicit(p, settings))
    _same(TableStore(tmp_path)(p, settings), law)


def test_catalogue_uses_the_store(monkeypatch, settings):
    calls = []

    def store(p, es):
        calls.append((p, es))
        return build_explicit(p, settings)

    monkeypatch.setattr(catalog, "_TABLE_STORE", None)
    catalog.set_table_store(store)
    try:
        law = catalog.jax_law("mpc", load_throttle("new"))
    finally:
        catalog.set_table_store(None)
    assert len(calls) == 1 and calls[0][0] == load_throttle("new")
    _same(law.law, build_explicit(load_throttle("new"), settings))
