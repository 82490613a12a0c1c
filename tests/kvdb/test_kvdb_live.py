"""LiveStore (cans.kvdb.live): the newest map of a run, from shared memory or map.sqlite."""

from __future__ import annotations

import os
import sqlite3
import threading

import numpy as np
import pytest

from cans.config.errors import InputError
from cans.config.kvdb import KvdbConfig
from cans.kvdb.errors import StoreError
from cans.kvdb.live import LiveStore
from cans.kvdb.persist import load_sqlite_store
from cans.kvdb.store import Store

METRICS = KvdbConfig().metrics


def random_store(rng: np.random.Generator, n: int = 400) -> Store:
    s = Store(METRICS)
    vals = rng.uniform(-3, 3, size=(n, len(METRICS))).round(2)  # ties on purpose
    kinds = rng.choice(["ellipsoid", "prism"], size=n).tolist()
    s.add(vals, None, kinds, n_obs=rng.integers(1, 9, size=n))
    s.remove(rng.choice(s.ids(), size=n // 10, replace=False))
    return s


def test_store_source_reads_sqlite_and_follows_commits(tmp_path):
    path = tmp_path / "map.sqlite"
    rng = np.random.default_rng(3)
    with Store.open(path, METRICS) as s:
        s.add(rng.uniform(-1, 1, (10, len(METRICS))), None, "ellipsoid")
        s.commit()
        src = LiveStore("r1", path, KvdbConfig(), refresh_s=0.0)
        assert len(src.store()) == 10 and src.kind == "sqlite-snapshot"
        s.add(rng.uniform(-1, 1, (5, len(METRICS))), None, "prism")
        s.commit()
        np.testing.assert_array_equal(src.store().ids(), s.ids())
    assert len(load_sqlite_store(path)) == 15


def test_a_map_file_being_created_is_no_map_yet_not_an_error(tmp_path):
    # dbutil creates map.sqlite: for an instant it is empty, then it has no tables yet; a
    # reader (query, planner, match) polling it then used to raise InputError and exit 2

    path = tmp_path / "map.sqlite"
    path.touch()
    src = LiveStore("r1", path, KvdbConfig(), refresh_s=0.0)
    assert src.store() is None and src.kind == "none"
    with pytest.raises(StoreError, match="no map yet"):
        load_sqlite_store(path)
    sqlite3.connect(path).execute("PRAGMA journal_mode=WAL").fetchall()  # a file, no tables
    assert src.store() is None
    with Store.open(path, METRICS) as s:  # the writer finishes creating it
        s.add(np.zeros((2, len(METRICS))), None, "ellipsoid")
        s.commit()
        assert len(src.store()) == 2


def test_store_source_prefers_shared_memory_and_reattaches_after_a_restart():
    from cans.kvdb.shm import SharedStoreWriter, list_segments

    run = "q" + os.urandom(3).hex()
    rng = np.random.default_rng(4)
    store = random_store(rng, 30)
    src = LiveStore(run, None, KvdbConfig(), refresh_s=0.0)
    assert src.store() is None and src.kind == "none"
    w = SharedStoreWriter(run, "dbutil", store.metrics)
    try:
        w.publish(store)
        np.testing.assert_array_equal(src.store().ids(), store.ids())
        assert src.kind == "shared-memory"
        store.add(rng.uniform(-1, 1, (3, len(METRICS))), None, "prism")
        w.publish(store)
        np.testing.assert_array_equal(src.store().ids(), store.ids())
        w.close()  # dbutil died; a new one starts with another map
        other = random_store(rng, 7)
        w = SharedStoreWriter(run, "dbutil", other.metrics)
        w.publish(other)
        np.testing.assert_array_equal(src.store().ids(), other.ids())
    finally:
        src.close()
        w.close()
    assert list_segments(run) == []


def test_a_background_refresh_indexes_new_generations_off_the_callers_thread(monkeypatch):

    from cans.kvdb import shm
    from cans.kvdb.shm import SharedStoreWriter

    built_on: list[str] = []
    fail = [True]
    original = shm.Snapshot.store

    def spy(self, config=None):
        built_on.append(threading.current_thread().name)
        if len(built_on) == 2 and fail[0]:  # one corrupt generation: the thread survives it
            fail[0] = False
            raise ValueError("corrupt generation")
        return original(self, config)

    monkeypatch.setattr(shm.Snapshot, "store", spy)
    run = "b" + os.urandom(3).hex()
    rng = np.random.default_rng(5)
    store = random_store(rng, 30)
    src = LiveStore(run, None, KvdbConfig(), refresh_s=0.0)
    w = SharedStoreWriter(run, "dbutil", store.metrics)
    try:
        with pytest.raises(InputError, match="period_s"):
            src.start_background(0.0)
        for bad in (float("nan"), -1.0, True, "0.01"):
            with pytest.raises(InputError, match="period_s"):
                src.start_background(bad)
        w.publish(store)
        src.start_background(0.002)
        src.start_background(0.002)  # idempotent: one thread
        assert _wait_until(lambda: len(built_on) >= 1)
        assert _wait_until(lambda: src.store() is not None)
        np.testing.assert_array_equal(src.store().ids(), store.ids())
        for k in range(3):  # the second build fails once; the next generation still comes
            store.add(rng.uniform(-1, 1, (2, len(METRICS))), None, "prism")
            w.publish(store)
            want = store.ids()
            assert _wait_until(lambda want=want: np.array_equal(src.store().ids(), want)), (
                f"generation {k + 2} never came"
            )
        assert set(built_on) == {"cans-store-refresh"}, built_on  # never on this thread
        assert src.kind == "shared-memory"
        assert sum(t.name == "cans-store-refresh" for t in threading.enumerate()) == 1
    finally:
        src.close()
        w.close()
    assert not any(t.name == "cans-store-refresh" for t in threading.enumerate())


def _wait_until(pred, timeout=5.0):
    import time

    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True
