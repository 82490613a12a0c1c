"""Warm-ups and the replaying sensor's wait for warm consumers.

In one process: the warm-ups of the real agents leave no trace (nothing published, counted,
stored or written), the warm-up frame exercises both feature kinds, and the sensor's wait on an
:class:`InProcessBus` (tokens, timeout, exemptions). As processes on a loopback router: a
dummy's warm-up ends before its token (and a spare's before its standby token), and a replaying
sensor publishes no frame before a slowly warming consumer's token. Every wait is on an event
with a bound.
"""

from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np
import pytest
from realtime_dummies import read_events
from realtime_harness import (
    dummy,
    launch_log,
    manifest,
    start_launch,
    stop,
    write_config,
)

from cans.agents.nodes.dbutil import DbUtilAgent
from cans.agents.nodes.imaging import ImagingAgent
from cans.agents.nodes.match import MatchAgent
from cans.agents.nodes.sensor import SensorAgent, downstream_agents
from cans.agents.nodes.slam import SlamAgent
from cans.agents.runtime.agent import RunContext
from cans.agents.runtime.bus import InProcessBus, Topic
from cans.config import CansConfig, load_config
from cans.imaging.frames import Source
from cans.imaging.sources.synthetic.warmup import warm_up_frame
from cans.kvdb.store import Store

# -- in one process ----------------------------------------------------------------------------


def test_the_warm_up_frame_has_the_sources_dtypes_and_both_feature_kinds():
    from cans.imaging.pipeline import ImagingPipeline

    f = warm_up_frame()
    assert f.rgb.dtype == np.uint8 and f.depth_m.dtype == np.float32
    kinds = {x.kind for x in ImagingPipeline(CansConfig()).process(f).features}
    assert kinds == {"ellipsoid", "prism", "area"}  # extraction runs both fits, and the areas
    g = warm_up_frame(3)
    assert np.array_equal(g.rgb[:, 10:150], f.rgb[:, 7:147])  # the scene moved 3 px right


@pytest.mark.parametrize("cls", [ImagingAgent, SlamAgent, MatchAgent, DbUtilAgent])
def test_a_warm_up_leaves_no_trace(tmp_path, cls):
    cfg = CansConfig()
    bus = InProcessBus(cfg.bus)
    seen: list[str] = []
    for topic in (*cls.outputs, *cls.inputs):
        bus.subscribe(topic, lambda key, _msg: seen.append(key))
    store = Store(cfg.kvdb.metrics, cfg.kvdb)
    ctx = RunContext(config=cfg, out_dir=tmp_path, store=store)
    agent = cls(bus, ctx)
    agent.setup()
    files = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    stats = agent.stats()
    agent.warm_up()
    assert seen == []
    assert agent.stats() == stats and not agent.counters
    assert len(store) == 0
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == files
    assert getattr(agent, "last_result", None) is None
    if cls is SlamAgent:
        assert agent.ukf is None and agent.states == []
    agent.finish()
    agent.close()


def test_downstream_agents_follow_the_topics_of_the_manifest():
    launch = CansConfig().launch
    got = downstream_agents(launch, "sensor", ["sensor/rgbd", "sensor/imu"])
    # imaging and slam read the frames; match reads features, dbutil the buffer, planner the
    # state; query reads no topic
    assert got == ["dbutil", "imaging", "match", "planner", "slam"]
    cfg = load_config(None, ["launch.agents.imaging.enabled=false"])
    assert "imaging" not in downstream_agents(cfg.launch, "sensor", ["sensor/rgbd"])
    assert downstream_agents(launch, "sensor", ["planning/trajectory"]) == []


class _Frames(Source):
    def __init__(self, n: int) -> None:
        self.frames = [warm_up_frame(index=i, stamp_s=i / 30.0) for i in range(n)]

    def __iter__(self):
        return iter(self.frames)

    def close(self) -> None:
        pass


