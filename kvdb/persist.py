"""Durability of the store: SQLite in WAL mode (used through :meth:`Store.open`).

Schema (one file per map, e.g. ``map.sqlite`` in a run folder)::

    features(id INTEGER PRIMARY KEY, kind TEXT CHECK (kind IN ('ellipsoid', 'prism', 'area')),
             "<metric>" REAL ..., "<metric>_sigma" REAL ..., n_obs INTEGER, last_seen REAL)
    cans_meta(key TEXT PRIMARY KEY, value TEXT)   -- schema_version, metrics (JSON), next_id
    removals(id INTEGER PRIMARY KEY, reason TEXT, survivor INTEGER, stamp_s REAL, unix_s REAL)

``removals`` is the journal of removed features (issue 15): every id that left ``features``
by :meth:`Store.remove`, with the reason (``prune``, ``merge``, ``loop_merge`` or
``removed``), the surviving feature of a merge (NULL otherwise), the caller's map time
(``stamp_s``, NULL when not given) and the wall-clock time of the removal (``unix_s``). Its
rows are written in the transaction that deletes the features, so for every committed state
of the file ``ids ever committed = ids in features ∪ ids in removals`` (ids are never reused).
A file written before the journal existed gets an empty table when it is opened for writing.

One value column and one uncertainty column per metric, in the store's order. SQLite folds
the case of column names, so when two metric names differ only by case (``b`` the axis and
``B`` blue) both columns of the later one get the suffix ``__<column number>``.

Every :meth:`Store.commit` writes the rows changed since the last one and deletes the removed
ones in a single transaction; in WAL mode with ``synchronous=NORMAL`` a committed transaction
survives the death of the process (SIGKILL included: the WAL is already in the operating
system's hands), and ``FULL`` also survives a power cut. Opening checks the file
(``PRAGMA quick_check``) and the schema, and raises :class:`~cans.kvdb.errors.StoreError`
(or :class:`~cans.kvdb.errors.SchemaError`) instead of ever returning an empty map.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cans.config.errors import InputError
from cans.config.kvdb import KvdbConfig
from cans.imaging.features import FEATURE_KINDS
from cans.kvdb.errors import SchemaError, StoreError

__all__ = [
    "REMOVAL_REASONS",
    "Removals",
    "SCHEMA_VERSION",
    "SqliteBackend",
    "column_names",
    "is_store_file",
    "load_sqlite_store",
    "read_feature_rows",
    "read_removals",
    "unaccounted_ids",
]

SCHEMA_VERSION = 1
_KINDS = FEATURE_KINDS
#: Reasons a removal is journaled with (``removed``: none given).
REMOVAL_REASONS = ("prune", "merge", "loop_merge", "removed")
_REMOVALS_DDL = (
    "CREATE TABLE IF NOT EXISTS removals (id INTEGER PRIMARY KEY, "
    "reason TEXT NOT NULL CHECK (reason IN ('prune', 'merge', 'loop_merge', 'removed')), "
    "survivor INTEGER, stamp_s REAL, unix_s REAL NOT NULL)"
)


@dataclass(frozen=True)
class Removals:
    """The removal journal of a store file (see the module notes), ascending id.

    Attributes
    ----------
    ids : numpy.ndarray
        (k,) int64 removed feature ids.
    reasons : tuple of str
        One of :data:`REMOVAL_REASONS` per id.
    survivors : numpy.ndarray
        (k,) int64 id of the feature a merged one lives on in, -1 for other removals.
    stamp_s : numpy.ndarray
        (k,) float64 map time given with the removal, seconds (NaN: none).
    unix_s : numpy.ndarray
        (k,) float64 wall-clock time of the removal, seconds since the epoch.
    """

    ids: np.ndarray
    reasons: tuple[str, ...]
    survivors: np.ndarray
    stamp_s: np.ndarray
    unix_s: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])


def _store_file(path: str | Path) -> Path:
    p = Path(path)
    return p / "map.sqlite" if p.is_dir() else p


def _connect_ro(path: Path) -> sqlite3.Connection:
    if not path.is_file():
        raise StoreError(f"{path}: no such store file")
    try:
        return sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10.0)
    except sqlite3.Error as exc:
        raise StoreError(f"{path}: cannot open as SQLite ({exc})") from None


def read_removals(path: str | Path) -> Removals:
    """The removal journal of the store file ``path`` (or of ``map.sqlite`` in a run folder).

    Reads the last committed state (read-only; a running writer is not disturbed). A file
    without the journal (written before it existed) gives an empty one.

    Raises
    ------
    StoreError
        No such file, or not a readable SQLite file.

    Examples
    --------
    >>> r = read_removals(run_dir)  # doctest: +SKIP
    >>> dict(zip(r.ids.tolist(), r.reasons))  # doctest: +SKIP
    {17: 'prune', 21: 'merge'}
    """
    p = _store_file(path)
    con = _connect_ro(p)
    try:
        have = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        rows = (
            con.execute(
                "SELECT id, reason, survivor, stamp_s, unix_s FROM removals ORDER BY id"
            ).fetchall()
            if "removals" in have
            else []
        )
    except sqlite3.DatabaseError as exc:
        raise StoreError(f"{p}: cannot read the removal journal ({exc})") from None
    finally:
        con.close()
    n = len(rows)
    return Removals(
        ids=np.fromiter((r[0] for r in rows), dtype=np.int64, count=n),
        reasons=tuple(r[1] for r in rows),
        survivors=np.fromiter((-1 if r[2] is None else r[2] for r in rows), np.int64, count=n),
        stamp_s=np.fromiter((np.nan if r[3] is None else r[3] for r in rows), float, count=n),
        unix_s=np.fromiter((r[4] for r in rows), dtype=np.float64, count=n),
    )


def unaccounted_ids(path: str | Path, committed) -> np.ndarray:
    """The ids of ``committed`` that are neither in the store file nor in its journal.

    The check of issue 15: for a file that only ever lost features through
    :meth:`Store.remove`, every id ever committed is present or journaled, so the result is
    empty. ``committed``: ids known to have been committed (e.g. read from the file earlier).
    Returns them ascending (int64).
    """
    ids = np.unique(np.asarray(committed, dtype=np.int64).reshape(-1))
    p = _store_file(path)
    con = _connect_ro(p)
    try:
        present = np.fromiter(
            (r[0] for r in con.execute("SELECT id FROM features")), dtype=np.int64
        )
    except sqlite3.DatabaseError as exc:
        raise StoreError(f"{p}: cannot read the features table ({exc})") from None
    finally:
        con.close()
    gone = read_removals(p).ids
    return ids[~np.isin(ids, present) & ~np.isin(ids, gone)]


def column_names(metrics: Sequence[str]) -> tuple[list[str], list[str]]:
    """The value and uncertainty column names of ``metrics`` (see the module notes)."""
    seen: set[str] = set()
    vals, sigs = [], []
    for j, name in enumerate(metrics):
        key = name.lower()
        suffix = f"__{j}" if key in seen else ""
        seen.add(key)
        vals.append(f"{name}{suffix}")
        sigs.append(f"{name}_sigma{suffix}")
    return vals, sigs


def _q(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


class SqliteBackend:
    """The SQLite file of one store (private to :class:`~cans.kvdb.store.Store`)."""

    def __init__(self, path: Path, con: sqlite3.Connection, metrics: tuple[str, ...]) -> None:
        self.path = path
        self.con = con
        self.metrics = metrics
        self.vcols, self.scols = column_names(metrics)
        cols = ["id", "kind", *self.vcols, *self.scols, "n_obs", "last_seen"]
        self._insert = (
            f"INSERT OR REPLACE INTO features ({', '.join(map(_q, cols))}) "
            f"VALUES ({', '.join('?' * len(cols))})"
        )

    @classmethod
    def open(
        cls, path: str | Path, metrics: Sequence[str] | None, config: KvdbConfig
    ) -> SqliteBackend:
        """Open or create ``path``; check the file and its metric columns."""
        path = Path(path)
        if path.is_dir():
            raise StoreError(f"{path}: is a folder, expected an SQLite file")
        existed = path.exists() and path.stat().st_size > 0
        if not existed and metrics is None:
            raise InputError(f"metrics: required to create the new store file {path}")
        want = None if metrics is None else tuple(metrics)
        try:
            con = sqlite3.connect(str(path), isolation_level=None, timeout=10.0)
        except sqlite3.Error as exc:
            raise StoreError(f"{path}: cannot open as SQLite ({exc})") from None
        try:
            mode = con.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StoreError(f"{path}: could not switch to WAL mode (got {mode!r})")
            con.execute(f"PRAGMA synchronous={config.sqlite_synchronous}")
            if existed:
                check = con.execute("PRAGMA quick_check").fetchall()
                if check != [("ok",)]:
                    raise StoreError(f"{path}: corrupt SQLite file ({check[0][0]})")
            tables = {
                r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
            }
            if "features" not in tables:
                if tables:
                    raise StoreError(
                        f"{path}: an SQLite file without a 'features' table (tables: {sorted(tables)})"
                    )
                if want is None:
                    raise InputError(f"metrics: required to create the new store file {path}")
                backend = cls(path, con, want)
                backend._create()
                return backend
            metrics_file = cls._read_metrics(con, path)
            if want is not None and want != metrics_file:
                raise SchemaError(
                    f"{path}: the file's metric columns {list(metrics_file)} do not match the "
                    f"requested metrics {list(want)}"
                )
            backend = cls(path, con, metrics_file)
            backend._check_columns()
            if "removals" not in tables:  # a file from before the journal
                with backend._tx():
                    con.execute(_REMOVALS_DDL)
            return backend
        except sqlite3.DatabaseError as exc:
            con.close()
            raise StoreError(f"{path}: not a readable CANS store ({exc})") from None
        except BaseException:
            con.close()
            raise

    @staticmethod
    def _read_metrics(con: sqlite3.Connection, path: Path) -> tuple[str, ...]:
        try:
            meta = dict(con.execute("SELECT key, value FROM cans_meta").fetchall())
        except sqlite3.OperationalError:
            raise StoreError(f"{path}: a 'features' table without 'cans_meta'") from None
        try:
            version = int(meta["schema_version"])
            metrics = json.loads(meta["metrics"])
        except (KeyError, ValueError, TypeError):
            raise StoreError(f"{path}: missing or unreadable cans_meta entries") from None
        if version != SCHEMA_VERSION:
            raise StoreError(f"{path}: schema version {version}, expected {SCHEMA_VERSION}")
        if not isinstance(metrics, list) or not all(isinstance(m, str) for m in metrics):
            raise StoreError(f"{path}: cans_meta 'metrics' is not a list of names")
        return tuple(metrics)

    def _create(self) -> None:
        cols = ", ".join(f"{_q(c)} REAL NOT NULL" for c in (*self.vcols, *self.scols))
        with self._tx():
            self.con.execute(
                "CREATE TABLE features (id INTEGER PRIMARY KEY, "
                "kind TEXT NOT NULL CHECK (kind IN (" + ", ".join(f"'{k}'" for k in _KINDS) + ")), "
                f"{cols}, n_obs INTEGER NOT NULL, last_seen REAL NOT NULL)"
            )
            self.con.execute("CREATE TABLE cans_meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
            self.con.execute(_REMOVALS_DDL)
            self.con.executemany(
                "INSERT INTO cans_meta VALUES (?, ?)",
                [
                    ("schema_version", str(SCHEMA_VERSION)),
                    ("metrics", json.dumps(list(self.metrics))),
                    ("next_id", "0"),
                ],
            )

    def _check_columns(self) -> None:
        have = [r[1] for r in self.con.execute("PRAGMA table_info(features)")]
        want = ["id", "kind", *self.vcols, *self.scols, "n_obs", "last_seen"]
        if [h.lower() for h in have] != [w.lower() for w in want]:
            raise SchemaError(
                f"{self.path}: features columns {have} do not match the metrics "
                f"{list(self.metrics)} (expected {want})"
            )

    class _Tx:
        def __init__(self, con: sqlite3.Connection) -> None:
            self.con = con

        def __enter__(self):
            self.con.execute("BEGIN IMMEDIATE")
            return self.con

        def __exit__(self, exc_type, exc, tb):
            if exc_type is None:
                self.con.execute("COMMIT")
            else:
                self.con.execute("ROLLBACK")

    def _tx(self) -> SqliteBackend._Tx:
        return SqliteBackend._Tx(self.con)

    def load(self) -> dict[str, np.ndarray]:
        """Every row as the arrays of :meth:`Store.from_arrays`."""
        m = len(self.metrics)
        cols = ", ".join(map(_q, ["id", "kind", *self.vcols, *self.scols, "n_obs", "last_seen"]))
        try:
            rows = self.con.execute(f"SELECT {cols} FROM features ORDER BY id").fetchall()
            next_id = self.con.execute("SELECT value FROM cans_meta WHERE key='next_id'").fetchone()
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: cannot read the features table ({exc})") from None
        n = len(rows)
        try:
            ids = np.fromiter((r[0] for r in rows), dtype=np.int64, count=n)
            kinds = np.fromiter((_KINDS.index(r[1]) for r in rows), dtype=np.int8, count=n)
            num = np.array([r[2:] for r in rows], dtype=np.float64).reshape(n, 2 * m + 2)
            nxt = int(next_id[0]) if next_id else 0
        except (ValueError, TypeError) as exc:
            raise StoreError(f"{self.path}: a features row is not valid ({exc})") from None
        if n and not np.isfinite(num).all():
            raise StoreError(f"{self.path}: the features table holds NULL or non-finite values")
        return {
            "ids": ids,
            "kinds": kinds,
            "values": num[:, :m],
            "sigmas": num[:, m : 2 * m],
            "n_obs": num[:, 2 * m].astype(np.int64),
            "last_seen": num[:, 2 * m + 1],
            "next_id": np.array([nxt], dtype=np.int64),
        }

    def write(
        self,
        rows: dict[str, np.ndarray],
        deleted: np.ndarray,
        next_id: int,
        journal: list[tuple] | None = None,
    ) -> None:
        """Upsert ``rows``, delete ``deleted`` ids and journal the removals ``journal``
        (``(id, reason, survivor or None, stamp_s or None, unix_s)`` tuples) in one
        transaction."""
        ids = rows["ids"].tolist()
        kinds = [_KINDS[k] for k in rows["kinds"].tolist()]
        vals = rows["values"].tolist()
        sigs = rows["sigmas"].tolist()
        nobs = rows["n_obs"].tolist()
        seen = rows["last_seen"].tolist()
        data = [
            (i, k, *v, *s, no, t)
            for i, k, v, s, no, t in zip(ids, kinds, vals, sigs, nobs, seen, strict=True)
        ]
        try:
            with self._tx() as con:
                if deleted.size:
                    con.executemany(
                        "DELETE FROM features WHERE id = ?", [(int(i),) for i in deleted]
                    )
                if journal:
                    con.executemany(
                        "INSERT OR REPLACE INTO removals VALUES (?, ?, ?, ?, ?)", journal
                    )
                if data:
                    con.executemany(self._insert, data)
                con.execute("UPDATE cans_meta SET value = ? WHERE key = 'next_id'", (str(next_id),))
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: commit failed ({exc})") from None

    def close(self) -> None:
        """Close the connection (checkpointing the WAL)."""
        try:
            self.con.close()
        except sqlite3.Error:
            pass


def is_store_file(path: str | Path) -> bool:
    """Whether ``path`` is an SQLite file with the store's ``cans_meta`` table (a map CANS
    wrote), without opening it for writing; False for JSON, foreign SQLite or unreadable files."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            if not fh.read(16).startswith(b"SQLite format 3"):
                return False
        con = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
    except (OSError, sqlite3.Error):
        return False
    try:
        return (
            con.execute(
                "SELECT 1 FROM sqlite_master WHERE type='table' AND name='cans_meta'"
            ).fetchone()
            is not None
        )
    except sqlite3.DatabaseError:
        return False
    finally:
        con.close()


