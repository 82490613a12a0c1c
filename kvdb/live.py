"""The newest map of a running CANS, for a reader in another process of the same host.

:class:`LiveStore` answers "which store is current": while the run's writer (dbutil)
publishes the store in shared memory (:class:`cans.kvdb.shm.SharedStoreReader` on the segments
``cans_<run>_<writer>_*``), the newest complete generation, never a torn one; after a writer
restart it re-attaches to the new segments; while no shared store is published (the writer not
running yet, or a reader started on its own beside a run folder), a snapshot of the run's
``map.sqlite`` (:func:`cans.kvdb.persist.load_sqlite_store`), reloaded when the file changed.
Both checks happen at most every ``refresh_s``. With :meth:`LiveStore.start_background` a
thread of its own builds the index of each new generation, so a caller never waits for one.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

from cans.config.errors import InputError
from cans.kvdb.persist import load_sqlite_store

__all__ = ["LiveStore"]

_log = logging.getLogger(__name__)


class LiveStore:
    """The newest map of a run, for a process beside it: the shared-memory store its writer
    publishes, else a snapshot of ``map.sqlite`` (the module notes).

    Thread-safe: the query agent asks it on Zenoh's threads while its runner refreshes the
    agent's step-time view on the main thread.

    Parameters
    ----------
    run_id : str
        The run (names the shared segments).
    map_path : Path or None
        ``DIR/map.sqlite``.
    config : KvdbConfig
    writer : str
        The agent whose shared store is read (``dbutil``).
    refresh_s : float
        Least time between two checks for a new shared store or a changed file, seconds.
    """

    def __init__(
        self,
        run_id: str,
        map_path: Path | None,
        config: Any,
        *,
        writer: str = "dbutil",
        refresh_s: float = 0.2,
    ) -> None:
        self.run_id = run_id
        self.map_path = map_path
        self.config = config
        self.writer = writer
        self.refresh_s = refresh_s
        self.kind = "none"
        self._reader: Any = None
        self._reader_inode: int | None = None
        self._file_store: Any = None
        self._file_sig: tuple[int, ...] | None = None
        self._next_check = 0.0
        self._lock = threading.Lock()
        self._latest: Any = None  # the newest store the background thread built
        self._bg: threading.Thread | None = None
        self._bg_stop = threading.Event()

    def _ctl_path(self) -> Path | None:
        from cans.kvdb.shm import segment_prefix

        try:
            return Path("/dev/shm") / (segment_prefix(self.run_id, self.writer) + "_ctl")
        except InputError:
            return None

    def _inode(self) -> int | None:
        p = self._ctl_path()
        try:
            return None if p is None else os.stat(p).st_ino
        except FileNotFoundError:
            return None

    def _check_reader(self) -> None:
        from cans.kvdb.errors import StoreError
        from cans.kvdb.shm import SharedStoreReader

        inode = self._inode()
        if self._reader is not None and inode == self._reader_inode:
            return
        if self._reader is not None:  # the writer restarted (new segments) or went away
            self._reader.close()
            self._reader = None
        if inode is None:
            return
        try:
            self._reader = SharedStoreReader(self.run_id, self.writer)
            self._reader_inode = inode
        except (StoreError, InputError) as exc:
            _log.debug("no shared store yet: %s", exc)

    def _file_signature(self) -> tuple[int, ...] | None:
        if self.map_path is None:
            return None
        sig: list[int] = []
        for p in (self.map_path, Path(str(self.map_path) + "-wal")):
            try:
                st = os.stat(p)
                sig += [st.st_mtime_ns, st.st_size]
            except FileNotFoundError:
                if p == self.map_path:
                    return None
        return tuple(sig)

    def store(self) -> Any:
        """The current store, or None when there is no map at all yet.

        After :meth:`start_background`, the newest store its thread has built (never built
        here), or, until it built one, the current store as without it.
        """
        latest = self._latest
        if latest is not None:
            return latest
        with self._lock:
            return self._store()

    def start_background(self, period_s: float = 0.01) -> None:
        """Build the index of every new generation (or changed map file) on a thread of its
        own, checked every ``period_s`` seconds, so that :meth:`store` never builds one on the
        caller's thread.

        Why: a new generation needs a new index (:meth:`cans.kvdb.store.Store.from_arrays`),
        and the writer publishes one every cycle; built on the caller's thread, some queries
        would wait for it (the figures are in docs/decisions.md). The price: a store at most
        ``period_s`` plus one build older than the latest publication. Idempotent; :meth:`close`
        stops the thread.
        """
        ok = isinstance(period_s, (int, float)) and not isinstance(period_s, bool)
        if not (ok and math.isfinite(period_s) and period_s > 0):
            raise InputError(f"period_s: expected a finite number > 0, got {period_s!r}")
        with self._lock:
            if self._bg is not None:
                return
            self._bg_stop.clear()
            self._bg = threading.Thread(
                target=self._refresh_loop, args=(float(period_s),), name="cans-store-refresh",
                daemon=True,
            )  # fmt: skip
            self._bg.start()

    def _refresh_loop(self, period_s: float) -> None:
        logged = False
        while True:
            try:
                with self._lock:
                    s = self._store()
                if s is not None:
                    self._latest = s
            except Exception as exc:  # a corrupt snapshot or file: keep the last good store
                if not logged:
                    logged = True
                    _log.warning("store refresh failed (further failures not logged): %s", exc)
            if self._bg_stop.wait(period_s):
                return

    def _store(self) -> Any:
        from cans.kvdb.errors import StoreError

        now = time.monotonic()
        due = now >= self._next_check
        if due or self._reader is None:  # until a writer is found, look for it every time
            self._check_reader()
        if due:
            self._next_check = now + self.refresh_s
            if self._reader is None:
                sig = self._file_signature()
                if sig is not None and sig != self._file_sig:
                    try:
                        self._file_store = load_sqlite_store(self.map_path, self.config)
                        self._file_sig = sig
                    except StoreError as exc:
                        _log.warning("cannot read %s: %s", self.map_path, exc)
        if self._reader is not None:
            try:
                s = self._reader.store(self.config)
                self.kind = "shared-memory"
                return s
            except StoreError:  # nothing published yet
                pass
        if self._file_store is not None:
            self.kind = "sqlite-snapshot"
            return self._file_store
        self.kind = "none"
        return None

    def close(self) -> None:
        """Stop the background thread (if started) and detach from the shared store."""
        bg = self._bg
        if bg is not None:
            self._bg_stop.set()
            bg.join(5.0)
            self._bg = None
        with self._lock:
            if self._reader is not None:
                self._reader.close()
                self._reader = None
