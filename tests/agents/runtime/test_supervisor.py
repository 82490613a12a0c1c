"""The supervisor with dummy agents: restarts, policies, back-off, agents.json, ordered stop.

Agents are real processes on a loopback Zenoh router; every wait ends on an event (token,
announcement on ``health/supervisor``, process exit) with an upper bound.
"""

from __future__ import annotations

import json
import os
import signal

import pytest
from realtime_dummies import read_events
from realtime_harness import (
    agents_json,
    dummy,
    launch_log,
    manifest,
    start_launch,
    stop,
    write_config,
)

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(120)]


_LAUNCHED: list = []


@pytest.fixture(autouse=True)
def _stop_launched():
    yield
    while _LAUNCHED:  # a failed test must not leave a supervisor (or its agents) behind
        proc = _LAUNCHED.pop()
        if proc.poll() is None:
            stop(proc)


def _run(tmp_path, endpoint, agents, watcher=None, **launch):
    watch = None if watcher is None else watcher.endpoint
    cfg = write_config(tmp_path / "cans.toml", manifest(agents, endpoint, watch=watch, **launch))
    out = tmp_path / "run"
    proc = start_launch(cfg, out)
    _LAUNCHED.append(proc)
    return proc, out


def test_sigkill_restarts_the_agent_and_agents_json_follows(tmp_path, endpoint, watcher):
    agents = {
        "ticker": dummy("Ticker", trigger="rate", rate_hz=20.0, backoff_initial_s=0.05),
        "echo": dummy("Echo", restart="never"),
    }
    proc, out = _run(tmp_path, endpoint, agents, watcher)
    w = watcher
    try:
        w.wait_alive("ticker", "echo")
        c = w.wait_supervisor(lambda c: c.get("ticker.pid", 0) > 0)
        old_pid = c["ticker.pid"]
        assert agents_json(out)["ticker"]["pid"] == old_pid
        t_kill = __import__("time").monotonic()
        os.kill(old_pid, signal.SIGKILL)
        c = w.wait_supervisor(lambda c: c["ticker.restarts"] == 1 and c["ticker.pid"] != old_pid)
        w.wait(
            lambda: any(a == "ticker" and up and t > t_kill for a, up, t in w.token_log),
            what="the new ticker token",
        )
        t_up = next(t for a, up, t in w.token_log if a == "ticker" and up and t > t_kill)
        restart_s = t_up - t_kill
        print(f"restart after SIGKILL: {restart_s:.3f} s")
        w.wait_supervisor(lambda c: c["ticker.exits"] == 1)
        # the file is written before each announcement: once running is announced, it says so
        w.wait(lambda: agents_json(out)["ticker"]["state"] == "running", what="state running")
        info = agents_json(out)["ticker"]
        assert info["pid"] == c["ticker.pid"] != old_pid
        assert info["restarts"] == 1
        assert info["last_exit"] == -signal.SIGKILL
        assert 0 < info["restart_s"] < 30
        # policy never: echo stays dead
        echo_pid = agents_json(out)["echo"]["pid"]
        os.kill(echo_pid, signal.SIGKILL)
        w.wait_supervisor(lambda c: c["echo.exits"] == 1)
        info = agents_json(out)["echo"]
        assert info["state"] == "failed" and info["restarts"] == 0
        assert info["last_exit"] == -signal.SIGKILL
        assert w.tokens.get("echo") is False or w.bus.alive_agents() == ["ticker"]
    finally:
        rc = stop(proc)
    assert rc == 1, launch_log(out)  # echo ended failed
    assert agents_json(out)["ticker"]["state"] == "stopped"


