"""The query agent: range queries on the map over Zenoh (queryable ``cans/<robot>/kvdb/query``).

Any client (``cans query``, another robot, a program in another language following
``docs/wire-format.md``) sends a :class:`~cans.agents.runtime.messages.RangeQueryMsg` -- a closed
interval per metric (a missing side unbounded), an optional feature kind, a limit -- and gets a
:class:`~cans.agents.runtime.messages.RangeReplyMsg` with the matching features in ascending id order
(at most ``limit``; ``truncated`` says more matched).

The answer comes from the k-vector index (:meth:`cans.kvdb.store.Store.search`, thesis
equations 4.1-4.4 and the multi-metric search of section IV), never from a scan. Which store:

1. ``context.store`` when the runtime provides one (the lockstep run's store);
2. in realtime, the shared-memory store published by dbutil
   (:class:`cans.kvdb.shm.SharedStoreReader` on segments ``cans_<run>_dbutil_*``), never a torn
   generation: a thread of the agent's own builds the index of each new generation
   (:meth:`cans.kvdb.live.LiveStore.start_background`, checked every 10 ms), and every query reads the
   newest one built, so no query waits for an index build. Until the segments exist they are
   looked for (one ``stat``), and after a dbutil restart the reader re-attaches to the new
   segments (checked at most every ``refresh_s``);
3. when no shared store is published (dbutil not running yet, or a query agent started on its
   own beside a run folder), a snapshot loaded from ``DIR/map.sqlite``, reloaded when the file
   changed (checked at most every ``refresh_s``).

Bad queries never crash the agent: an unknown metric or kind gets a reply whose ``error`` names
it (counted as ``query_errors``); bytes that do not decode as a query (``lo > hi``, a limit
above :data:`~cans.agents.runtime.messages.MAX_QUERY_LIMIT`, garbage) get the bus's ``malformed
request`` error reply (counted by the bus). NaN or missing bounds mean "unbounded on that
side", as the wire format defines.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.messages import FEATURE_KINDS, RangeQueryMsg, RangeReplyMsg
from cans.config.errors import CansError, InputError
from cans.kvdb.live import LiveStore
from cans.kvdb.query import range_rows
from cans.kvdb.store import KINDS

__all__ = [
    "QueryAgent",
    "TokenBucket",
    "answer_query",
    "features_from_store",
    "reply_from_store",
]

_log = logging.getLogger(__name__)

_KIND_CODE = {k: i for i, k in enumerate(KINDS)}  # the store's kind codes
#: The share of the wall time the agent may spend answering queries; the admission rate is
#: capped so that the queries admitted keep it below this (QueryAgent._admit).
_BUSY_SHARE = 0.5
#: Queries a second (admitted or not) above which a realtime query agent takes its manifest
#: niceness (19 by default) and below which it runs at niceness 0, checked once a second
#: (QueryAgent._renice); it stays niced at least _NICE_HOLD_S after the last busy second.
_FLOOD_QPS = 100.0
_NICE_HOLD_S = 5.0
assert KINDS == FEATURE_KINDS, "the reply's kind codes are the store's"


@functools.lru_cache(maxsize=64)
def _layout(metrics: tuple[str, ...]) -> tuple[dict[str, int], np.ndarray, np.ndarray]:
    """Column numbers by metric name and the bounds (1, m) of an unbounded query, ``-inf`` and
    ``+inf`` (read-only templates, copied per query)."""
    col = {n: j for j, n in enumerate(metrics)}
    open_lo = np.full((1, len(metrics)), -math.inf)
    open_hi = np.full((1, len(metrics)), math.inf)
    open_lo.flags.writeable = False
    open_hi.flags.writeable = False
    return col, open_lo, open_hi


def reply_from_store(store: Any, ids: np.ndarray, *, truncated: bool = False) -> RangeReplyMsg:
    """The :class:`RangeReplyMsg` of features ``ids`` of ``store`` (one column per metric)."""
    rows = store.get(np.asarray(ids, dtype=np.int64))
    # The rows are copies (Store.get), handed over to the reply (RangeReplyMsg.from_table)
    return RangeReplyMsg.from_table(
        np.ascontiguousarray(rows.ids, dtype=np.int64),
        list(rows.kinds),
        np.ascontiguousarray(rows.n_obs, dtype=np.int64),
        list(store.metrics),
        rows.values,
        truncated=truncated,
    )


def features_from_store(store: Any, ids: np.ndarray) -> list[dict[str, Any]]:
    """The features ``ids`` as ``map.json`` entries: ``id kind centroid axes quat_xyzw n_obs``,
    each metric's value and its uncertainty ``<metric>_sigma``."""
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size == 0:
        return []
    out = reply_from_store(store, ids).as_dicts()
    sig = store.get(ids).sigmas
    for i, d in enumerate(out):
        for j, name in enumerate(store.metrics):
            d[f"{name}_sigma"] = float(sig[i, j])
    return out


