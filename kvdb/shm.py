"""The store in shared memory: one writer, any number of readers in other processes.

In ``realtime`` runs the database utility agent (the single writer) publishes the Object Set
table after each cycle; the other agents attach by name and take consistent snapshots.

Segments (``multiprocessing.shared_memory``; on Linux files under ``/dev/shm``) are named
``cans_<run>_<agent>_...`` (:func:`segment_prefix`), so :func:`cleanup_run` and
:func:`cleanup_agent` can remove every segment of a run, or of one dead agent, by name:

- ``<prefix>_ctl`` (4 KiB), the control block: a seqlock counter, the published generation,
  the active slot, the two slot segment names and the metric names (JSON);
- ``<prefix>_s<slot>_<k>``, two data slots (a double buffer), each a 64-byte header
  (magic, seqlock counter, generation, rows, metrics, next id) followed by the arrays
  ``ids kinds n_obs last_seen values sigmas`` at 64-byte aligned offsets. A slot that is too
  small is replaced by a new segment with the next ``k`` (old names are never reused).

Protocol (a seqlock per block, double buffered). The writer fills the slot that is *not*
active: it makes the slot's counter odd, writes header and arrays, makes it even, then does
the same on the control block to switch the active slot and generation. A reader reads the
control block between two equal even counter values, attaches the active slot, checks that
its counter is even and its generation the expected one, copies the arrays, and re-reads the
counter: if it changed (the writer came round to this slot again) the copy is dropped and the
reader starts over. So a reader only ever returns a copy equal to one published generation,
never a torn mix; it never blocks the writer. Ordering relies on the stores of one process
reaching memory in program order (x86-64 TSO, which is what CANS runs on).

Python 3.11 registers every attached segment with the process's resource tracker, which
unlinks it when the process exits; readers therefore unregister what they attach
(``resource_tracker.unregister(shm._name, "shared_memory")``). The writer keeps its own
segments registered, so they disappear with it even after SIGKILL, and the supervisor's
:func:`cleanup_agent` / :func:`cleanup_run` removes anything left.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path

import numpy as np

from cans.config.errors import InputError
from cans.config.validation import check_array
from cans.kvdb.errors import StoreError

__all__ = [
    "SharedStoreReader",
    "SharedStoreWriter",
    "Snapshot",
    "StoreView",
    "attach",
    "cleanup_agent",
    "cleanup_run",
    "list_segments",
    "segment_prefix",
    "shared_stores",
]

_MAGIC_CTL = 0x43414E53_4354_4C31  # "CANS" "CT" "L1"
_MAGIC_SLOT = 0x43414E53_534C_4F54
_CTL_SIZE = 4096
_NAME_OFF = 64
_NAME_LEN = 120
_META_OFF = 320
_HDR = 64
_SHM_DIR = Path("/dev/shm")
#: Names of the segments created by writers of this process (see _attach).
_OWNED: set[str] = set()
_TOKEN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9.-]{0,63}$")


def segment_prefix(run_id: str, agent: str) -> str:
    """The name prefix of the segments of ``agent`` in run ``run_id``.

    Both must be 1-64 characters of letters, digits, ``.`` and ``-`` (starting with a letter
    or digit), so that prefixes of different runs and agents never collide.
    """
    for label, value in (("run_id", run_id), ("agent", agent)):
        if not isinstance(value, str) or not _TOKEN.match(value):
            raise InputError(f"{label}: expected 1-64 letters, digits, '.' or '-', got {value!r}")
    return f"cans_{run_id}_{agent}"


def list_segments(run_id: str, agent: str | None = None) -> list[str]:
    """Names of the existing segments of a run (or of one agent of it), sorted."""
    if agent is None:
        segment_prefix(run_id, "x")
        pre = f"cans_{run_id}_"
    else:
        pre = segment_prefix(run_id, agent) + "_"
    if not _SHM_DIR.is_dir():
        return []
    return sorted(p.name for p in _SHM_DIR.iterdir() if p.name.startswith(pre))


def _unlink(name: str) -> bool:
    try:
        os.unlink(_SHM_DIR / name)
        return True
    except FileNotFoundError:
        return False


def cleanup_agent(run_id: str, agent: str) -> list[str]:
    """Remove every segment of ``agent`` in ``run_id``; returns the names removed."""
    return [n for n in list_segments(run_id, agent) if _unlink(n)]


def cleanup_run(run_id: str) -> list[str]:
    """Remove every segment of run ``run_id``; returns the names removed."""
    return [n for n in list_segments(run_id) if _unlink(n)]


_TABLE = ("ids", "kinds", "n_obs", "last_seen", "values", "sigmas")


def _layout(
    n: int, m: int, indexed: bool = False
) -> tuple[dict[str, tuple[int, np.dtype, tuple[int, ...]]], int]:
    spec = [
        ("ids", np.int64, (n,)),
        ("kinds", np.int8, (n,)),
        ("n_obs", np.int64, (n,)),
        ("last_seen", np.float64, (n,)),
        ("values", np.float64, (n, m)),
        ("sigmas", np.float64, (n, m)),
    ]
    if indexed:
        # the static 1-D k-vector of every metric over the published rows (for StoreView):
        # sorted values, their row numbers, the k-vector, and the line (m, q) of each
        spec += [
            ("kv_ys", np.float64, (m, n)),
            ("kv_rows", np.int32, (m, n)),
            ("kv_k", np.int32, (m, n)),
            ("kv_mq", np.float64, (m, 2)),
        ]
    off = _HDR
    out = {}
    for name, dt, shape in spec:
        dt = np.dtype(dt)
        out[name] = (off, dt, shape)
        size = dt.itemsize * int(np.prod(shape))
        off += (size + 63) // 64 * 64
    return out, off


@dataclass(frozen=True)
class Snapshot:
    """One published generation of the table (private copies)."""

    generation: int
    metrics: tuple[str, ...]
    arrays: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.arrays["ids"].shape[0])

    def store(self, config=None):
        """A :class:`~cans.kvdb.store.Store` holding this snapshot (index built here)."""
        from cans.kvdb.store import Store

        return Store.from_arrays(self.metrics, self.arrays, config)


class SharedStoreWriter:
    """The single writer of a shared store (the database utility agent).

    Parameters
    ----------
    run_id, agent : str
        Name the segments (see :func:`segment_prefix`).
    metrics : sequence of str
        Metric names of the store that will be published.
    """

    def __init__(self, run_id: str, agent: str, metrics) -> None:
        self.prefix = segment_prefix(run_id, agent)
        self.metrics = tuple(metrics)
        meta = json.dumps(list(self.metrics)).encode()
        if _META_OFF + len(meta) > _CTL_SIZE:
            raise InputError(f"metrics: {len(self.metrics)} names do not fit the control block")
        name = self.prefix + "_ctl"
        _unlink(name)  # a stale block of a dead previous writer
        self._ctl = shared_memory.SharedMemory(name=name, create=True, size=_CTL_SIZE)
        _OWNED.add(name)
        self._cw = np.frombuffer(self._ctl.buf, dtype=np.uint64, count=8)
        self._cw[:] = 0
        self._ctl.buf[_META_OFF : _META_OFF + len(meta)] = meta
        self._cw[5] = len(meta)
        self._cw[4] = len(self.metrics)
        self._cw[0] = _MAGIC_CTL
        self._slots: list[shared_memory.SharedMemory | None] = [None, None]
        self._views: list[np.ndarray | None] = [None, None]
        self._k = 0
        self.generation = 0

    @property
    def names(self) -> list[str]:
        """Names of the segments currently held."""
        return [self._ctl.name] + [s.name for s in self._slots if s is not None]

    def _slot(self, i: int, need: int) -> shared_memory.SharedMemory:
        seg = self._slots[i]
        if seg is not None and seg.size >= need:
            return seg
        if seg is not None:
            self._views[i] = None
            seg.close()
            seg.unlink()
            _OWNED.discard(seg.name)
        self._k += 1
        seg = shared_memory.SharedMemory(
            name=f"{self.prefix}_s{i}_{self._k}", create=True, size=max(4096, need + need // 2)
        )
        _OWNED.add(seg.name)
        self._slots[i] = seg
        self._views[i] = np.frombuffer(seg.buf, dtype=np.uint64, count=8)
        self._views[i][:] = 0
        return seg

    def publish(self, store) -> int:
        """Publish the live table of ``store`` (a :class:`~cans.kvdb.store.Store`)."""
        if tuple(store.metrics) != self.metrics:
            raise InputError(
                f"store metrics {list(store.metrics)} differ from the shared ones {list(self.metrics)}"
            )
        return self.publish_arrays(store.to_arrays())

    def publish_arrays(self, arrays: dict[str, np.ndarray], *, index: bool = True) -> int:
        """Publish table arrays (``ids kinds n_obs last_seen values sigmas next_id``).

        With ``index`` (default) the slot also holds a static k-vector of every metric over
        the published rows, which :class:`StoreView` readers search in place (building it
        costs about 0.3 ms per metric per 10^4 rows here, in the writer).
        """
        n = int(np.asarray(arrays["ids"]).shape[0])
        m = len(self.metrics)
        layout, need = _layout(n, m, index)
        arrays = dict(arrays)
        for key in _TABLE:
            a = np.asarray(arrays[key])
            if a.shape != layout[key][2]:
                raise InputError(f"{key}: expected shape {layout[key][2]}, got {a.shape}")
        if index:
            arrays.update(_static_index(np.asarray(arrays["values"], dtype=np.float64)))
        active = int(self._cw[3])
        i = 1 - active if self.generation else 0
        seg = self._slot(i, need)
        hv = self._views[i]
        gen = self.generation + 1
        hv[1] += 1  # odd: writing
        hv[2] = gen
        hv[3] = n
        hv[4] = m
        hv[5] = int(np.asarray(arrays.get("next_id", [0])).reshape(-1)[0])
        hv[6] = 1 if index else 0
        for key, (off, dt, shape) in layout.items():
            dst = np.frombuffer(seg.buf, dtype=dt, count=int(np.prod(shape)), offset=off)
            dst[:] = np.asarray(arrays[key], dtype=dt).reshape(-1)
            del dst
        hv[0] = _MAGIC_SLOT
        hv[1] += 1  # even: done
        name = seg.name.encode()
        cw = self._cw
        cw[1] += 1
        self._ctl.buf[_NAME_OFF + i * _NAME_LEN : _NAME_OFF + (i + 1) * _NAME_LEN] = name.ljust(
            _NAME_LEN, b"\0"
        )
        cw[3] = i
        cw[2] = gen
        cw[1] += 1
        self.generation = gen
        return gen

    def close(self, unlink: bool = True) -> None:
        """Release (and by default remove) every segment."""
        self._cw = None
        self._views = [None, None]
        for seg in [*self._slots, self._ctl]:
            if seg is None:
                continue
            seg.close()
            if unlink:
                try:
                    seg.unlink()
                except FileNotFoundError:
                    pass
                _OWNED.discard(seg.name)
        self._slots = [None, None]

    def __enter__(self) -> SharedStoreWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _static_index(values: np.ndarray) -> dict[str, np.ndarray]:
    """The static 1-D k-vector of every column of ``values`` (n, m), rows = table positions."""
    from cans.kvdb.kvector import KVector

    n, m = values.shape
    rows = np.arange(n, dtype=np.int32)
    ys = np.empty((m, n))
    rs = np.empty((m, n), dtype=np.int32)
    ks = np.empty((m, n), dtype=np.int32)
    mq = np.empty((m, 2))
    for j in range(m):
        kv = KVector(values[:, j], rows, key_dtype=np.float64, _trusted=True)
        ys[j], rs[j], ks[j] = kv.ys, kv.rows, kv.k
        mq[j] = kv.m, kv.q
    return {"kv_ys": ys, "kv_rows": rs, "kv_k": ks, "kv_mq": mq}


def _attach(name: str) -> shared_memory.SharedMemory:
    seg = shared_memory.SharedMemory(name=name, create=False)
    # Python 3.11: an attached segment is registered with this process's resource tracker,
    # which would unlink it when we exit; the writer owns it. (A writer in this same process
    # registered it already; the tracker keeps one entry, which must stay.)
    if name not in _OWNED:
        resource_tracker.unregister(seg._name, "shared_memory")
    return seg


class SharedStoreReader:
    """A reader of a shared store, in any process.

    Parameters
    ----------
    run_id, agent : str
        The writer's run and agent (see :func:`segment_prefix`).

    Raises
    ------
    StoreError
        No writer's control block exists under that name, or it is not a CANS block.
    """

    def __init__(self, run_id: str, agent: str, *, max_retries: int = 100000) -> None:
        self.prefix = segment_prefix(run_id, agent)
        self._ctl: shared_memory.SharedMemory | None = None
        self._cw: np.ndarray | None = None
        self._seg: shared_memory.SharedMemory | None = None
        self._segv: np.ndarray | None = None
        try:
            self._ctl = _attach(self.prefix + "_ctl")
        except FileNotFoundError:
            raise StoreError(f"no shared store {self.prefix!r} (is the writer running?)") from None
        except ValueError:  # "cannot mmap an empty file": the writer is creating it right now
            raise StoreError(f"shared store {self.prefix!r} is being created") from None
        self._cw = np.frombuffer(self._ctl.buf, dtype=np.uint64, count=8)
        if int(self._cw[0]) != _MAGIC_CTL:  # the writer fills the block, the magic last
            self.close()
            raise StoreError(
                f"shared memory {self.prefix}_ctl is not a CANS control block "
                "(or its writer is still creating it)"
            )
        nmeta = int(self._cw[5])
        self.metrics = tuple(json.loads(bytes(self._ctl.buf[_META_OFF : _META_OFF + nmeta])))
        self.max_retries = int(max_retries)
        self.retries = 0
        self._cache: tuple[int, object] | None = None

    def _control(self) -> tuple[int, int, str] | None:
        cw = self._cw
        s1 = int(cw[1])
        if s1 & 1:
            return None
        gen = int(cw[2])
        slot = int(cw[3])
        raw = bytes(
            self._ctl.buf[_NAME_OFF + slot * _NAME_LEN : _NAME_OFF + (slot + 1) * _NAME_LEN]
        )
        if int(cw[1]) != s1:
            return None
        return gen, slot, raw.rstrip(b"\0").decode()

    def _use(self, name: str) -> bool:
        if self._seg is not None and self._seg.name == name:
            return True
        self._drop_segment()
        try:
            self._seg = _attach(name)
        except FileNotFoundError:
            return False
        self._segv = np.frombuffer(self._seg.buf, dtype=np.uint64, count=8)
        return True

    def _drop_segment(self) -> None:
        self._segv = None
        if self._seg is not None:
            self._seg.close()
            self._seg = None

    @property
    def generation(self) -> int:
        """The latest published generation (0: none yet)."""
        return int(self._cw[2])

    def read(self) -> Snapshot:
        """A private copy of the latest published generation (never a torn one).

        Raises
        ------
        StoreError
            Nothing has been published yet, or no consistent copy after ``max_retries``.
        """
        for _ in range(self.max_retries):
            snap = self._try_read()
            if snap is not None:
                return snap
            self.retries += 1
        raise StoreError(
            f"shared store {self.prefix!r}: no consistent copy after {self.max_retries} tries"
        )

    def _try_read(self) -> Snapshot | None:
        ctl = self._control()
        if ctl is None:
            return None
        gen, _, name = ctl
        if gen == 0:
            raise StoreError(f"shared store {self.prefix!r}: nothing published yet")
        if not self._use(name):
            if not (_SHM_DIR / (self.prefix + "_ctl")).exists():
                # the writer closed (its slots and control block unlinked): retrying cannot
                # succeed, and 100 000 failed attaches held a stopping reader for seconds
                raise StoreError(f"shared store {self.prefix!r}: its writer is gone")
            return None
        hv = self._segv
        t1 = int(hv[1])
        if t1 & 1 or int(hv[2]) != gen or int(hv[0]) != _MAGIC_SLOT:
            return None
        n = int(hv[3])
        m = int(hv[4])
        next_id = int(hv[5])
        layout, need = _layout(n, m, bool(hv[6]))
        if m != len(self.metrics) or need > self._seg.size:
            return None
        out = {}
        for key in _TABLE:
            off, dt, shape = layout[key]
            src = np.frombuffer(self._seg.buf, dtype=dt, count=int(np.prod(shape)), offset=off)
            out[key] = src.reshape(shape).copy()
            del src
        if int(hv[1]) != t1:
            return None
        out["next_id"] = np.array([next_id], dtype=np.int64)
        return Snapshot(gen, self.metrics, out)

    def store(self, config=None):
        """A :class:`~cans.kvdb.store.Store` of the latest generation (rebuilt only when it
        changed since the last call)."""
        gen = self.generation
        if self._cache is not None and self._cache[0] == gen:
            return self._cache[1]
        snap = self.read()
        s = snap.store(config)
        self._cache = (snap.generation, s)
        return s

    def close(self) -> None:
        """Detach (never unlinks: the writer owns the segments)."""
        self._drop_segment()
        self._cw = None
        if self._ctl is not None:
            self._ctl.close()
            self._ctl = None

    def __enter__(self) -> SharedStoreReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class StoreView:
    """A read-only view of a shared store, searched in place (no copy of the table).

    For a process of its own beside a running CANS on the same host: it attaches the
    writer's segments by name and answers every call from the latest published generation,
    reading the table and the static k-vectors the writer published with it (see
    :meth:`SharedStoreWriter.publish_arrays`) directly in shared memory. Each call runs
    between two reads of the slot's seqlock counter and is run again when the writer came
    round to that slot meanwhile, so an answer is always that of one published generation
    (:attr:`last_generation`), never of a torn mix; the compiled search never reads outside
    the arrays, even on memory being rewritten. The writer never waits for a view.

    Use :func:`attach` to make one.

    Attributes
    ----------
    metrics : tuple of str
        The metric names, in column order.
    last_generation : int
        Generation of the last answer (0 before the first call).
    retries : int
        Calls run again because the writer rewrote the slot meanwhile.
    """

    def __init__(self, run_id: str, agent: str = "dbutil", *, max_retries: int = 100000) -> None:
        self._reader = SharedStoreReader(run_id, agent, max_retries=max_retries)
        self.metrics = self._reader.metrics
        self._col = {n: j for j, n in enumerate(self.metrics)}
        self.max_retries = int(max_retries)
        self.retries = 0
        self.last_generation = 0
        # the slot segments attached, newest last: both slots of the double buffer stay
        # attached, so a new generation costs new views but no new mapping
        self._segs: dict[str, shared_memory.SharedMemory] = {}
        # (segment name, generation, views, slot header, slot counter, control counter)
        self._cache: tuple | None = None

    # ---------------------------------------------------------------- attach and validate
    def _drop(self) -> None:
        self._cache = None  # the views go first: a segment with exported buffers cannot close
        for seg in self._segs.values():
            try:
                seg.close()
            except BufferError:  # an array of a caller still points into it: the mapping
                pass  # goes when that array does
        self._segs = {}

    def __del__(self) -> None:
        # a view left open: release the mappings before the segments' own finalisers run
        try:
            self._drop()
        except Exception:  # interpreter shutdown: nothing left to do
            pass

    def _segment(self, name: str) -> shared_memory.SharedMemory | None:
        seg = self._segs.get(name)
        if seg is not None:
            return seg
        self._cache = None
        while len(self._segs) >= 2:  # a slot that was replaced by a bigger one: let it go
            self._segs.pop(next(iter(self._segs))).close()
        try:
            seg = self._segs[name] = _attach(name)
        except FileNotFoundError:  # replaced by a bigger slot meanwhile
            return None
        return seg

    def _current(self):
        """(views, header, counter, generation) of the latest generation, or None to try
        again."""
        c = self._cache
        s1 = int(self._reader._cw[1])
        if c is not None and s1 == c[5]:
            # the control block is as when the cached views were made: same slot, same
            # generation (the usual case; it saves decoding the block)
            hv = c[3]
            t1 = int(hv[1])
            if t1 & 1 or int(hv[2]) != c[1]:
                return None
            return c[2], hv, t1, c[1]
        c = hv = None  # no reference to the old views may outlive _drop below
        ctl = self._reader._control()
        if ctl is None:
            return None
        gen, _, name = ctl
        if gen == 0:
            raise StoreError(f"shared store {self._reader.prefix!r}: nothing published yet")
        self._cache = None
        seg = self._segment(name)
        if seg is None:
            return None
        hv = np.frombuffer(seg.buf, dtype=np.uint64, count=8)
        t1 = int(hv[1])
        if t1 & 1 or int(hv[2]) != gen or int(hv[0]) != _MAGIC_SLOT:
            return None
        n, m, indexed = int(hv[3]), int(hv[4]), bool(hv[6])
        if not indexed:
            raise StoreError(
                f"shared store {self._reader.prefix!r}: published without an index "
                "(publish_arrays(..., index=False)); a StoreView needs one"
            )
        layout, need = _layout(n, m, True)
        if m != len(self.metrics) or need > seg.size:
            return None
        views = {
            key: np.frombuffer(seg.buf, dtype=dt, count=int(np.prod(shape)), offset=off).reshape(
                shape
            )
            for key, (off, dt, shape) in layout.items()
        }
        if int(hv[1]) != t1:
            return None
        self._cache = (name, gen, views, hv, t1, s1)
        return views, hv, t1, gen

    def _run(self, fn):
        # fn(views) on a consistent generation: run, then check the slot was not rewritten
        for _ in range(self.max_retries):
            got = self._current()
            if got is None:
                self.retries += 1
                continue
            views, hv, t1, gen = got
            out = fn(views)
            # the generation is the one validated with t1, not hv[2] read now: the writer may
            # have begun rewriting the slot (counter odd, new generation) since this check
            ok = int(hv[1]) == t1
            # drop the views before the next try: a segment replaced meanwhile can only be
            # closed once no array points into it
            got = views = hv = None
            if ok:
                self.last_generation = gen
                return out
            self.retries += 1
        raise StoreError(
            f"shared store {self._reader.prefix!r}: no consistent answer after "
            f"{self.max_retries} tries"
        )

    # ---------------------------------------------------------------- queries
    @property
    def generation(self) -> int:
        """The latest published generation (0: none yet)."""
        return self._reader.generation

    def __len__(self) -> int:
        return self._run(lambda v: int(v["ids"].shape[0]))

    def _bounds(self, lo, hi, nq):
        from cans.kvdb import _kernels as K

        m = len(self.metrics)
        shape = (m,) if nq == 0 else (None, m)
        a, b = lo, hi
        # float64 C-contiguous arrays of the right shape are used as they are (the common
        # case); anything else goes through check_array
        if not (
            type(a) is np.ndarray
            and type(b) is np.ndarray
            and a.dtype == np.float64
            and b.dtype == np.float64
            and a.ndim == len(shape)
            and a.shape == b.shape
            and a.shape[-1] == m
            and a.flags.c_contiguous
            and b.flags.c_contiguous
        ):
            a = np.ascontiguousarray(check_array(lo, "lo", shape=shape))
            b = np.ascontiguousarray(check_array(hi, "hi", shape=a.shape))
        if nq == 0:
            a, b = a[None], b[None]
        los, his, bounded, qi, j = K.open_bounds(a, b)
        if qi >= 0:
            raise InputError(
                f"lo > hi for metric {self.metrics[j]!r}: lo={los[qi, j]!r}, hi={his[qi, j]!r}"
            )
        return los, his, bounded

    def _search(self, los, his, bounded):
        from cans.kvdb import _kernels as K

        def go(v):
            return K.view_search_many(
                v["kv_ys"], v["kv_rows"], v["kv_k"], v["kv_mq"], v["values"], v["ids"],
                los, his, bounded,
            )  # fmt: skip

        return self._run(go)

    def search(self, lo, hi) -> np.ndarray:
        """Ids of every feature with ``lo <= value <= hi`` on every metric, ascending
        (:meth:`cans.kvdb.Store.search`; NaN = unbounded side)."""
        ids, _ = self._search(*self._bounds(lo, hi, 0))
        return ids

    def search_many(self, lo, hi) -> list[np.ndarray]:
        """:meth:`search` for a batch of boxes (q, m), all from one generation."""
        ids, counts = self._search(*self._bounds(lo, hi, None))
        off = np.concatenate([[0], np.cumsum(counts)]).tolist()
        return [ids[a:b] for a, b in zip(off[:-1], off[1:], strict=True)]

    def search_ranges(self, ranges: dict) -> np.ndarray:
        """:meth:`search` with bounds by metric name (``{"x": (0, 1)}``, None = open)."""
        m = len(self.metrics)
        lo = np.full(m, np.nan)
        hi = np.full(m, np.nan)
        for name, (a, b) in ranges.items():
            if name not in self._col:
                raise InputError(f"metric {name!r} is not in the store ({list(self.metrics)})")
            lo[self._col[name]] = np.nan if a is None else float(a)
            hi[self._col[name]] = np.nan if b is None else float(b)
        return self.search(lo, hi)

    def _positions(self, v, ids: np.ndarray) -> np.ndarray:
        table = v["ids"]
        pos = np.searchsorted(table, ids)
        posc = np.minimum(pos, max(table.shape[0] - 1, 0))
        ok = (pos < table.shape[0]) & (table[posc] == ids) if table.shape[0] else pos < 0
        return np.where(ok, posc, -1)

    def get(self, ids):
        """The rows of features ``ids`` (copies of those rows only), in the order given, as
        :class:`cans.kvdb.store.Rows`; an id not in the published table raises
        :class:`~cans.kvdb.errors.UnknownIdError`."""
        from cans.kvdb.errors import UnknownIdError
        from cans.kvdb.store import _KIND_NAMES, Rows

        i = np.asarray(ids)
        if i.ndim == 0:
            i = i.reshape(1)
        if i.ndim != 1 or (i.size and i.dtype.kind not in "iu"):
            raise InputError(f"ids: expected a 1-D integer array, got {i.dtype} {i.shape}")
        i = i.astype(np.int64)

        def go(v):
            p = self._positions(v, i)
            return p, (
                v["kinds"][p],
                v["values"][p],
                v["sigmas"][p],
                v["n_obs"][p],
                v["last_seen"][p],
            )

        p, (kinds, vals, sigs, nobs, seen) = self._run(go)
        if (p < 0).any():
            bad = i[p < 0]
            raise UnknownIdError(
                f"ids: {bad.shape[0]} ids not in generation {self.last_generation}, "
                f"e.g. {bad[:5].tolist()}"
            )
        return Rows(
            ids=i.copy(),
            kinds=tuple(_KIND_NAMES[np.clip(kinds, 0, len(_KIND_NAMES) - 1)].tolist()),
            values=vals,
            sigmas=sigs,
            n_obs=nobs,
            last_seen=seen,
        )

    def nearest(self, values, weights, candidates) -> int:
        """The candidate closest to ``values`` in weighted distance
        (:meth:`cans.kvdb.Store.nearest`: NaN entries ignored, ties to the smallest id)."""
        m = len(self.metrics)
        x = check_array(values, "values", shape=(m,))
        w = np.ones(m) if weights is None else check_array(weights, "weights", shape=(m,))
        if (w < 0).any() or not np.isfinite(w).all():
            raise InputError("weights: expected finite weights >= 0")
        c = np.asarray(candidates, dtype=np.int64).reshape(-1)
        if c.shape[0] == 0:
            raise InputError("candidates: expected at least one id, got none")
        rows = self.get(c)
        use = ~np.isnan(x)
        d = (rows.values[:, use] - x[use]) * w[use]
        d2 = np.einsum("ij,ij->i", d, d)
        return int(c[d2 == d2.min()].min())

    def close(self) -> None:
        """Detach (never unlinks: the writer owns the segments)."""
        self._drop()
        self._reader.close()

    def __enter__(self) -> StoreView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def attach(run_id: str, agent: str = "dbutil") -> StoreView:
    """A read-only, zero-copy :class:`StoreView` of the store that ``agent`` of run
    ``run_id`` publishes in shared memory (same host).

    Raises
    ------
    StoreError
        No such shared store (is CANS running? see :func:`list_segments`).

    Examples
    --------
    >>> with attach("r0-run1") as view:  # doctest: +SKIP
    ...     ids = view.search_ranges({"x": (0, 1), "y": (-1, 1)})
    ...     rows = view.get(ids)
    """
    return StoreView(run_id, agent)


def shared_stores(agent: str = "dbutil") -> list[str]:
    """Run ids of the shared stores that ``agent`` publishes on this host, sorted (from the
    control blocks ``cans_<run>_<agent>_ctl`` in ``/dev/shm``)."""
    segment_prefix("x", agent)
    tail = f"_{agent}_ctl"
    if not _SHM_DIR.is_dir():
        return []
    runs = []
    for p in _SHM_DIR.iterdir():
        name = p.name
        if name.startswith("cans_") and name.endswith(tail):
            run = name[len("cans_") : -len(tail)]
            if _TOKEN.match(run):
                runs.append(run)
    return sorted(runs)
