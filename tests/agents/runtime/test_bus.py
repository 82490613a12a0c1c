"""Tests of cans.agents.runtime.bus: key expressions, the in-process bus, the Zenoh bus on loopback."""

from __future__ import annotations

import json
import logging
import random
import re
import socket
import threading

import msgpack
import numpy as np
import pytest

from cans.agents.runtime import bus as busmod
from cans.agents.runtime import messages
from cans.agents.runtime.bus import (
    Bus,
    BusError,
    InProcessBus,
    LatestValue,
    Reply,
    Topic,
    ZenohBus,
    health_topic,
    key_expr,
    key_intersects,
    key_pattern,
    liveliness_key,
    liveliness_pattern,
    split_key,
    zenoh_config,
)
from cans.agents.runtime.messages import HealthMsg, RangeQueryMsg, RangeReplyMsg
from cans.config.bus import BusConfig
from cans.config.errors import ConfigError, InputError

WAIT_S = 5.0  # upper bound of every wait on Zenoh; the waits end as soon as the event happens


# --------------------------------------------------------------------------------------------
# Messages: the real codec (cans.agents.runtime.messages); a broken codec for the codec-bug path
# --------------------------------------------------------------------------------------------


def note(text: str, n: int) -> HealthMsg:
    """A small real message: ``state`` carries ``text``, ``pid`` carries ``n``."""
    return HealthMsg(agent="test", state=text or "none", pid=n)


class BrokenCodec:
    """A codec that breaks its promise (raises something other than DecodeError)."""

    DecodeError = messages.DecodeError
    encode = staticmethod(messages.encode)

    @staticmethod
    def decode(data: bytes) -> HealthMsg:
        raise ZeroDivisionError("codec bug")


GARBAGE = b"\xc1\xff\x00garbage"  # 0xc1 is never valid msgpack


def make_bus(**kw) -> InProcessBus:
    return InProcessBus(BusConfig(**kw))


# --------------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------------


def test_key_expr_builds_every_topic():
    assert key_expr("r0", Topic.STATE) == "cans/r0/slam/state"
    assert key_expr("r0", "sensor/rgbd") == "cans/r0/sensor/rgbd"
    assert key_expr("robot-2", health_topic("imaging")) == "cans/robot-2/health/imaging"
    assert liveliness_key("r0", "dbutil") == "cans/r0/alive/dbutil"
    assert liveliness_pattern() == "cans/*/alive/*"
    expected = {
        "RGBD": "sensor/rgbd",
        "IMU": "sensor/imu",
        "FEATURES": "imaging/features",
        "MATCHES": "match/matches",
        "STATE": "slam/state",
        "CORRECTION": "slam/correction",
        "BUFFER": "kvdb/buffer",
        "QUERY": "kvdb/query",
        "GOAL": "planning/goal",
        "TRAJECTORY": "planning/trajectory",
        "MISSION_STATUS": "mission/status",
    }
    assert {t.name: t.value for t in Topic} == expected
    for t in Topic:
        assert split_key(key_expr("r7", t)) == ("r7", t.value)


def test_topics_are_the_message_schema_topics():
    assert {t.value for t in Topic} == set(messages.TOPIC_MESSAGES)


@pytest.mark.parametrize(
    ("robot", "topic", "match"),
    [
        ("", "slam/state", "robot ''"),
        ("r/0", "slam/state", "robot 'r/0'"),
        ("*", "slam/state", "robot '\\*'"),
        ("r0", "", "empty"),
        ("r0", "/slam/state", "empty chunk"),
        ("r0", "slam//state", "empty chunk"),
        ("r0", "slam/state/", "empty chunk"),
        ("r0", "slam/*", "wildcard"),
        ("r0", "**", "wildcard"),
        ("r0", "slam/$*", "chunk '\\$\\*'"),
        ("r0", "sl*m", "chunk 'sl\\*m'"),
        ("r0", "a?b", "chunk"),
        ("r0", 3, "must be a str"),
    ],
)
def test_key_expr_rejects_bad_names(robot, topic, match):
    with pytest.raises(InputError, match=match):
        key_expr(robot, topic)