def test_backoff_doubles_and_the_window_caps_restarts(tmp_path, endpoint):
    agents = {
        "crasher": dummy(
            "Crasher",
            backoff_initial_s=0.2,
            backoff_max_s=0.5,
            max_restarts=3,
            restart_window_s=60.0,
        )
    }
    proc, out = _run(tmp_path, endpoint, agents)
    rc = proc.wait(60)  # every agent ended (failed): the supervisor stops by itself
    assert rc == 1, launch_log(out)
    info = agents_json(out)["crasher"]
    assert info["state"] == "failed"
    assert info["restarts"] == 3
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["agents"]["crasher"]["restart_delays_s"] == [0.2, 0.4, 0.5]
    starts = [t for a, e, t, _ in read_events(out) if a == "crasher" and e == "setup"]
    assert len(starts) == 4
    gaps = [b - a for a, b in zip(starts, starts[1:], strict=False)]
    # each gap is at least the back-off delay (the process start adds to it)
    for gap, delay in zip(gaps, [0.2, 0.4, 0.5], strict=True):
        assert gap >= delay
    assert "giving up" in launch_log(out)


def test_sigterm_stops_in_order_and_every_agent_finishes(tmp_path, endpoint, watcher):
    agents = {
        "a": dummy("Ticker", trigger="rate", rate_hz=50.0),
        "b": dummy("Echo"),
        "c": dummy("Idle"),
        "d": dummy("Idle"),
    }
    proc, out = _run(tmp_path, endpoint, agents, watcher, stop_order=["a", "b"])
    watcher.wait_alive("a", "b", "c", "d")
    proc.send_signal(signal.SIGUSR1)  # its stacks to its log; it runs on
    watcher.wait(lambda: "(most recent call first)" in launch_log(out), what="the stack dump")
    rc = stop(proc)
    assert rc == 0, launch_log(out)
    assert "supervisor.py" in launch_log(out) and "in run_realtime" in launch_log(out)
    ev = read_events(out)
    fin = {a: t for a, e, t, _ in ev if e == "finish"}
    assert set(fin) == {"a", "b", "c", "d"}
    assert fin["a"] < fin["b"] < min(fin["c"], fin["d"])
    info = agents_json(out)
    assert all(v["state"] == "stopped" and v["last_exit"] == 0 for v in info.values()), info
    timing = (out / "timing.csv").read_text().splitlines()
    assert timing[0] == "frame,stage,ms"
    ticks = [ln.split(",") for ln in timing[1:] if ln.split(",")[1] == "a"]
    assert [int(t[0]) for t in ticks] == list(range(1, len(ticks) + 1)) and len(ticks) >= 1
    import json

    assert "a" in json.loads((out / "summary.json").read_text())["stage_median_ms"]
    for v in info.values():
        with pytest.raises(ProcessLookupError):
            os.kill(v["pid"], 0)


def test_an_agent_that_does_not_stop_is_killed_after_giving_its_stacks(tmp_path, endpoint, watcher):
    agents = {"hangsinfinish": dummy("HangsInFinish", stop_timeout_s=1.0), "idle": dummy("Idle")}
    proc, out = _run(tmp_path, endpoint, agents, watcher)
    watcher.wait_alive("hangsinfinish", "idle")
    assert stop(proc) == 1  # a stop that had to kill
    info = agents_json(out)
    assert info["hangsinfinish"]["state"] == "failed", info
    assert info["hangsinfinish"]["last_exit"] == -signal.SIGKILL, info
    assert info["idle"]["state"] == "stopped", info
    assert "hangsinfinish did not stop within 1.0 s" in launch_log(out)
    log = (out / "logs" / "hangsinfinish.log").read_text(errors="replace")
    assert "(most recent call first)" in log and "in finish" in log, log[-3000:]


def test_end_of_source_stops_the_run(tmp_path, endpoint):
    agents = {"src": dummy("FiniteSource"), "echo": dummy("Echo")}
    proc, out = _run(tmp_path, endpoint, agents, stop_order=["src", "echo"], finish_agent="src")
    rc = proc.wait(60)
    assert rc == 0, launch_log(out)
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["stop_reason"] == "end of source"
    ev = read_events(out)
    fin = {a: (t, d) for a, e, t, d in ev if e == "finish"}
    assert fin["src"][0] < fin["echo"][0]
    assert 1 <= int(fin["echo"][1]) <= 20


def test_the_summary_counts_frames_through_imaging(tmp_path, endpoint):
    agents = {"featsrc": dummy("FiniteImaging", trigger="rate", rate_hz=50.0)}
    proc, out = _run(tmp_path, endpoint, agents, stop_order=["featsrc"], finish_agent="featsrc")
    assert proc.wait(60) == 0, launch_log(out)
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["imaging_frames"] == 20
    assert 0 < summary["imaging_fps_while_running"] <= 60  # paced at 50 Hz