def answer_query(store: Any, request: Any) -> RangeReplyMsg:
    """Answer one range query from ``store`` through its k-vector index.

    Parameters
    ----------
    store : Store
        The map.
    request : RangeQueryMsg
        The query.

    Returns
    -------
    RangeReplyMsg
        The matches (ascending id, at most ``request.limit``).

    Raises
    ------
    InputError
        Not a :class:`RangeQueryMsg`, or it bounds a metric the store does not have (the text
        names the unknown metrics and the known ones).

    Notes
    -----
    A :class:`RangeQueryMsg` has been validated when it was built or decoded (names, pairs,
    ``lo <= hi``, kind, limit), so the bounds go to :func:`cans.kvdb.query.range_rows`, which
    returns the rows' columns straight from the table positions of the search: one call instead
    of :meth:`~cans.kvdb.store.Store.search` followed by :meth:`~cans.kvdb.store.Store.get`, with
    the same answer.
    """
    if not isinstance(request, RangeQueryMsg):
        got = "no payload" if request is None else type(request).__name__
        raise InputError(f"expected a range_query request, got {got}")
    metrics = store.metrics
    col, open_lo, open_hi = _layout(metrics)
    los = open_lo.copy()
    his = open_hi.copy()
    lo_row, hi_row = los[0], his[0]
    bounded = []
    isfinite = math.isfinite
    for name, (a, b) in request.bounds.items():
        j = col.get(name)
        if j is None:
            request.check_metrics(metrics)  # raises, naming every unknown metric
        # None, NaN and infinities leave the side open (-inf / +inf, the kernels' form)
        fa = a is not None and isfinite(a)
        fb = b is not None and isfinite(b)
        if fa:
            lo_row[j] = a
        if fb:
            hi_row[j] = b
            if fa and a > b:  # a model built without validation (model_construct)
                raise InputError(f"bounds[{name!r}]: lo {a!r} > hi {b!r}")
        if fa or fb:
            bounded.append(j)
    bounded.sort()
    kind = request.feature_kind
    code = -1 if kind is None else _KIND_CODE[kind]
    limit = request.limit
    rows = range_rows(store, los, his, np.array(bounded, dtype=np.int64), code, limit)
    # the arrays are new (gathered from the table), handed over to the reply
    return RangeReplyMsg.from_table(
        rows.ids,
        rows.kind_codes,
        rows.n_obs,
        metrics,
        rows.values,
        truncated=rows.n_match > limit,
    )


class TokenBucket:
    """``take()`` is True at most ``rate`` times a second on average, ``burst`` at once.

    Thread-safe (queries arrive on Zenoh's threads).
    """

    def __init__(self, rate: float, burst: float) -> None:
        if not (rate > 0 and burst >= 1):
            raise InputError(f"token bucket: expected rate > 0 and burst >= 1, got {rate}, {burst}")
        self.rate = float(rate)
        self.burst = float(burst)
        self._tokens = float(burst)
        self._t = time.monotonic()
        self._lock = threading.Lock()

    def take(self, rate: float | None = None) -> bool:
        """One token if there is one; ``rate`` (> 0, at most :attr:`rate`) refills at a lower
        rate than the configured one from now on (the caller's current capacity)."""
        with self._lock:
            now = time.monotonic()
            r = self.rate if rate is None else min(self.rate, rate)
            self._tokens = min(self.burst, self._tokens + (now - self._t) * r)
            self._t = now
            if self._tokens >= 1.0:
                self._tokens -= 1.0
                return True
            return False