def test_key_pattern_wildcards_and_canon_form():
    assert key_pattern("*", "health/*") == "cans/*/health/*"
    assert key_pattern("r0", "**") == "cans/r0/**"
    assert key_pattern("r0", "**/**/state") == "cans/r0/**/state"
    assert key_pattern("r0", "**/*") == "cans/r0/*/**"
    assert key_pattern("r0", "a/**/*/**/b") == "cans/r0/a/*/**/b"
    for bad in ("sen*", "$*", "a//b", ""):
        with pytest.raises(InputError):
            key_pattern("r0", bad)
    with pytest.raises(InputError):
        health_topic("*")
    with pytest.raises(InputError, match="cans/<robot>/<topic>"):
        split_key("other/r0/x")


def _random_key(rng: random.Random, wild: bool) -> str:
    alphabet = ["a", "b", "*", "**"] if wild else ["a", "b"]
    chunks = [rng.choice(alphabet) for _ in range(rng.randint(1, 5))]
    return "/".join(busmod._canonical(chunks))


def _brute_match(key: str, pattern: str) -> bool:
    """Concrete key against pattern through a regular expression (independent of the code)."""
    rx = "/" + "".join(
        "[^/]+/" if c == "*" else "(?:[^/]+/)*" if c == "**" else re.escape(c) + "/"
        for c in pattern.split("/")
    )
    return re.fullmatch(rx, "/" + key + "/") is not None


def test_key_intersects_matches_a_regex_for_concrete_keys():
    rng = random.Random(7)
    checked = 0
    for _ in range(3000):
        key, pattern = _random_key(rng, False), _random_key(rng, True)
        assert key_intersects(key, pattern) == _brute_match(key, pattern), (key, pattern)
        assert key_intersects(pattern, key) == key_intersects(key, pattern)
        checked += key_intersects(key, pattern)
    assert 300 < checked < 2700  # both outcomes well represented


@pytest.mark.zenoh
def test_key_intersects_agrees_with_zenoh():
    zenoh = pytest.importorskip("zenoh")
    rng = random.Random(11)
    for _ in range(2000):
        a, b = _random_key(rng, True), _random_key(rng, True)
        assert key_intersects(a, b) == zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)), (a, b)
    for topic in ("**/*", "*/**/*/**", "a/**/**/b"):
        zenoh.KeyExpr(key_pattern("*", topic))  # canon form: Zenoh accepts it


# --------------------------------------------------------------------------------------------
# In-process bus
# --------------------------------------------------------------------------------------------


def test_in_process_delivery_order_is_subscription_order():
    log: list[tuple[str, str, int]] = []
    with make_bus() as bus:
        bus.subscribe("slam/state", lambda k, m: log.append(("first", k, m.pid)))
        bus.subscribe("**", lambda k, m: log.append(("all", k, m.pid)))
        bus.subscribe("slam/*", lambda k, m: log.append(("slam", k, m.pid)))
        bus.subscribe("imaging/features", lambda k, m: log.append(("feat", k, m.pid)))
        for i in range(3):
            bus.publish(Topic.STATE, note("s", i))
        bus.publish(Topic.FEATURES, note("f", 9))
    expected = []
    for i in range(3):
        expected += [(name, "cans/r0/slam/state", i) for name in ("first", "all", "slam")]
    expected += [("all", "cans/r0/imaging/features", 9), ("feat", "cans/r0/imaging/features", 9)]
    assert log == expected


def test_in_process_nested_publish_is_breadth_first():
    log: list[str] = []
    bus = make_bus()

    def relay(key, msg):
        log.append(f"relay got {msg.state}")
        bus.publish("b", note(msg.state + "-b", 0))
        log.append("relay returned")

    bus.subscribe("a", relay)
    bus.subscribe("a", lambda k, m: log.append(f"second got {m.state}"))
    bus.subscribe("b", lambda k, m: log.append(f"b got {m.state}"))
    bus.publish("a", note("x", 0))
    log.append("publish returned")
    assert log == [
        "relay got x",
        "relay returned",
        "second got x",
        "b got x-b",
        "publish returned",
    ]