def test_the_summary_reports_the_frames_the_sensor_skipped(tmp_path, endpoint):
    agents = {"sensor": dummy("SkippingSensor")}
    proc, out = _run(tmp_path, endpoint, agents, stop_order=["sensor"], finish_agent="sensor")
    assert proc.wait(60) == 0, launch_log(out)
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_skipped_by_sensor"] == {"skipped_busy": 7, "skipped_late": 2}


def _wait_pid_exit(pid: int, timeout: float) -> bool:
    """Wait for a process that is not our child to exit (pidfd: an event, not a poll)."""
    import select

    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        return bool(select.select([fd], [], [], timeout)[0])
    finally:
        os.close(fd)


def test_agents_stop_by_themselves_when_the_supervisor_is_killed(tmp_path, endpoint, watcher):
    agents = {"ticker": dummy("Ticker", trigger="rate", rate_hz=20.0), "idle": dummy("Idle")}
    proc, out = _run(tmp_path, endpoint, agents, watcher)
    watcher.wait_alive("ticker", "idle")
    pids = [v["pid"] for v in agents_json(out).values()]
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)
    assert all(_wait_pid_exit(p, 15) for p in pids)


def test_garbage_on_every_topic_is_counted_and_no_agent_dies(tmp_path, endpoint, watcher):
    import random

    import msgpack

    from cans.agents.runtime.messages import TOPIC_MESSAGES, GoalMsg, RangeQueryMsg, encode

    agents = {
        "omnivore": dummy("Omnivore", health_period_s=0.1),
        "mapwriter": dummy("MapWriter", store="write", trigger="rate", rate_hz=200.0),
        # nice 0: at its default nice 19 the query agent, until its first query, can be starved
        # past the gets' timeout on a loaded machine (as in the query flood test below)
        "query": {"store": "read", "health_period_s": 0.1, "nice": 0},
    }
    proc, out = _run(tmp_path, endpoint, agents, watcher, keep_defaults=("query",))
    w = watcher
    c = w.health
    w.wait_alive("omnivore", "mapwriter", "query")
    topics = [t for t in TOPIC_MESSAGES if t != "kvdb/query"]
    for t in topics:
        assert w.bus.wait_for_subscriber(t, 10), t
    rng = random.Random(5)
    good = encode(GoalMsg(position_m=[1.0, 2.0, 3.0]))
    sent = 0
    for t in topics:
        for _ in range(10):
            blob = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 200)))
            w.bus.publish_bytes(t, blob)
            w.bus.publish_bytes(t, good[: rng.randrange(1, len(good))])
            sent += 2
        w.bus.publish_bytes(t, good if t != "planning/goal" else b"\xc1")  # wrong kind or bad
        sent += 1
    base = {"kind": "range_query", "schema_version": 2, "feature_kind": None}
    for raw in (b"\xc1", msgpack.packb({**base, "bounds": {"x": [2.0, 1.0]}, "limit": 1})):
        (r,) = w.bus.get_bytes("kvdb/query", raw, timeout_s=5)
        assert "malformed request" in r.error
    (r,) = w.bus.get("kvdb/query", RangeQueryMsg(bounds={"nope": [0, 1]}), timeout_s=5)
    assert "unknown metric(s) nope" in r.message.error
    # the same garbage on the query agent's own endpoint: refused there too, counted
    import tomllib

    from cans.agents.runtime.bus import ZenohBus
    from cans.config.bus import BusConfig

    own = tomllib.loads((out / "config.toml").read_text())["launch"]["agents"]["query"]["listen"]
    direct_cfg = BusConfig(mode="client", listen=[], connect=own)
    with ZenohBus(direct_cfg, shared_memory=False) as direct:
        assert direct.wait_for_queryable("kvdb/query", 10)
        for raw in (b"\xc1", b"\x92\x01"):
            (r,) = direct.get_bytes("kvdb/query", raw, timeout_s=5)
            assert "malformed request" in r.error
    w.wait(lambda: c.get("query") and c["query"].counters.get("direct_bus_dropped") == 2)
    # every payload reached the omnivore and every one was dropped before its mailboxes:
    # random bytes, truncated messages, and valid messages of the wrong kind for the topic

    def counted() -> bool:
        h = c.get("omnivore")
        if h is None:
            return False
        recv = sum(v for k, v in h.counters.items() if k.endswith(".received"))
        return h.counters["bus_dropped"] + recv == sent

    w.wait(counted, what="every injected payload counted")
    assert c["omnivore"].counters["bus_dropped"] == sent
    assert all(v == 0 for k, v in c["omnivore"].counters.items() if k.endswith(".received"))
    w.wait(lambda: c.get("query") and c["query"].counters.get("query_errors") == 1)
    # a loaded machine may still be writing: features are published before they are reported
    w.wait(lambda: c.get("mapwriter") and c["mapwriter"].counters.get("features", 0) >= 5)
    (r,) = w.bus.get("kvdb/query", RangeQueryMsg(bounds={"x": [0, 4]}), timeout_s=5)
    assert r.ok and r.message.error is None and list(r.message.ids) == [0, 1, 2, 3, 4]
    sup = w.wait_supervisor(lambda c: True)
    assert all(sup[f"{n}.restarts"] == 0 and sup[f"{n}.exits"] == 0 for n in agents), (
        sup,
        launch_log(out),
    )
    from cans.kvdb.shm import list_segments

    run_id = launch_log(out).split("cans launch: run ", 1)[1].split(" ", 1)[0]
    assert list_segments(run_id, "mapwriter")  # the shared store while running
    assert stop(proc) == 0, launch_log(out)
    assert list_segments(run_id) == []  # and no segment outlives the run