def _sensor(overrides=(), *, runtime="realtime", source=None, n=3, tokens=()):
    # the flow control (test_sensor_flow.py) off: these frames are never answered
    cfg = load_config(None, ["launch.sensor_flow_topic=null", *overrides])
    bus = InProcessBus(cfg.bus)
    frames: list[int] = []
    bus.subscribe(Topic.RGBD, lambda _k, m: frames.append(m.frame_index))
    alive = [bus.declare_token(t) for t in tokens]  # before setup: reported as history
    ctx = RunContext(config=cfg, source=source, frame_source=_Frames(n))
    if runtime is not None:
        ctx.runtime = runtime
    s = SensorAgent(bus, ctx, pace="max")
    s.setup()
    return s, bus, frames, alive


_SPARES = tuple(f"{a}-standby" for a in ("dbutil", "imaging", "match", "planner", "slam"))


def test_the_sensor_publishes_once_every_downstream_token_is_alive():
    # the agents and, since the default manifest keeps warm spares, their spares' tokens
    s, bus, frames, alive = _sensor(tokens=("imaging", "slam", "match", *_SPARES))
    alive.append(bus.declare_token("dbutil"))
    assert s.step(0.0) is False and frames == []  # planner missing (its spare is not it)
    alive.append(bus.declare_token("planner"))
    assert s.step(0.0) is True and frames == [0]
    alive[0].close()  # once started, the sensor no longer waits
    assert s.step(0.0) is True and frames == [0, 1]
    assert "ready_timeout" not in s.counters
    s.close()


def test_tokens_alive_before_the_sensor_started_count():
    s, bus, frames, _ = _sensor(tokens=("imaging", "slam", "match", "dbutil", "planner", *_SPARES))
    t0 = time.monotonic()
    assert s.step(0.0) is True and frames == [0]
    assert s.waited_s <= time.monotonic() - t0
    s.close()


def test_the_sensor_starts_anyway_after_the_timeout_and_warns_once(caplog):
    s, bus, frames, _ = _sensor(["launch.sensor_ready_timeout_s=0.3"])
    bus.declare_token("imaging")
    bus.declare_token("imaging-standby")
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="cans.agents.nodes.sensor"):
        for _ in range(20):  # each unready step waits at most 0.25 s
            if s.step(0.0):
                break
        assert s.step(0.0) and s.step(0.0)
    assert time.monotonic() - t0 >= 0.3
    assert frames == [0, 1, 2]
    assert s.counters["ready_timeout"] == 1
    warnings = [r.getMessage() for r in caplog.records if "liveliness token" in r.getMessage()]
    assert len(warnings) == 1
    assert "dbutil, dbutil-standby, match" in warnings[0] and "imaging" not in warnings[0]


def test_the_sensor_waits_for_the_warm_spares_too():
    # a spare warming up would take CPU from the first frames; without spares none is awaited
    s, bus, frames, alive = _sensor(tokens=("imaging", "slam", "match", "dbutil", "planner"))
    assert s.step(0.0) is False and frames == []
    alive += [bus.declare_token(t) for t in _SPARES]
    assert s.step(0.0) is True and frames == [0]
    s.close()
    s, bus, frames, _ = _sensor(
        ["launch.agents.planner.standby=false", "launch.agents.slam.restart=never"],
        tokens=("imaging", "slam", "match", "dbutil", "planner", "imaging-standby"),
    )
    assert s.step(0.0) is False  # match's and dbutil's spares missing
    for t in ("match-standby", "dbutil-standby"):
        bus.declare_token(t)
    assert s.step(0.0) is True and frames == [0]
    s.close()


@pytest.mark.parametrize(
    "kw",
    [
        {"source": "openni"},  # a live device
        {"runtime": None},  # lockstep
        {"overrides": ["launch.sensor_ready_timeout_s=0"]},  # switched off
    ],
)
def test_the_sensor_does_not_wait(kw):
    s, bus, frames, _ = _sensor(kw.pop("overrides", ()), **kw)
    assert s.step(0.0) is True and frames == [0]
    s.close()


def test_the_timeout_is_validated():
    from cans.config.errors import ConfigError

    with pytest.raises(ConfigError, match="sensor_ready_timeout_s"):
        load_config(None, ["launch.sensor_ready_timeout_s=-1"])


# -- as processes ------------------------------------------------------------------------------