def test_in_process_wildcards_and_robots():
    got: dict[str, list[str]] = {"one": [], "many": [], "robots": [], "none": []}
    net_bus = make_bus(robot="r0")
    other = InProcessBus(BusConfig(robot="r1"), network=net_bus.network)
    net_bus.subscribe("health/*", lambda k, m: got["one"].append(k))
    net_bus.subscribe("health/**", lambda k, m: got["many"].append(k))
    net_bus.subscribe("health/*", lambda k, m: got["robots"].append(k), robot="*")
    net_bus.subscribe("planning/*", lambda k, m: got["none"].append(k))
    net_bus.publish(health_topic("slam"), note("", 0))
    net_bus.publish("health/slam/detail", note("", 0))
    net_bus.publish("health", note("", 0))
    other.publish(health_topic("imaging"), note("", 0))
    assert got["one"] == ["cans/r0/health/slam"]
    assert got["many"] == ["cans/r0/health/slam", "cans/r0/health/slam/detail", "cans/r0/health"]
    assert got["robots"] == ["cans/r0/health/slam", "cans/r1/health/imaging"]
    assert got["none"] == []


def test_in_process_unsubscribe_and_close():
    got = []
    bus = make_bus()
    sub = bus.subscribe("x", lambda k, m: got.append(m.pid))
    bus.publish("x", note("", 1))
    sub.close()
    sub.close()  # idempotent
    bus.publish("x", note("", 2))
    assert got == [1]
    assert not bus.wait_for_subscriber("x", 0)
    bus.close()
    with pytest.raises(BusError, match="closed"):
        bus.publish("x", note("", 3))


def test_in_process_queryable():
    bus = make_bus()
    seen = []

    def handler(key, request):
        seen.append((key, request))
        if request is None:
            return note("no-request", 0)
        if request.state == "neg":
            raise InputError(f"state must not be 'neg', got {request.state!r}")
        if request.pid == 0:
            return None
        return note("doubled", 2 * request.pid)

    assert bus.get(Topic.QUERY, note("q", 1)) == []  # nobody answers yet
    assert not bus.wait_for_queryable(Topic.QUERY, 0)
    bus.declare_queryable(Topic.QUERY, handler)
    assert bus.wait_for_queryable(Topic.QUERY, 0)
    assert bus.get(Topic.QUERY, note("q", 21)) == [Reply("cans/r0/kvdb/query", note("doubled", 42))]
    assert bus.get(Topic.QUERY) == [Reply("cans/r0/kvdb/query", note("no-request", 0))]
    assert bus.get(Topic.QUERY, note("q", 0)) == []
    (err,) = bus.get(Topic.QUERY, note("neg", 5))
    assert not err.ok and err.message is None and "state must not be 'neg'" in err.error
    (bad,) = bus.get_bytes(Topic.QUERY, GARBAGE)
    assert not bad.ok and "malformed request" in bad.error
    assert seen[0] == ("cans/r0/kvdb/query", note("q", 21))
    assert len(seen) == 4  # the malformed request never reached the handler
    counts = bus.drop_counts()
    assert counts[("cans/r0/kvdb/query", "rejected:InputError")] == 1
    assert counts[("cans/r0/kvdb/query", "request:decode:msgpack")] == 1
    # a wildcard query reaches every matching queryable, in declaration order
    bus.declare_queryable("kvdb/other", lambda k, r: note("other", 0))
    replies = bus.get("kvdb/*", note("q", 2))
    assert [r.key for r in replies] == ["cans/r0/kvdb/query", "cans/r0/kvdb/other"]


def _admit_case(bus, get, get_bytes, ready=lambda: True):
    """Shared by both buses: ``admit`` answers before the request is decoded."""
    gate = {"refuse": False, "raise": False}
    handled = []
    refusal = note("overloaded", 0)

    def admit():
        if gate["raise"]:
            raise RuntimeError("gate broke")
        return refusal if gate["refuse"] else None

    def handler(key, request):
        handled.append(request)
        return note("answer", request.pid)

    bus.declare_queryable(Topic.QUERY, handler, admit=admit)
    assert ready()
    assert [r.message for r in get(note("q", 1))] == [note("answer", 1)]
    gate["refuse"] = True
    for _ in range(3):  # the same refusal each time, the handler never asked
        assert [r.message for r in get(note("q", 2))] == [refusal]
    (r,) = get_bytes(GARBAGE)  # not even decoded
    assert r.message == refusal
    assert handled == [note("q", 1)]
    gate["raise"] = True
    (err,) = get(note("q", 3))
    assert not err.ok and "internal error: RuntimeError" in err.error
    return bus