def test_a_restart_promotes_the_warm_spare(tmp_path, endpoint, watcher):
    import time

    agents = {"ticker": dummy("Ticker", trigger="rate", rate_hz=20.0, backoff_initial_s=0.05)}
    proc, out = _run(tmp_path, endpoint, agents, watcher)
    w = watcher
    w.wait_alive("ticker", "ticker-standby")
    info = agents_json(out)["ticker"]
    spare = info["spare_pid"]
    assert spare is not None and spare != info["pid"]
    t_kill = time.monotonic()
    os.kill(info["pid"], signal.SIGKILL)
    c = w.wait_supervisor(lambda c: c["ticker.restarts"] == 1 and c["ticker.pid"] == spare)
    w.wait(
        lambda: any(a == "ticker" and up and t > t_kill for a, up, t in w.token_log),
        what="the promoted ticker's token",
    )
    t_up = next(t for a, up, t in w.token_log if a == "ticker" and up and t > t_kill)
    print(f"restart through the warm spare: {t_up - t_kill:.3f} s")
    w.wait(  # and a new spare warms up behind it
        lambda: any(a == "ticker-standby" and up and t > t_up for a, up, t in w.token_log),
        what="a new spare",
    )
    assert c["ticker.pid"] == spare
    assert stop(proc) == 0, launch_log(out)


def test_a_process_without_its_token_is_killed_after_the_liveliness_timeout(
    tmp_path, endpoint, watcher
):
    agents = {
        "zombie": dummy("Zombie", liveliness_timeout_s=0.5, max_restarts=1, backoff_initial_s=0.05),
        "idle": dummy("Idle"),
    }
    proc, out = _run(tmp_path, endpoint, agents, watcher)
    c = watcher.wait_supervisor(lambda c: c["zombie.exits"] == 2, timeout=60)
    assert c["zombie.restarts"] == 1
    info = agents_json(out)["zombie"]
    assert info["state"] == "failed" and info["last_exit"] == -signal.SIGKILL
    assert stop(proc) == 1
    assert "zombie: liveliness lost" in launch_log(out)
    # before the kill it was asked for its stacks: the log shows where it hung
    log = (out / "logs" / "zombie.log").read_text(errors="replace")
    assert log.count("(most recent call first)") >= 2 and "in step" in log, log[-3000:]


