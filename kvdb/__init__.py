"""cans.kvdb: the k-vector feature database (thesis chapter IV).

``Store`` (the Object Set table and its 1-D and N-D k-vector indices), ``KVector``,
``NDIndex``, the operations of Figures IV.2-IV.4 in :mod:`cans.kvdb.ops`, SQLite durability
(:meth:`Store.open`) with its removal journal (:func:`read_removals`) and the shared-memory store in :mod:`cans.kvdb.shm`. Names are imported
lazily so that ``import cans.kvdb`` stays light (the kernels load numba).
"""

from __future__ import annotations

import importlib

__all__ = [
    "Buffer",
    "KVector",
    "REMOVAL_REASONS",
    "Removals",
    "NDIndex",
    "Rows",
    "SchemaError",
    "SharedStoreReader",
    "SharedStoreWriter",
    "Store",
    "StoreView",
    "StoreError",
    "StoreStats",
    "UnknownIdError",
    "UnknownMetricError",
    "attach",
    "read_removals",
    "unaccounted_ids",
]

_WHERE = {
    "Buffer": "cans.kvdb.ops",
    "KVector": "cans.kvdb.kvector",
    "NDIndex": "cans.kvdb.ndindex",
    "Rows": "cans.kvdb.store",
    "SchemaError": "cans.kvdb.errors",
    "SharedStoreReader": "cans.kvdb.shm",
    "SharedStoreWriter": "cans.kvdb.shm",
    "StoreView": "cans.kvdb.shm",
    "attach": "cans.kvdb.shm",
    "Store": "cans.kvdb.store",
    "StoreError": "cans.kvdb.errors",
    "StoreStats": "cans.kvdb.store",
    "UnknownIdError": "cans.kvdb.errors",
    "UnknownMetricError": "cans.kvdb.errors",
    "REMOVAL_REASONS": "cans.kvdb.persist",
    "Removals": "cans.kvdb.persist",
    "read_removals": "cans.kvdb.persist",
    "unaccounted_ids": "cans.kvdb.persist",
}


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'cans.kvdb' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