class QueryAgent(Agent):
    """Answers :class:`RangeQueryMsg` queries on ``kvdb/query`` (module notes).

    Counters: ``queries``, ``query_errors`` (refused queries), ``renice_flood`` and
    ``renice_calm`` (the changes of niceness by load, :meth:`_renice`), ``query_overloaded`` (beyond
    ``max_queries_per_s`` of its manifest entry, or beyond what it answers in half of the
    time at its recent answer time: an immediate ``overloaded`` error reply),
    ``features_sent``, ``direct_endpoint_failed`` (1 when its own endpoint could not be bound),
    ``direct_bus_dropped`` (malformed requests that came in on its own endpoint).

    In a realtime run the same queries are also answered on the agent's own endpoints
    (``listen`` of its manifest entry, default ``tcp/127.0.0.1:7448``): a second Zenoh session,
    a peer that only listens, opened in :meth:`setup` (so a warm spare never holds the port).
    A client connecting there reaches the agent in one hop instead of two through the router,
    and a query flood there never loads the router the pipeline's messages go through. When
    the endpoint cannot be bound (another run holds it) the agent logs a warning and answers
    through the router only.
    """

    name = "query"
    inputs = ()
    outputs = ()

    def __init__(self, bus: Bus, context: RunContext) -> None:
        super().__init__(bus, context)
        self._lock = threading.Lock()
        self._source: LiveStore | None = None
        self._own_source = False
        self._queryable: Any = None
        self._direct: Any = None  # the own-endpoint session (realtime)
        spec = context.agent_spec or context.config.launch.agents.get(self.name)
        self._listen = [] if spec is None else list(spec.listen)
        rate = 500.0 if spec is None else float(spec.max_queries_per_s)
        self._bucket = TokenBucket(rate, max(10.0, rate / 10))
        # the wall time of an answer (EWMA, s): queries are admitted at most at the rate
        # that keeps answering to _BUSY_SHARE of the time (see _admit)
        self._answer_s = 0.0
        self._clock = time.perf_counter
        # niceness by load (realtime only, see _renice): the manifest's under a flood, 0 else
        self._flood_nice = 0 if spec is None else int(spec.nice)
        self._arrivals = 0
        self._window_t = time.monotonic()
        self._niced_until = 0.0
        self._niced: bool | None = None  # unknown until the first check
        # imported here, not on Zenoh's thread at the first query: in an agent process the
        # runner module is __main__, so the import loads it a second time
        from cans.agents.runtime.process import set_niceness

        self._set_niceness = set_niceness
        self._overloaded = RangeReplyMsg.failure(
            f"overloaded: more queries than the agent answers now (at most {rate:g}/s, less "
            "while answers are slow); retry later"
        )

    def setup(self) -> None:
        if self.context.store is None:
            # the process runner's reader when there is one (``context.store_source``), else
            # an own one; asked at every query, never a view frozen at the last step
            shared = self.context.store_source
            if isinstance(shared, LiveStore):
                self._source = shared
            else:
                self._own_source = True
                out = self.context.out_dir
                self._source = LiveStore(
                    self.context.run_id,
                    None if out is None else Path(out) / "map.sqlite",
                    self.config.kvdb,
                    writer=self.config.launch.store_writer() or "dbutil",
                )
        realtime = self.context.runtime == "realtime"
        if realtime and self._source is not None:
            self._source.start_background()  # new generations indexed off the query's thread
        self._queryable = self.bus.declare_queryable(
            Topic.QUERY, self._handle, admit=self._admit, direct=True
        )
        if self._listen and realtime:
            self._open_direct()

    def _open_direct(self) -> None:
        """The own-endpoint session (class notes); a warning when it cannot be opened."""
        from cans.agents.runtime.bus import BusError, ZenohBus
        from cans.config.bus import BusConfig

        cfg = BusConfig(
            robot=self.bus.robot,
            mode="peer",
            listen=self._listen,
            connect=[],
            max_message_bytes=self.config.bus.max_message_bytes,
        )
        try:
            self._direct = ZenohBus(cfg)
            self._direct.declare_queryable(
                Topic.QUERY, self._handle, admit=self._admit, direct=True
            )
            # a client connected here sees no other agent: the token tells it the robot name
            # (a liveliness query on cans/*/alive/*) and that the query agent is up
            self._direct.declare_token(self.name)
        except BusError as exc:
            if self._direct is not None:
                self._direct.close()
                self._direct = None
            self.counters["direct_endpoint_failed"] = 1
            _log.warning(
                "query: cannot answer on %s (%s); queries come through the router only",
                self._listen,
                exc,
            )

    def warm_up(self) -> None:
        """Answer a few queries on a small private store (the N-D and the 1-D index paths,
        with and without a kind filter), so the first real query finds the kvdb kernels
        loaded. Leaves no trace: no counters, no bus."""
        from cans.kvdb.store import Store

        kv = self.config.kvdb
        store = Store(kv.metrics, kv)
        rng = np.random.default_rng(0)
        n, m = 64, len(store.metrics)
        store.add(rng.uniform(-1, 1, (n, m)), None, ["ellipsoid", "prism"] * (n // 2))
        names = list(store.metrics)
        queries = [RangeQueryMsg(bounds={names[0]: [-0.5, 0.5]}, feature_kind="prism", limit=4)]
        if len(names) > 1:
            queries.append(RangeQueryMsg(bounds={names[0]: [-0.2, 0.2], names[1]: [-0.2, 0.2]}))
        for q in queries:
            answer_query(store, q)

    def current_store(self) -> Any:
        """The store queries are answered from now (None: no map yet): the latest published
        one in a realtime run, the lockstep run's own store otherwise."""
        if self._source is not None:
            return self._source.store()
        return self.context.store

    def _admit(self) -> RangeReplyMsg | None:
        """The rate limit, before the request is even decoded: None, or the ``overloaded``
        reply (immutable, so the bus encodes it once).

        The limit is ``max_queries_per_s``, or less when answers take longer: at most
        ``_BUSY_SHARE / answer time`` queries a second, the answer time being the wall time
        of the recent answers (an EWMA), which grows when the cores are short. Queries reach
        the agent one after the other on each link, so admitting more than it can answer
        only queues them: under a 2000 q/s flood of 400-feature queries the answered probes
        waited seconds behind the queue (docs/bus.md, "Query round trip, version 2").
        """
        if self._flood_nice and self.context.runtime == "realtime":
            self._renice()
        a = self._answer_s
        if self._bucket.take(_BUSY_SHARE / a if a > 0 else None):
            return None
        with self._lock:
            self.counters["query_overloaded"] += 1
        return self._overloaded

    def _renice(self) -> None:
        """Niceness by load, checked once a second from the queries' arrivals: the manifest's
        niceness (the pipeline first) while more than :data:`_FLOOD_QPS` queries a second
        arrive and for :data:`_NICE_HOLD_S` after, niceness 0 otherwise.

        At niceness 19 a query waited for the CPU the pipeline left: during a replay on a
        loaded machine the probes took p50 0.39-1.07 s, against 1.5-7.5 ms at niceness 0; a
        2000 q/s flood at niceness 0 cost more of the frame rate (docs/bus.md, "Query round
        trip, version 2"). A client's occasional queries get the first, a flood the second.
        """
        with self._lock:
            self._arrivals += 1
            now = time.monotonic()
            dt = now - self._window_t
            if dt < 1.0 and self._niced is not None:
                return
            # the first query finds the runner's niceness and a window of no length: calm
            busy = self._niced is not None and self._arrivals / max(dt, 1e-3) > _FLOOD_QPS
            self._arrivals, self._window_t = 0, now
            if busy:
                self._niced_until = now + _NICE_HOLD_S
            want = busy or now < self._niced_until
            if want == self._niced:
                return
            self._niced = want
            self.counters["renice_flood" if want else "renice_calm"] += 1
        self._set_niceness(self._flood_nice if want else 0, pid=os.getpid())

    def _handle(self, _key: str, request: Any) -> RangeReplyMsg:
        t0 = self._clock()
        try:
            return self._answer(request)
        finally:
            dt = self._clock() - t0
            self._answer_s = (
                dt if self._answer_s == 0 else self._answer_s + 0.1 * (dt - self._answer_s)
            )

    def _answer(self, request: Any) -> RangeReplyMsg:
        with self._lock:
            self.counters["queries"] += 1
            try:
                store = self.current_store()
                if store is None:
                    writer = "dbutil" if self._source is None else self._source.writer
                    raise InputError(
                        f"no map yet: {writer} has published no store and there is no map.sqlite"
                    )
                reply = answer_query(store, request)
            except CansError as exc:
                self.counters["query_errors"] += 1
                kind = type(exc).__name__
                if kind not in self._logged:
                    self._logged.add(kind)
                    _log.warning("query refused: %s (further ones are counted)", exc)
                return RangeReplyMsg.failure(f"{kind}: {exc}")
            self.counters["features_sent"] += len(reply)
            return reply

    def step(self, now_s: float) -> bool:
        return False

    def stats(self) -> dict[str, Any]:
        with self._lock:
            out = super().stats()
        if self._source is not None:
            out["store"] = self._source.kind
        if self._direct is not None:  # malformed requests that came in on the own endpoint
            out["counters"] = {
                **out.get("counters", {}),
                "direct_bus_dropped": self._direct.dropped_total(),
            }
        return out

    def close(self) -> None:
        if self._direct is not None:
            self._direct.close()
            self._direct = None
        if self._queryable is not None:
            self._queryable.close()
            self._queryable = None
        if self._source is not None and self._own_source:
            self._source.close()
        super().close()