def test_in_process_admit_sheds_queries_before_decoding():
    bus = make_bus()
    _admit_case(
        bus,
        lambda m: bus.get(Topic.QUERY, m),
        lambda data: bus.get_bytes(Topic.QUERY, data),
    )
    with pytest.raises(InputError, match="admit must be callable"):
        bus.declare_queryable(Topic.QUERY, lambda k, r: None, admit=3)


@pytest.mark.zenoh
def test_zenoh_admit_sheds_queries_before_decoding(zpair):
    a, b = zpair
    _admit_case(
        a,
        lambda m: b.get(Topic.QUERY, m, timeout_s=WAIT_S),
        lambda data: b.get_bytes(Topic.QUERY, data, timeout_s=WAIT_S),
        lambda: b.wait_for_queryable(Topic.QUERY, WAIT_S),
    )
    assert a.drop_counts() == {("cans/r0/kvdb/query", "callback:RuntimeError"): 1}


def test_in_process_liveliness():
    bus = make_bus()
    events = []
    early = bus.declare_token("sensor")
    bus.subscribe_liveliness(lambda r, a, alive: events.append((r, a, alive)))
    assert events == [("r0", "sensor", True)]  # history
    tok = bus.declare_token("imaging")
    tok2 = bus.declare_token("imaging")  # a second token on the same key is not a new event
    assert bus.alive_agents() == ["imaging", "sensor"]
    tok.close()
    assert bus.alive_agents() == ["imaging", "sensor"]
    tok2.close()
    early.close()
    assert bus.alive_agents() == []
    assert events == [
        ("r0", "sensor", True),
        ("r0", "imaging", True),
        ("r0", "imaging", False),
        ("r0", "sensor", False),
    ]
    quiet = []
    bus.subscribe_liveliness(lambda r, a, alive: quiet.append(a), agent="slam", history=False)
    bus.declare_token("planner")
    assert quiet == []


def test_in_process_bad_payload_counted_dropped_logged_once(caplog):
    bus = make_bus(max_message_bytes=1024)
    got = []
    bus.subscribe("slam/state", lambda k, m: got.append(m))
    with caplog.at_level(logging.WARNING, logger="cans.agents.runtime.bus"):
        bus.publish_bytes("slam/state", GARBAGE)
        bus.publish_bytes("slam/state", GARBAGE)
        bus.publish_bytes("slam/state", msgpack.packb({"kind": "no-such-message"}))
        bus.publish_bytes("slam/state", b"\x00" * 2000)
        bus.publish(Topic.STATE, note("good", 1))
    assert got == [note("good", 1)]
    assert bus.drop_counts() == {
        ("cans/r0/slam/state", "decode:msgpack"): 2,
        ("cans/r0/slam/state", "decode:envelope"): 1,
        ("cans/r0/slam/state", "oversized"): 1,
    }
    assert bus.dropped_total() == 4
    assert bus.drop_summary() == {
        "cans/r0/slam/state": {"decode:envelope": 1, "decode:msgpack": 2, "oversized": 1}
    }
    records = [r for r in caplog.records if r.name == "cans.agents.runtime.bus"]
    assert len(records) == 3  # once per kind
    with pytest.raises(InputError, match="max_message_bytes"):
        bus.publish(
            Topic.STATE,
            HealthMsg(agent="a", state="s", pid=0, counters={f"c{i}": i for i in range(200)}),
        )
    with pytest.raises(InputError, match="bytes"):
        bus.publish_bytes(Topic.STATE, "text")


def test_in_process_codec_bug_is_counted_not_raised():
    bus = InProcessBus(codec=BrokenCodec())
    got = []
    bus.subscribe("x", lambda k, m: got.append(m))
    bus.publish("x", note("a", 1))
    assert got == []
    assert bus.drop_counts() == {("cans/r0/x", "decode:unexpected-ZeroDivisionError"): 1}