def load_sqlite_store(path: str | Path, config: KvdbConfig | None = None):
    """A :class:`~cans.kvdb.store.Store` holding the rows of the SQLite map ``path``, in memory.

    The file is only read (no commit on close), so a running writer keeps sole write access;
    the store's metrics are the file's.

    Parameters
    ----------
    path : str or Path
        A ``map.sqlite`` written by CANS.
    config : KvdbConfig, optional
        Index settings of the in-memory store (defaults if omitted).

    Raises
    ------
    StoreError
        The file is missing, empty or still without its tables (a writer creating it), corrupt,
        or not a CANS store.
    """
    from cans.kvdb.store import Store

    p = Path(path)
    if not p.is_file():
        raise StoreError(f"{p}: no map file")
    cfg = config or KvdbConfig()
    try:
        backend = SqliteBackend.open(p, None, cfg)
    except InputError:  # empty, or no tables yet: the writer is creating it right now
        raise StoreError(f"{p}: holds no map yet (being created?)") from None
    try:
        arrays = backend.load()
        metrics = backend.metrics
    finally:
        backend.close()
    return Store.from_arrays(metrics, arrays, cfg)


def read_feature_rows(path: str | Path, columns: Sequence[str]) -> list[tuple]:
    """Rows ``(id, kind, *columns)`` of the table ``features`` of an SQLite map, by ascending id.

    Read-only and without the store's schema checks, so it also reads a foreign map that keeps
    the thesis's Object Set table (``kind`` as text or as the object type id 0/1).

    Raises
    ------
    DataError
        The file does not open as SQLite, has no table ``features``, lacks one of the columns,
        or cannot be read (the message names the file and the missing columns).
    """
    from cans.config.errors import DataError

    p = Path(path)
    try:
        con = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise DataError(f"{p}: cannot open as SQLite ({exc})") from None
    try:
        cols = [r[1] for r in con.execute("PRAGMA table_info(features)")]
        if not cols:
            raise DataError(f"{p}: no table 'features'")
        missing = [c for c in ("id", "kind", *columns) if c not in cols]
        if missing:
            raise DataError(f"{p}: table 'features' lacks columns {missing}")
        return con.execute(
            "SELECT id, kind, " + ", ".join(_q(c) for c in columns) + " FROM features ORDER BY id"
        ).fetchall()
    except sqlite3.DatabaseError as exc:
        raise DataError(f"{p}: not a readable SQLite map ({exc})") from None
    finally:
        con.close()
