"""The query agent: answers against a brute-force filter, bad queries, store sources, CLI."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import msgpack
import numpy as np
import pytest
from realtime_harness import ROOT, Watcher, env, free_port, write_config

from cans.agents.cli.query import parse_range
from cans.agents.nodes.query import QueryAgent, answer_query
from cans.agents.runtime.agent import RunContext
from cans.agents.runtime.bus import InProcessBus, Topic
from cans.agents.runtime.messages import MAX_QUERY_LIMIT, RangeQueryMsg, RangeReplyMsg
from cans.config import CansConfig, InputError
from cans.config.kvdb import KvdbConfig
from cans.kvdb.store import Store

METRICS = KvdbConfig().metrics


def random_store(rng: np.random.Generator, n: int = 400) -> Store:
    s = Store(METRICS)
    vals = rng.uniform(-3, 3, size=(n, len(METRICS))).round(2)  # ties on purpose
    kinds = rng.choice(["ellipsoid", "prism"], size=n).tolist()
    s.add(vals, None, kinds, n_obs=rng.integers(1, 9, size=n))
    s.remove(rng.choice(s.ids(), size=n // 10, replace=False))
    return s


def truth(store: Store, q: RangeQueryMsg) -> np.ndarray:
    rows = store.rows()
    keep = np.ones(len(rows), bool)
    for name, (lo, hi) in q.intervals().items():
        v = rows.values[:, METRICS.index(name)]
        keep &= (v >= lo) & (v <= hi)
    if q.feature_kind is not None:
        keep &= np.array([k == q.feature_kind for k in rows.kinds])
    return rows.ids[keep]


def random_query(rng: np.random.Generator) -> RangeQueryMsg:
    bounds = {}
    for name in rng.choice(METRICS, size=rng.integers(0, 4), replace=False):
        a, b = sorted(rng.uniform(-3.5, 3.5, size=2).round(2))
        side = rng.integers(0, 4)
        bounds[str(name)] = [None if side == 1 else a, None if side == 2 else b]
    kind = [None, "ellipsoid", "prism"][rng.integers(0, 3)]
    limit = int(rng.choice([1, 5, 1000]))
    return RangeQueryMsg(bounds=bounds, feature_kind=kind, limit=limit)


def test_answers_equal_a_brute_force_filter():
    rng = np.random.default_rng(11)
    store = random_store(rng)
    used_index = 0
    for _ in range(300):
        q = random_query(rng)
        want = truth(store, q)
        before = sum(store.stats.queries.values())
        rep = answer_query(store, q)
        used_index += sum(store.stats.queries.values()) > before
        assert rep.error is None
        np.testing.assert_array_equal(rep.ids, want[: q.limit])
        assert rep.truncated == (len(want) > q.limit)
        if len(rep):
            rows = store.get(rep.ids)
            np.testing.assert_array_equal(rep.values, rows.values)
            np.testing.assert_array_equal(rep.centroid_m, rows.values[:, :3])
            assert rep.kind_names == list(rows.kinds)
            assert rep.kinds.dtype == np.uint8 and rep.columns.shape == (len(METRICS), len(rep))
    assert used_index == 300  # every answer came from the k-vector index, not a scan


def test_bad_queries_raise_input_errors_naming_the_problem():
    store = random_store(np.random.default_rng(1), 20)
    with pytest.raises(InputError, match="unknown metric.*bogus"):
        answer_query(store, RangeQueryMsg(bounds={"bogus": [0, 1]}))
    with pytest.raises(InputError, match="expected a range_query request, got no payload"):
        answer_query(store, None)
    # NaN and missing sides are unbounded (the wire format's rule)
    q = RangeQueryMsg(bounds={"x": [math.nan, 0.0]})
    np.testing.assert_array_equal(answer_query(store, q).ids, truth(store, q))


def _agent(store):
    bus = InProcessBus()
    agent = QueryAgent(bus, RunContext(config=CansConfig(), store=store))
    agent.setup()
    return bus, agent


def test_the_agent_replies_with_errors_and_never_dies():
    store = random_store(np.random.default_rng(2), 50)
    bus, agent = _agent(store)
    (r,) = bus.get(Topic.QUERY, RangeQueryMsg(bounds={"nope": [0, 1]}))
    assert r.ok and "unknown metric(s) nope" in r.message.error and len(r.message) == 0
    base = {"kind": "range_query", "schema_version": 2, "feature_kind": None}
    malformed = [
        b"\xc1garbage",
        b"",
        msgpack.packb({**base, "bounds": {"x": [2.0, 1.0]}, "limit": 10}),  # lo > hi
        msgpack.packb({**base, "bounds": {}, "limit": MAX_QUERY_LIMIT + 1}),  # huge limit
        msgpack.packb({**base, "bounds": {"x": [0.0]}, "limit": 10}),  # one bound
        msgpack.packb({**base, "bounds": {}, "limit": 10, "schema_version": 99}),
        msgpack.packb({**base, "bounds": {}, "limit": 10, "schema_version": 1}),  # an old client
    ]
    for raw in malformed:
        (r,) = bus.get_bytes(Topic.QUERY, raw or None)
        if raw:
            assert not r.ok and "malformed request" in r.error
    # the old client's error says which version this agent speaks
    assert "schema_version 1 is not supported (this build reads range_query version 2" in r.error
    assert agent.counters["query_errors"] == 2  # the unknown metric and the empty payload
    assert bus.dropped_total() == 6
    q = RangeQueryMsg(bounds={"x": [-1, 1]}, limit=MAX_QUERY_LIMIT)
    (r,) = bus.get(Topic.QUERY, q)
    np.testing.assert_array_equal(r.message.ids, truth(store, q))
    assert agent.counters["queries"] == 3


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("x=-1:1", ("x", -1.0, 1.0)),
        ("x=:1", ("x", None, 1.0)),
        ("y=0:", ("y", 0.0, None)),
        ("z=-inf:inf", ("z", None, None)),
        (" L = 10 : 20 ", ("L", 10.0, 20.0)),
    ],
)
def test_parse_range(text, expected):
    assert parse_range(text) == expected


@pytest.mark.parametrize("text", ["x", "x=1", "=1:2", "x=a:2", "x=2:1", "x=nan:1"])
def test_parse_range_rejects(text):
    with pytest.raises(InputError, match="--range"):
        parse_range(text)


# --------------------------------------------------------------------------------------------
# end to end: a map writer and the query agent as processes, `cans query` as the client
# --------------------------------------------------------------------------------------------


def cans(*args, timeout=60):
    """``cans ARGS`` in a new process (the real command line)."""
    cmd = [sys.executable, "-m", "cans.agents.cli", *args]
    return subprocess.run(cmd, env=env(), cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def cans_here(capsys, *args):
    """``cans ARGS`` in this process (the same code path, without an interpreter start)."""
    from types import SimpleNamespace

    from cans.agents.cli import main as cli_main

    capsys.readouterr()
    rc = cli_main(list(args))
    out = capsys.readouterr()
    return SimpleNamespace(returncode=rc, stdout=out.out, stderr=out.err)


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_cans_query_end_to_end_over_shared_memory(tmp_path, capsys):
    w = Watcher(f"tcp/127.0.0.1:{free_port()}")
    off = {n: {"enabled": False} for n in ("sensor", "imaging", "match", "slam", "dbutil")}
    off["planner"] = {"enabled": False}
    agents = {
        **off,
        "mapwriter": {
            "agent_class": "realtime_dummies:MapWriter",
            "store": "write",
            "trigger": "rate",
            "rate_hz": 10.0,  # 50 features in 5 s, longer than the query agent's start
            "health_period_s": 0.1,
        },
        # its runner steps it once at start, then every 10 s: the answers must follow the
        # store as published, not as it was at the last step
        "query": {"store": "read", "idle_s": 10.0, "health_period_s": 10.0},
    }
    cfg = write_config(tmp_path / "c.toml", {"launch": {"agents": agents}})
    run = "e" + os.urandom(3).hex()
    procs = []
    try:
        for name in ("mapwriter", "query"):
            cmd = [
                sys.executable,
                "-m",
                "cans.agents.runtime.process",
                "--agent",
                name,
                "--run-dir",
            ]
            cmd += [str(tmp_path), "--config-file", str(cfg), "--connect", w.endpoint]
            cmd += ["--run-id", run]
            # a session of its own, as the supervisor starts agents: the query agent renices
            # its session's autogroup (nice 19), which would otherwise be this test's too
            procs.append(subprocess.Popen(cmd, env=env(), cwd=ROOT, start_new_session=True))
            w.wait_alive(name)
            w.wait(lambda: "mapwriter" in w.health, what="a mapwriter health report")
        n_at_query_start = w.health["mapwriter"].counters.get("features", 0)
        w.wait(
            lambda: (
                "mapwriter" in w.health and w.health["mapwriter"].counters.get("features") == 50
            ),
            what="50 features",
        )
        assert n_at_query_start < 50  # the query agent's one step saw a smaller map
        # the 50th feature is published before the next health report: it is in shared memory
        r = cans("query", "--connect", w.endpoint, "--range", "x=10:19.5", "--json")
        assert r.returncode == 0, r.stderr
        feats = json.loads(r.stdout)["features"]
        assert [f["id"] for f in feats] == list(range(10, 20))
        assert [f["centroid"][0] for f in feats] == [float(i) for i in range(10, 20)]
        r = cans_here(capsys, "query", "--connect", w.endpoint, "--range", "x=0:", "--json")
        assert [f["id"] for f in json.loads(r.stdout)["features"]] == list(range(50))
        r = cans_here(
            capsys, "query", "--connect", w.endpoint, "--range", "x=:4", "--kind", "prism", "--json"
        )
        assert [f["id"] for f in json.loads(r.stdout)["features"]] == [1, 3]
        r = cans_here(capsys, "query", "--connect", w.endpoint, "--range", "x=0:", "--limit", "3")
        assert r.returncode == 0 and r.stdout.startswith("3 features (truncated)")
        r = cans_here(capsys, "query", "--connect", w.endpoint, "--range", "bogus=0:1")
        assert r.returncode == 2 and "unknown metric(s) bogus" in r.stderr
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(20)
        w.close()
    assert [p.returncode for p in procs] == [0, 0]


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_cans_query_without_a_query_agent_fails_clearly(capsys):
    w = Watcher(f"tcp/127.0.0.1:{free_port()}")
    try:
        r = cans_here(
            capsys, "query", "--connect", w.endpoint, "--range", "x=0:1", "--timeout", "0.5"
        )
    finally:
        w.close()
    assert r.returncode == 2
    assert "no query agent answers cans/r0/kvdb/query" in r.stderr
    r = cans("query", "--connect", f"tcp/127.0.0.1:{free_port()}", "--range", "x=0:1")
    assert r.returncode == 2 and "cannot reach a CANS run" in r.stderr


def test_queries_beyond_the_rate_limit_get_an_overloaded_reply():
    from cans.config.launch import AgentSpec

    store = random_store(np.random.default_rng(5), 30)
    bus = InProcessBus()
    ctx = RunContext(config=CansConfig(), store=store, agent_spec=AgentSpec(max_queries_per_s=1.0))
    agent = QueryAgent(bus, ctx)
    agent.setup()
    q = RangeQueryMsg(bounds={"x": [-1, 1]})
    replies = [bus.get(Topic.QUERY, q)[0].message for _ in range(11)]
    assert all(r.error is None for r in replies[:10])  # the burst: a tenth of a second, >= 10
    assert "overloaded" in replies[10].error
    assert agent.counters["query_overloaded"] == 1 and agent.counters["queries"] == 10


def test_a_validated_reply_equals_the_fast_one():
    from cans.agents.nodes.query import reply_from_store

    store = random_store(np.random.default_rng(6), 40)
    fast = reply_from_store(store, store.ids()[:7], truncated=True)
    slow = RangeReplyMsg.model_validate(dict(fast))
    assert slow == fast
    from cans.agents.runtime.messages import decode, encode

    assert decode(encode(fast)) == slow


def _reference_reply(store: Store, q: RangeQueryMsg) -> RangeReplyMsg:
    """The answer the way it was built before ``Store._query_rows``: ``Store.search`` on NaN
    bounds, the kind filter on ``Store.get``, then :func:`reply_from_store` of the ids."""
    from cans.agents.nodes.query import reply_from_store

    lo = np.full(len(METRICS), np.nan)
    hi = np.full(len(METRICS), np.nan)
    for name, (a, b) in q.bounds.items():
        j = METRICS.index(name)
        lo[j] = np.nan if a is None or not math.isfinite(a) else a
        hi[j] = np.nan if b is None or not math.isfinite(b) else b
    ids = store.search(lo, hi)
    if q.feature_kind is not None:
        ids = ids[[k == q.feature_kind for k in store.get(ids).kinds]]
    return reply_from_store(store, ids[: q.limit], truncated=len(ids) > q.limit)


def test_answers_equal_search_then_get_byte_for_byte():
    """The one-call store path gives the same reply, to the encoded byte, as search + get, on
    stores with removed rows, dynamic (not rebuilt) entries and pending deferred changes."""
    from cans.agents.runtime.messages import encode

    rng = np.random.default_rng(21)
    stores = []
    for n, single_kind in ((0, False), (3, True), (400, False), (2000, True)):
        s = Store(METRICS)
        if n:
            s.add(
                rng.uniform(-3, 3, (n, len(METRICS))).round(2),
                rng.uniform(0, 1, (n, len(METRICS))),
                "prism" if single_kind else rng.choice(["ellipsoid", "prism"], n).tolist(),
                n_obs=rng.integers(1, 9, n),
            )
            s.remove(rng.choice(s.ids(), n // 5, replace=False))
            extra = rng.uniform(-3, 3, (20, len(METRICS))).round(2)
            s.add(extra, None, "ellipsoid")  # dynamic entries
            s.update(s.ids()[:5], rng.uniform(-3, 3, (5, len(METRICS))).round(2))  # moves
        stores.append(s)
    for store in stores:
        for i in range(120):
            q = random_query(rng)
            if i % 10 == 0:  # infinities and NaN leave a side open
                q = RangeQueryMsg(bounds={"x": [-math.inf, 1.0], "y": [math.nan, math.inf]})
            want = _reference_reply(store, q)
            got = answer_query(store, q)
            assert got == want
            assert encode(got) == encode(want)
    # pending changes inside a deferred batch are seen (the search flushes them first)
    store = stores[2]
    with store.deferred():
        store.add(np.zeros((1, len(METRICS))), None, "prism")
        q = RangeQueryMsg(bounds={"x": [-0.5, 0.5]}, feature_kind="prism")
        got = answer_query(store, q)
        assert encode(got) == encode(_reference_reply(store, q))
        assert store.next_id - 1 in got.ids.tolist()


def test_a_query_built_without_validation_still_cannot_pass_lo_above_hi():
    store = random_store(np.random.default_rng(8), 20)
    q = RangeQueryMsg.model_construct(bounds={"x": [2.0, 1.0]}, feature_kind=None, limit=10)
    with pytest.raises(InputError, match="lo 2.0 > hi 1.0"):
        answer_query(store, q)


def test_warm_up_leaves_no_trace():
    store = random_store(np.random.default_rng(9), 30)
    bus, agent = _agent(store)
    before = dict(store.stats.queries)
    agent.warm_up()
    assert not any(agent.counters.values()) and store.stats.queries == before
    q = RangeQueryMsg(bounds={"x": [-1, 1]})
    (r,) = bus.get(Topic.QUERY, q)
    np.testing.assert_array_equal(r.message.ids, truth(store, q))


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_the_agent_answers_on_its_own_endpoint_and_cans_query_goes_there_first(capsys):
    from cans.agents.runtime.bus import ZenohBus
    from cans.config.bus import BusConfig
    from cans.config.launch import AgentSpec

    store = random_store(np.random.default_rng(7), 80)
    q = RangeQueryMsg(bounds={"x": [-1.0, 1.0]})
    want = truth(store, q).tolist()
    router_ep, own = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    spec = AgentSpec(queryables=["kvdb/query"], listen=[own])

    def agent_on(bus):
        ctx = RunContext(config=CansConfig(), store=store, agent_spec=spec, runtime="realtime")
        agent = QueryAgent(bus, ctx)
        agent.setup()
        return agent

    def client(ep):
        return ZenohBus(BusConfig(mode="client", listen=[], connect=[ep]))

    def ids(replies):
        assert [r.message.error for r in replies] == [None] * len(replies)
        return [r.message.ids.tolist() for r in replies]

    sets = ["--set", f'launch.zenoh.listen=["{router_ep}"]']
    sets += ["--set", f'launch.agents.query.listen=["{own}"]']
    router = ZenohBus(BusConfig(mode="router", listen=[router_ep], connect=[]))
    a_bus = client(router_ep)
    b_bus = client(router_ep)
    try:
        a = agent_on(a_bus)
        assert "direct_endpoint_failed" not in a.counters
        with client(own) as direct, client(router_ep) as routed:
            assert direct.wait_for_queryable(Topic.QUERY, 10)
            assert routed.wait_for_queryable(Topic.QUERY, 10)
            assert ids(direct.get(Topic.QUERY, q, timeout_s=5)) == [want]  # one hop
            assert ids(routed.get(Topic.QUERY, q, timeout_s=5)) == [want]  # through the router
            # a client connected only there finds the robot name in the agent's token
            tokens = [
                str(r.ok.key_expr)
                for r in direct.session.liveliness().get("cans/*/alive/*", timeout=5)
                if r.ok is not None
            ]
            assert tokens == ["cans/r0/alive/query"]
            # a second agent cannot take the endpoint: a warning, router only
            b = agent_on(b_bus)
            assert b.counters["direct_endpoint_failed"] == 1
            assert ids(routed.get(Topic.QUERY, q, timeout_s=5)) == [want, want]
            assert ids(direct.get(Topic.QUERY, q, timeout_s=5)) == [want]
        r = cans_here(capsys, "query", *sets, "--range", "x=-1:1", "--json")
        assert r.returncode == 0, r.stderr
        assert [f["id"] for f in json.loads(r.stdout)["features"]] == want  # a only
        assert a.counters["queries"] == 5 and b.counters["queries"] == 1
        a.close()  # its endpoint closes: cans query falls back to the router
        r = cans_here(capsys, "query", *sets, "--range", "x=-1:1", "--json")
        assert r.returncode == 0, r.stderr
        assert [f["id"] for f in json.loads(r.stdout)["features"]] == want
        assert b.counters["queries"] == 2
        b.close()
    finally:
        for bus in (a_bus, b_bus, router):
            bus.close()


def test_areas_of_a_class_are_one_more_range_of_a_query():
    from cans.config.metrics import STORE_DEFAULT

    m = list(STORE_DEFAULT)
    jc = m.index("area_class")
    rng = np.random.default_rng(16)
    v = rng.uniform(-1, 1, (60, len(m)))
    v[:, jc] = rng.integers(-1, 4, 60)
    kinds = ["area" if c >= 0 else "prism" for c in v[:, jc]]
    s = Store(m)
    s.add(v, None, kinds)
    flat = CansConfig().imaging.areas.code("flat")
    req = RangeQueryMsg(bounds={"area_class": [flat, flat], "x": [-0.5, 1.0]},
                        feature_kind="area", limit=100)  # fmt: skip
    rep = answer_query(s, req)
    want = [i for i in range(60) if v[i, jc] == flat and -0.5 <= v[i, 0] <= 1.0]
    assert rep.ids.tolist() == want and want
    assert set(rep.kind_names) == {"area"}
    back = RangeReplyMsg.model_validate(rep.model_dump())  # the reply's schema takes "area"
    assert back.kind_names == rep.kind_names


def test_slow_answers_lower_the_admission_rate():
    """Queries are admitted at most at the rate that keeps answering to half of the time."""
    import time

    from cans.agents.nodes.query import _BUSY_SHARE, TokenBucket
    from cans.config.launch import AgentSpec

    b = TokenBucket(1000.0, 10.0)
    assert all(b.take() for _ in range(10)) and not b.take()  # the burst, then empty
    time.sleep(0.02)  # 20 tokens at the configured rate (capped at the burst of 10) ...
    assert not b.take(rate=1e-6)  # ... none at a capacity of one answer a week
    time.sleep(0.02)
    assert b.take()  # the configured rate again
    store = random_store(np.random.default_rng(8), 30)
    bus = InProcessBus()
    ctx = RunContext(config=CansConfig(), store=store, agent_spec=AgentSpec(max_queries_per_s=1e4))
    agent = QueryAgent(bus, ctx)
    agent.setup()
    q = RangeQueryMsg(bounds={"x": [-1, 1]})
    for _ in range(5):
        assert bus.get(Topic.QUERY, q)[0].message.error is None
    assert 0 < agent._answer_s < 1.0  # measured from the answers
    ticks = iter(range(0, 10**9, 10))
    agent._clock = lambda: float(next(ticks))  # every answer now takes 10 s of wall time
    replies = [bus.get(Topic.QUERY, q)[0].message for _ in range(2000)]
    refused = sum(r.error is not None and r.error.startswith("overloaded") for r in replies)
    # one admitted every 10 / _BUSY_SHARE s: the burst of 1000 tokens at most passes
    assert refused >= 2000 - 1000 and _BUSY_SHARE == 0.5
    assert agent._answer_s == pytest.approx(10.0, rel=0.01)
    assert agent.counters["query_overloaded"] == refused


def test_a_realtime_query_agent_is_niced_only_under_a_flood(monkeypatch):
    """Niceness 0 for a client's occasional queries, the manifest's (19) under a flood."""
    import time

    import cans.agents.nodes.query as qmod
    import cans.agents.runtime.process as proc
    from cans.config.launch import AgentSpec

    calls = []
    monkeypatch.setattr(proc, "set_niceness", lambda nice, pid=None: calls.append(nice))
    monkeypatch.setattr(qmod, "_NICE_HOLD_S", 0.0)
    store = random_store(np.random.default_rng(9), 20)
    ctx = RunContext(
        config=CansConfig(), store=store, runtime="realtime", agent_spec=AgentSpec(nice=19)
    )
    agent = QueryAgent(InProcessBus(), ctx)  # no setup: only the admission is exercised
    agent._set_niceness = proc.set_niceness  # the recorder (imported when the agent was made)
    agent._admit()
    assert calls == [0]  # the first query: calm, back to 0 from the 19 the runner set
    t0 = time.monotonic()
    while len(calls) < 2 and time.monotonic() - t0 < 5:  # > 100 queries in a second
        agent._admit()
    assert calls == [0, 19] and agent.counters["renice_flood"] == 1
    time.sleep(1.05)
    agent._admit()  # one query in the last second: calm again
    assert calls == [0, 19, 0] and agent.counters["renice_calm"] == 2
    lockstep = QueryAgent(InProcessBus(), RunContext(config=CansConfig(), store=store))
    for _ in range(300):
        lockstep._admit()
    assert calls == [0, 19, 0]  # never in a lockstep run (or a test's own process)