def test_in_process_is_deterministic():
    def run() -> list:
        bus = make_bus()
        log = []
        box = bus.latest("**")
        for name in ("a", "b", "c"):
            bus.subscribe(f"{name}/*", lambda k, m, name=name: log.append((name, k, m.pid)))
        rng = random.Random(3)
        for i in range(200):
            topic = f"{rng.choice('abc')}/{rng.choice('xy')}"
            bus.publish(topic, note("", i))
            if rng.random() < 0.3:
                log.append(("take", box.take()))
        return [*log, box.stats()]

    assert run() == run()


def test_latest_value_keeps_newest_and_counts_drops():
    bus = make_bus()
    box = bus.latest(Topic.FEATURES)
    assert box.take() is None
    for i in range(5):
        bus.publish(Topic.FEATURES, note("", i))
    assert box.peek() == note("", 4)
    assert box.take_with_key() == ("cans/r0/imaging/features", note("", 4))
    assert box.take() is None
    bus.publish(Topic.FEATURES, note("", 5))
    assert box.wait(0) == note("", 5)
    assert box.stats() == {"received": 6, "taken": 2, "dropped": 4, "pending": 0}
    box.close()
    bus.publish(Topic.FEATURES, note("", 6))
    assert box.received == 6
    with pytest.raises(InputError):
        box.wait(-1)


def test_latest_value_is_thread_safe():
    box: LatestValue[int] = LatestValue()
    n = 20000
    taken: list[int] = []
    done = threading.Event()

    def produce():
        for i in range(n):
            box("k", i)
        done.set()

    t = threading.Thread(target=produce)
    t.start()
    while not done.is_set():
        v = box.wait(0.05)
        if v is not None:
            taken.append(v)
    t.join()
    last = box.take()
    if last is not None:
        taken.append(last)
    assert taken == sorted(taken) and len(set(taken)) == len(taken)
    assert taken[-1] == n - 1  # the newest value is never lost
    assert box.received == n and box.taken == len(taken)
    assert box.dropped == n - len(taken)


def test_bus_is_an_interface():
    assert issubclass(InProcessBus, Bus) and issubclass(ZenohBus, Bus)
    with pytest.raises(TypeError):
        Bus()  # abstract
    with pytest.raises(InputError, match="BusConfig"):
        InProcessBus({"robot": "r0"})


# --------------------------------------------------------------------------------------------
# Zenoh config
# --------------------------------------------------------------------------------------------


def _config_json(c) -> dict:
    return json.loads(str(c))


@pytest.mark.parametrize(
    ("kw", "listen", "connect"),
    [
        ({}, ["tcp/127.0.0.1:7447"], []),
        ({"listen": [], "connect": ["tcp/127.0.0.1:7447"]}, [], ["tcp/127.0.0.1:7447"]),
        ({"mode": "client", "listen": []}, [], []),
        ({"listen": ["tcp/[::1]:7000", "udp/127.0.0.1:7001"]}, None, []),
    ],
)
def test_zenoh_config_is_explicit_and_closed(kw, listen, connect):
    cfg = BusConfig(**kw)
    j = _config_json(zenoh_config(cfg))
    assert j["mode"] == cfg.mode
    assert j["scouting"]["multicast"]["enabled"] is False
    assert j["scouting"]["gossip"]["enabled"] is False
    assert j["listen"]["endpoints"] == (cfg.listen if listen is None else listen)
    assert j["connect"]["endpoints"] == connect
    for e in j["listen"]["endpoints"]:
        assert busmod._endpoint_host(e) not in ("", "0.0.0.0", "::")


def test_zenoh_config_overrides_and_defaults():
    j = _config_json(zenoh_config(listen=[], connect=["tcp/10.1.2.3:7447"]))
    assert j["listen"]["endpoints"] == [] and j["connect"]["endpoints"] == ["tcp/10.1.2.3:7447"]
    assert j["mode"] == "peer"


@pytest.mark.parametrize(
    "listen",
    [["tcp/0.0.0.0:7447"], ["tcp/[::]:7447"], ["tcp/:7447"], ["7447"], ["tcp/127.0.0.1:1", ""]],
)
def test_zenoh_config_rejects_all_interfaces(listen):
    with pytest.raises(ConfigError):
        zenoh_config(BusConfig(), listen=listen)