def test_an_agent_without_a_token_within_the_startup_timeout_is_killed(tmp_path, endpoint, watcher):
    agents = {
        "neverready": dummy("NeverReady", startup_timeout_s=1.0, restart="never"),
        "idle": dummy("Idle"),
    }
    proc, out = _run(tmp_path, endpoint, agents, watcher)
    watcher.wait_supervisor(lambda c: c["neverready.exits"] == 1, timeout=60)
    info = agents_json(out)["neverready"]
    assert info["state"] == "failed" and info["last_exit"] == -signal.SIGKILL
    assert info["restarts"] == 0
    assert stop(proc) == 1
    assert "neverready: no liveliness token after" in launch_log(out)
    log = (out / "logs" / "neverready.log").read_text(errors="replace")
    assert "(most recent call first)" in log and "in setup" in log, log[-3000:]


def test_a_query_flood_is_shed_and_every_query_gets_an_answer(tmp_path, endpoint, watcher):
    """1000 q/s for 2 s on the query agent's own endpoint, beside a map writer: the excess over
    its rate limit is refused, every query gets a reply (answer or refusal), nothing restarts.
    (What the flood costs the frame rate is measured by ``cans bench realtime``.)"""
    import tomllib

    from cans.agents.bench.bus import _Peer

    agents = {
        "mapwriter": dummy("MapWriter", store="write", trigger="rate", rate_hz=50.0),
        # nice 0: on a loaded machine a nice-19 agent could be starved past the gets' timeout,
        # and this test is about shedding and accounting, not about the CPU share
        "query": {"store": "read", "health_period_s": 0.1, "max_queries_per_s": 200.0, "nice": 0},
    }
    proc, out = _run(tmp_path, endpoint, agents, watcher, keep_defaults=("query",))
    w = watcher
    w.wait_alive("mapwriter", "query")
    own = tomllib.loads((out / "config.toml").read_text())["launch"]["agents"]["query"]["listen"]
    loader = _Peer("zenoh-load", own[0], 1000.0, 2.0)
    try:
        loader.go()
        got = json.loads(loader.result())
    finally:
        loader.close()
    assert got["sent"] >= 1000 and got["replies"] == got["sent"], got
    c = w.health
    w.wait(
        lambda: (
            "query" in c
            and c["query"].counters.get("queries", 0)
            + c["query"].counters.get("query_overloaded", 0)
            >= got["sent"]
        ),
        what="every load query counted",
    )
    q = c["query"].counters
    assert q["query_overloaded"] > 0 and 0 < q["queries"] < got["sent"]
    sup = w.wait_supervisor(lambda c: True)
    assert all(sup[f"{n}.restarts"] == 0 for n in agents), launch_log(out)
    assert stop(proc) == 0, launch_log(out)


def test_every_agent_stops_within_2_s_beside_two_cpu_hogs(tmp_path, endpoint, watcher):
    """Issue 15, item 4: the query agent (at its default nice 19) used to hang in the
    interpreter's final garbage collection on a loaded machine and was killed after 10 s."""
    import subprocess
    import sys

    agents = {
        "bigticker": dummy("BigTicker", trigger="rate", rate_hz=20.0),
        "omnivore": dummy("Omnivore"),
        "mapwriter": dummy("MapWriter", store="write", trigger="rate", rate_hz=20.0),
        "query": {"store": "read"},
    }
    hogs = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True)
        for _ in range(2)
    ]
    try:
        proc, out = _run(tmp_path, endpoint, agents, watcher, keep_defaults=("query",))
        watcher.wait_alive(*agents, timeout=90)
        for a in agents:  # the spares too: the stop must not race their start
            watcher.wait_alive(f"{a}-standby", timeout=90)
        assert stop(proc, timeout=60) == 0, launch_log(out)[-3000:]
    finally:
        for h in hogs:
            h.kill()
            h.wait(5)
    summary = json.loads((out / "summary.json").read_text())
    stops = {n: a["stop_s"] for n, a in summary["agents"].items()}
    assert all(a["state"] == "stopped" for a in summary["agents"].values()), summary["agents"]
    assert all(s is not None and s <= 2.0 for s in stops.values()), stops