def _launch(tmp_path, endpoint, watcher, agents, *extra, **launch):
    cfg = manifest(agents, endpoint, watch=watcher.endpoint, **launch)
    out = tmp_path / "run"
    proc = start_launch(write_config(tmp_path / "cans.toml", cfg), out, *extra)
    return proc, out


def _token_time(watcher, agent: str) -> float:
    return next(t for a, up, t in watcher.token_log if a == agent and up)


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_warm_up_ends_before_the_token_and_a_spare_warms_before_its_standby_token(
    tmp_path, endpoint, watcher
):
    proc, out = _launch(tmp_path, endpoint, watcher, {"slowwarm": dummy("SlowWarm")})
    try:
        watcher.wait_alive("slowwarm", "slowwarm-standby", timeout=60)
    finally:
        rc = stop(proc)
    assert rc == 0, launch_log(out)
    ev = [e for e in read_events(out) if e[0] == "slowwarm"]
    setup_pid = next(d for _, e, _, d in ev if e == "setup")
    warm = {d.split()[0]: float(d.split()[1]) for _, e, _, d in ev if e == "warm_up"}
    assert len(warm) == 2 and setup_pid in warm  # the agent and its spare
    (spare_pid,) = set(warm) - {setup_pid}
    order = [e for _, e, _, d in ev if d.split()[0] == setup_pid]
    assert order[:2] == ["setup", "warm_up"]
    # the warm-up takes 0.5 s: a token declared before it would be seen that much earlier
    assert warm[setup_pid] < _token_time(watcher, "slowwarm")
    assert warm[spare_pid] < _token_time(watcher, "slowwarm-standby")


def _first_frame_recorder(watcher) -> list[float]:
    seen: list[float] = []
    lock = threading.Lock()

    def on_frame(_key, _msg) -> None:
        with lock:
            seen.append(time.monotonic())

    watcher.bus.subscribe(Topic.RGBD, on_frame)
    return seen


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_a_replaying_sensor_publishes_nothing_before_a_slow_consumer_is_warm(
    tmp_path, endpoint, watcher, shared_data
):
    seen = _first_frame_recorder(watcher)
    agents = {"slowwarmframes": dummy("SlowWarmFrames", inputs=["sensor/rgbd"], standby=False)}
    src = f"tum:{shared_data / 'tum_fr1_rpy'}"
    proc, out = _launch(
        tmp_path,
        endpoint,
        watcher,
        agents,
        "--source",
        src,
        "--frames",
        "5",
        "--rate",
        "max",
        keep_defaults=("sensor",),
    )
    assert proc.wait(90) == 0, launch_log(out)
    assert len(seen) == 5
    assert min(seen) > _token_time(watcher, "slowwarmframes")
    ev = read_events(out)
    assert [d for a, e, _, d in ev if a == "slowwarmframes" and e == "finish"] == ["5"]
    sensor = json.loads((out / "summary.json").read_text())["agents"]["sensor"]["health"]
    assert sensor["counters"]["frames"] == 5 and "ready_timeout" not in sensor["counters"]


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_a_replaying_sensor_gives_up_waiting_after_the_timeout(
    tmp_path, endpoint, watcher, shared_data
):
    seen = _first_frame_recorder(watcher)
    agents = {"neverwarm": dummy("NeverWarm", inputs=["sensor/rgbd"], stop_timeout_s=1.0)}
    src = f"tum:{shared_data / 'tum_fr1_rpy'}"
    proc, out = _launch(
        tmp_path,
        endpoint,
        watcher,
        agents,
        "--source",
        src,
        "--frames",
        "3",
        keep_defaults=("sensor",),
        sensor_ready_timeout_s=1.0,
    )
    assert proc.wait(90) == 1, launch_log(out)  # the hung consumer is killed at the stop
    assert len(seen) == 3
    assert min(seen) - _token_time(watcher, "sensor") >= 1.0
    assert "neverwarm" not in watcher.tokens
    log = (out / "logs" / "sensor.log").read_text()
    assert log.count("no liveliness token from neverwarm") == 1
    sensor = json.loads((out / "summary.json").read_text())["agents"]["sensor"]["health"]
    assert sensor["counters"]["ready_timeout"] == 1