def test_zenoh_config_rejects_bad_connect():
    with pytest.raises(ConfigError):
        zenoh_config(connect="tcp/127.0.0.1:7447")  # a str, not a list
    with pytest.raises(ConfigError):
        zenoh_config(connect=["nonsense"])


# --------------------------------------------------------------------------------------------
# Zenoh: two sessions on loopback
# --------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def zpair():
    """Two Zenoh buses of robot r0: ``a`` listens on a free loopback port, ``b`` connects to it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = BusConfig(max_message_bytes=4096)
    with ZenohBus(cfg, listen=[endpoint], connect=[]) as a:
        with ZenohBus(cfg, listen=[], connect=[endpoint]) as b:
            yield a, b
    assert a.closed and b.closed


class Collector:
    """A callback that records messages and sets an event once it holds ``n`` of them."""

    def __init__(self, n: int = 1) -> None:
        self.items: list = []
        self.n = n
        self.event = threading.Event()
        self.lock = threading.Lock()

    def __call__(self, *args) -> None:
        with self.lock:
            self.items.append(args)
            if len(self.items) >= self.n:
                self.event.set()

    def wait(self) -> list:
        assert self.event.wait(WAIT_S), f"only {len(self.items)} of {self.n} arrived"
        with self.lock:
            return list(self.items)


@pytest.mark.zenoh
def test_zenoh_pub_sub_and_bad_payloads(zpair, caplog):
    a, b = zpair
    got = Collector(3)
    a.subscribe("slam/*", got)
    assert b.wait_for_subscriber(Topic.STATE, WAIT_S)
    with caplog.at_level(logging.WARNING, logger="cans.agents.runtime.bus"):
        b.publish_bytes(Topic.STATE, GARBAGE)
        b.publish(Topic.STATE, note("one", 1))
        b.publish_bytes(Topic.STATE, GARBAGE)
        b.publish_bytes(Topic.STATE, b"\x00" * 5000)  # above a's max_message_bytes
        b.publish(Topic.STATE, note("two", 2))
        b.publish(Topic.STATE, note("three", 3))
        items = got.wait()
    assert items == [
        ("cans/r0/slam/state", note(t, i)) for t, i in ((("one", 1)), ("two", 2), ("three", 3))
    ]
    # one publisher, reliable and ordered: the bad ones arrived before "three"
    assert a.drop_counts() == {
        ("cans/r0/slam/state", "decode:msgpack"): 2,
        ("cans/r0/slam/state", "oversized"): 1,
    }
    assert len([r for r in caplog.records if r.name == "cans.agents.runtime.bus"]) == 2
    assert b.drop_counts() == {}


@pytest.mark.zenoh
def test_zenoh_random_bytes_on_every_topic_are_all_dropped(zpair):
    a, b = zpair
    rng = random.Random(13)
    sentinel = Collector(1)
    a.subscribe("**", sentinel)
    assert b.wait_for_subscriber(health_topic("end"), WAIT_S)
    per_topic = 5
    for topic in Topic:
        for _ in range(per_topic):
            b.publish_bytes(topic, rng.randbytes(rng.randint(0, 300)))
    b.publish(health_topic("end"), note("end", 1))
    assert sentinel.wait() == [("cans/r0/health/end", note("end", 1))]
    summary = a.drop_summary()
    assert set(summary) == {key_expr("r0", t) for t in Topic}
    assert all(sum(kinds.values()) == per_topic for kinds in summary.values())
    assert all(k.startswith("decode:") for kinds in summary.values() for k in kinds)


@pytest.mark.zenoh
def test_zenoh_callback_errors_are_counted(zpair):
    a, b = zpair
    after = Collector(1)

    def explode_once(key, msg):
        if msg.pid == 0:
            raise RuntimeError("agent bug")
        after(key, msg)

    a.subscribe("x", explode_once)
    assert b.wait_for_subscriber("x", WAIT_S)
    b.publish("x", note("boom", 0))
    b.publish("x", note("fine", 1))
    assert after.wait() == [("cans/r0/x", note("fine", 1))]  # the subscriber survived
    assert a.drop_counts() == {("cans/r0/x", "callback:RuntimeError"): 1}


@pytest.mark.zenoh
def test_zenoh_latest_value_counts_drops(zpair):
    a, b = zpair
    n = 50
    box: LatestValue[HealthMsg] = LatestValue()
    all_arrived = Collector(n)

    def both(key, msg):  # one subscriber: Zenoh orders samples per subscriber, not across them
        box(key, msg)
        all_arrived(key, msg)

    a.subscribe(Topic.FEATURES, both)
    assert b.wait_for_subscriber(Topic.FEATURES, WAIT_S)
    for i in range(n):
        b.publish(Topic.FEATURES, note("f", i))
    all_arrived.wait()
    assert box.take() == note("f", n - 1)
    assert box.stats() == {"received": n, "taken": 1, "dropped": n - 1, "pending": 0}


@pytest.mark.zenoh
def test_zenoh_query_reply_round_trip(zpair):
    a, b = zpair

    def handler(key, request):
        if request is None:
            return note("empty", 0)
        if request.state == "neg":
            raise InputError(f"state must not be 'neg', got {request.state!r}")
        return note(request.state.upper(), request.pid + 1)

    a.declare_queryable(Topic.QUERY, handler)
    assert b.wait_for_queryable(Topic.QUERY, WAIT_S)
    assert b.get(Topic.QUERY, note("abc", 41), timeout_s=WAIT_S) == [
        Reply("cans/r0/kvdb/query", note("ABC", 42))
    ]
    assert b.get(Topic.QUERY, timeout_s=WAIT_S) == [Reply("cans/r0/kvdb/query", note("empty", 0))]
    (err,) = b.get(Topic.QUERY, note("neg", 1), timeout_s=WAIT_S)
    assert not err.ok and "state must not be 'neg'" in err.error
    (bad,) = b.get_bytes(Topic.QUERY, GARBAGE, timeout_s=WAIT_S)
    assert not bad.ok and "malformed request" in bad.error
    # the wildcard query of a third robot name reaches nobody; of '*' reaches a
    assert b.get(Topic.QUERY, note("x", 1), robot="r9", timeout_s=WAIT_S) == []
    assert len(b.get("kvdb/*", note("x", 1), robot="*", timeout_s=WAIT_S)) == 1
    assert a.drop_counts() == {
        ("cans/r0/kvdb/query", "rejected:InputError"): 1,
        ("cans/r0/kvdb/query", "request:decode:msgpack"): 1,
    }


@pytest.mark.zenoh
def test_zenoh_range_query_with_real_messages(zpair):
    """A toy store answers RangeQueryMsg with RangeReplyMsg; checked against a numpy filter."""
    a, b = zpair
    rng = np.random.default_rng(5)
    centroids = rng.uniform(-2, 2, (40, 3))

    def answer(key, q: RangeQueryMsg) -> RangeReplyMsg:
        q.check_metrics(["x", "y", "z"])
        keep = np.ones(len(centroids), bool)
        for name, (lo, hi) in q.intervals().items():
            col = centroids[:, "xyz".index(name)]
            keep &= (col >= lo) & (col <= hi)
        ids = np.flatnonzero(keep)[: q.limit]
        n = len(ids)
        return RangeReplyMsg.from_table(
            ids.astype(np.int64),
            ["ellipsoid"] * n,
            np.ones(n, np.int64),
            ["x", "y", "z"],
            centroids[ids],
            truncated=bool(keep.sum() > q.limit),
        )

    a.declare_queryable(Topic.QUERY, answer)
    assert b.wait_for_queryable(Topic.QUERY, WAIT_S)
    (reply,) = b.get(
        Topic.QUERY, RangeQueryMsg(bounds={"x": [-1, 1], "y": [0, 2]}), timeout_s=WAIT_S
    )
    truth = np.flatnonzero(
        (np.abs(centroids[:, 0]) <= 1) & (centroids[:, 1] >= 0) & (centroids[:, 1] <= 2)
    )
    assert isinstance(reply.message, RangeReplyMsg) and len(truth) > 0
    np.testing.assert_array_equal(reply.message.ids, truth)
    np.testing.assert_array_equal(reply.message.centroid_m, centroids[truth])
    (err,) = b.get(Topic.QUERY, RangeQueryMsg(bounds={"w": [0, 1]}), timeout_s=WAIT_S)
    assert not err.ok and "w" in err.error


@pytest.mark.zenoh
def test_zenoh_undecodable_reply_is_counted(zpair):
    a, b = zpair
    # a raw Zenoh queryable answering garbage, as a faulty client in another language might
    key = key_expr("r0", "kvdb/raw")

    def raw(query):
        with query:
            query.reply(key, GARBAGE)

    q = a.session.declare_queryable(key, raw)
    try:
        assert b.wait_for_queryable("kvdb/raw", WAIT_S)
        assert b.get("kvdb/raw", timeout_s=WAIT_S) == []
        assert b.drop_counts() == {(key, "reply:decode:msgpack"): 1}
    finally:
        q.undeclare()


@pytest.mark.zenoh
def test_zenoh_liveliness_appear_and_disappear(zpair):
    a, b = zpair
    appeared = Collector(1)
    vanished = Collector(1)

    def on_change(robot, agent, alive):
        (appeared if alive else vanished)(robot, agent)

    a.subscribe_liveliness(on_change)
    token = b.declare_token("imaging")
    assert appeared.wait() == [("r0", "imaging")]
    assert a.alive_agents(timeout_s=WAIT_S) == ["imaging"]
    token.close()
    assert vanished.wait() == [("r0", "imaging")]
    assert a.alive_agents(timeout_s=WAIT_S) == []


@pytest.mark.zenoh
def test_zenoh_liveliness_history_and_session_death():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ZenohBus(listen=[endpoint], connect=[]) as watcher:
        agent = ZenohBus(listen=[], connect=[endpoint])
        agent.declare_token("slam")
        present = Collector(1)
        gone = Collector(1)
        # declared after the token: history reports it; the session's close withdraws it
        watcher.subscribe_liveliness(
            lambda r, a, alive: (present if alive else gone)(r, a), agent="slam"
        )
        assert present.wait() == [("r0", "slam")]
        agent.close()
        assert gone.wait() == [("r0", "slam")]
        with pytest.raises(BusError, match="closed"):
            agent.publish("x", note("", 0))


@pytest.mark.zenoh
def test_zenoh_open_failure_is_a_bus_error():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(BusError, match=f"127.0.0.1:{port}"):
            ZenohBus(listen=[f"tcp/127.0.0.1:{port}"], connect=[])


_FORGETFUL = """
import sys, time
from cans.agents.runtime.bus import ZenohBus
from cans.config.bus import BusConfig

ep = sys.argv[1]
router = ZenohBus(BusConfig(mode="router", listen=[ep], connect=[]), shared_memory=False)
client = ZenohBus(BusConfig(mode="client", listen=[], connect=[ep]), shared_memory=False)
router.subscribe("goal", lambda key, msg: None)
router.subscribe_liveliness(lambda robot, agent, alive: None, history=False)
router.declare_queryable("kvdb/query", lambda key, request: None)
client.declare_token("forgetful")
time.sleep(0.2)
print("leaving without close", flush=True)
"""


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_a_process_that_never_closes_its_buses_still_exits():
    # zenoh-python runs each Python callback on a non-daemon thread that ends only with its
    # session; Python joins those threads at exit before atexit runs, so such a process used
    # to hang forever (found by a scratch script that hung the same way)
    import subprocess
    import sys

    from realtime_harness import ROOT, env, free_port

    proc = subprocess.run(
        [sys.executable, "-c", _FORGETFUL, f"tcp/127.0.0.1:{free_port()}"],
        env=env(), cwd=ROOT, capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "leaving without close" in proc.stdout


def test_a_reply_of_another_version_is_an_error_reply_not_nothing():
    """A build answering in another schema version: the caller learns why, it does not see an
    empty answer (docs/wire-format.md, Versioning)."""
    from cans.agents.runtime.messages import QUERY_SCHEMA_VERSION

    bus = InProcessBus()
    old = RangeReplyMsg.model_construct(**{**dict(RangeReplyMsg.failure("x")), "schema_version": 1})
    bus.declare_queryable(Topic.QUERY, lambda _k, _r: old)
    (r,) = bus.get(Topic.QUERY, RangeQueryMsg())
    assert not r.ok and r.error.startswith("a reply of another version (version: range_reply")
    assert f"this build reads range_reply version {QUERY_SCHEMA_VERSION}" in r.error
    assert bus.drop_summary()  # and counted
