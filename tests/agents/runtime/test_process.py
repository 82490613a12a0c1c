"""One agent as one process (``python -m cans.agents.runtime.process``) on a loopback router."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from realtime_dummies import read_events
from realtime_harness import ROOT, env, write_config

from cans.agents.runtime.bus import Topic
from cans.agents.runtime.messages import GoalMsg, encode

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(120)]


def spawn(tmp_path, watcher, agent, cls, **spec):
    cfg = {"launch": {"agents": {agent: {"agent_class": f"realtime_dummies:{cls}", **spec}}}}
    cfg["launch"]["agents"][agent].setdefault("health_period_s", 0.1)
    path = write_config(tmp_path / f"{agent}.toml", cfg)
    cmd = [sys.executable, "-m", "cans.agents.runtime.process", "--agent", agent, "--run-dir"]
    cmd += [str(tmp_path), "--config-file", str(path), "--connect", watcher.endpoint]
    cmd += ["--run-id", "p" + os.urandom(3).hex()]
    return subprocess.Popen(
        cmd, env=env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )


def finish(proc, timeout=20):
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out.decode(errors="replace")


def counters(w, agent, pred, what=""):
    w.wait(lambda: agent in w.health and pred(w.health[agent].counters), what=what or agent)
    return dict(w.health[agent].counters)


def test_event_driven_agent_steps_on_input_and_stops_cleanly(tmp_path, watcher):
    proc = spawn(tmp_path, watcher, "echo", "Echo")
    try:
        watcher.wait_alive("echo")
        assert watcher.bus.wait_for_subscriber(Topic.GOAL, 10)
        for i in range(5):
            watcher.bus.publish(Topic.GOAL, GoalMsg(position_m=np.array([i, 0.0, 0.0])))
        c = counters(watcher, "echo", lambda c: c.get("planning/goal.received") == 5)
        c = counters(watcher, "echo", lambda c: c.get("goals", 0) + c["planning/goal.dropped"] == 5)
        assert c["goals"] >= 1
        assert watcher.health["echo"].state == "running"
        assert watcher.health["echo"].pid == proc.pid
    finally:
        rc, out = finish(proc)
    assert rc == 0, out
    assert watcher.health["echo"].state == "stopped"
    fin = [d for a, e, _, d in read_events(tmp_path) if a == "echo" and e == "finish"]
    assert len(fin) == 1 and 1 <= int(fin[0]) <= 5
    watcher.wait(lambda: watcher.tokens.get("echo") is False, what="the token withdrawn")


def test_rate_driven_agent_publishes_every_tick(tmp_path, watcher):
    got = []
    done = threading.Event()

    def on_goal(_key, msg):
        got.append(float(msg.position_m[0]))
        if len(got) >= 10:
            done.set()

    watcher.bus.subscribe(Topic.GOAL, on_goal)
    proc = spawn(tmp_path, watcher, "ticker", "Ticker", trigger="rate", rate_hz=100.0)
    try:
        assert done.wait(20), got
    finally:
        rc, out = finish(proc)
    assert rc == 0, out
    assert got[:10] == sorted(got[:10]) and len(set(got[:10])) == 10


def test_finished_agent_reports_it_and_waits_to_be_stopped(tmp_path, watcher):
    watcher.bus.subscribe(Topic.GOAL, lambda _k, _m: None)  # the source waits for a listener
    proc = spawn(tmp_path, watcher, "src", "FiniteSource")
    try:
        watcher.wait(
            lambda: "src" in watcher.health and watcher.health["src"].state == "finished",
            what="state finished",
        )
        assert proc.poll() is None and watcher.tokens.get("src")
        assert watcher.health["src"].counters["work"] == 20
    finally:
        rc, out = finish(proc)
    assert rc == 0, out


def test_a_bug_in_step_exits_1(tmp_path, watcher):
    proc = spawn(tmp_path, watcher, "crasher", "Crasher")
    out, _ = proc.communicate(timeout=30)  # it exits by itself
    assert proc.returncode == 1
    assert "crasher: a bug on purpose" in out.decode()


def test_unknown_agent_exits_2_with_its_name(tmp_path):
    cmd = [sys.executable, "-m", "cans.agents.runtime.process", "--agent", "ghost", "--run-dir"]
    cmd += [str(tmp_path), "--connect", "tcp/127.0.0.1:1"]
    res = subprocess.run(cmd, env=env(), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "'ghost' is not in the manifest" in res.stderr


def test_garbage_on_its_input_is_counted_and_the_agent_lives_on(tmp_path, watcher):
    proc = spawn(tmp_path, watcher, "echo", "Echo")
    rng = random.Random(7)
    try:
        watcher.wait_alive("echo")
        assert watcher.bus.wait_for_subscriber(Topic.GOAL, 10)
        good = encode(GoalMsg(position_m=np.array([1.0, 2.0, 3.0])))
        bad = [bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 300))) for _ in range(30)]
        bad += [good[: rng.randrange(1, len(good))] for _ in range(10)]
        for b in bad:
            watcher.bus.publish_bytes(Topic.GOAL, b)
        watcher.bus.publish(Topic.GOAL, GoalMsg(position_m=np.array([9.0, 0.0, 0.0])))
        c = counters(watcher, "echo", lambda c: c.get("goals", 0) >= 1 and c["bus_dropped"] >= 1)
        c = counters(
            watcher, "echo", lambda c: c["bus_dropped"] + c["planning/goal.received"] == 41
        )
        assert c["bus_dropped"] >= 39  # a random blob may decode as nothing but fail: all bad
        assert proc.poll() is None
    finally:
        rc, out = finish(proc)
    assert rc == 0, out


def test_a_busy_producer_stops_promptly_on_sigterm(tmp_path, watcher):
    # a producer has nothing to drain: it stops after its current step (it used to keep
    # stepping through the drain, 1000 steps of 50 ms)
    proc = spawn(tmp_path, watcher, "slowproducer", "SlowProducer")
    watcher.wait_alive("slowproducer")
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=15)
    assert proc.returncode == 0, out
    assert [e for a, e, _, _ in read_events(tmp_path) if a == "slowproducer"][-1] == "finish"


def test_sigusr1_writes_every_threads_stack_to_the_log_and_the_agent_runs_on(tmp_path, watcher):
    proc = spawn(tmp_path, watcher, "echo", "Echo")
    watcher.wait_alive("echo")
    proc.send_signal(signal.SIGUSR1)
    assert watcher.bus.wait_for_subscriber(Topic.GOAL, 10)
    watcher.bus.publish(Topic.GOAL, GoalMsg(position_m=np.array([1.0, 0.0, 0.0])))
    counters(watcher, "echo", lambda c: c.get("planning/goal.received") == 1, "a goal after it")
    rc, out = finish(proc)
    assert rc == 0, out
    # faulthandler's dump: every Python thread with its frames, the main one in the runner
    assert "(most recent call first)" in out, out
    assert "in run_agent" in out and "in main" in out, out


def test_an_idle_event_driven_agent_stops_on_sigterm_without_waiting_out_its_idle(
    tmp_path, watcher
):
    import time

    # it sleeps on its wake event for up to idle_s = health period = 10 s: the stop wakes it
    proc = spawn(tmp_path, watcher, "echo", "Echo", idle_s=10.0, health_period_s=10.0)
    watcher.wait_alive("echo")
    t0 = time.time()
    rc, out = finish(proc)
    assert rc == 0, out
    # the agent's finish() (logged with the wall clock) came promptly after the signal; it
    # used to come at the end of the 10 s wait
    (t_finish,) = [t for a, e, t, _ in read_events(tmp_path) if a == "echo" and e == "finish"]
    assert t_finish - t0 < 5.0


def test_a_runner_stops_when_its_recorded_parent_is_gone():
    # the supervisor's pid is taken when the process starts; a supervisor killed between the
    # token and the first loop used to go unnoticed (the parent read there was already init)
    from types import SimpleNamespace

    from cans.agents.runtime.bus import InProcessBus
    from cans.agents.runtime.process import AgentRunner
    from cans.config import CansConfig
    from cans.config.launch import AgentSpec

    steps = []
    agent = SimpleNamespace(
        name="orphan",
        context=SimpleNamespace(timing=None, store=None),
        setup=lambda: None,
        warm_up=lambda: None,
        finish=lambda: steps.append("finish"),
        close=lambda: None,
        safe_step=lambda now: steps.append("step") or False,
        stats=lambda: {"counters": {}},
    )
    bus = InProcessBus(CansConfig().bus)
    stop = threading.Event()
    runner = AgentRunner(agent, AgentSpec(), bus, stop, parent_pid=os.getppid() + 1)
    done = threading.Thread(target=runner.run, daemon=True)
    done.start()
    done.join(10)
    bus.close()
    assert not done.is_alive() and runner.state == "stopped"
    assert steps == ["finish"]


def test_set_niceness_ranks_the_process_and_its_session_autogroup():
    # every agent runs in a session of its own; with autogroup scheduling only the session's
    # niceness ranks it against the other agents, so both are set
    code = (
        "import os, pathlib; from cans.agents.runtime.process import set_niceness; set_niceness(7); "
        "p = pathlib.Path('/proc/self/autogroup'); "
        "print(os.getpriority(os.PRIO_PROCESS, 0), p.read_text().split()[-1] if p.exists() else 7)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=env(),
        cwd=ROOT,
        start_new_session=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    base = os.getpriority(os.PRIO_PROCESS, 0)  # os.nice adds to what the process inherited
    assert out.stdout.split() == [str(min(19, base + 7)), "7"]


def _thread_nices(pid: int) -> set[int]:
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except FileNotFoundError:  # a thread that just ended
            continue
        out.add(int(stat.rsplit(")", 1)[1].split()[16]))  # field 19: nice
    return out


def test_an_agent_is_niced_once_up_every_thread_and_its_autogroup(tmp_path, watcher):
    cfg = {"launch": {"agents": {"ticker": {"agent_class": "realtime_dummies:Ticker"}}}}
    cfg["launch"]["agents"]["ticker"].update(nice=7, trigger="rate", rate_hz=20.0)
    path = write_config(tmp_path / "t.toml", cfg)
    cmd = [sys.executable, "-m", "cans.agents.runtime.process", "--agent", "ticker", "--run-dir"]
    cmd += [str(tmp_path), "--config-file", str(path), "--connect", watcher.endpoint]
    base = os.getpriority(os.PRIO_PROCESS, 0)
    proc = subprocess.Popen(
        cmd + ["--run-id", "n" + os.urandom(3).hex()],
        env=env(),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own autogroup, as under the supervisor
    )
    try:
        watcher.wait_alive("ticker")
        watcher.wait(lambda: "ticker" in watcher.health, what="a health report")
        assert _thread_nices(proc.pid) == {max(base, 7)}  # the Zenoh threads included
        group = Path(f"/proc/{proc.pid}/autogroup")
        if group.exists():
            assert group.read_text().split()[-1] == "7"
    finally:
        finish(proc)


def test_niceness_is_validated_and_only_the_query_agent_yields_by_default():
    from cans.config import CansConfig, ConfigError, load_config

    # the pipeline at full priority; range queries from outside get what it leaves
    # (measured under a query flood, docs/realtime.md); the optional viewer and loop closer
    # (off the frame path) yield too
    nices = {n: a.nice for n, a in CansConfig().launch.agents.items()}
    assert nices.pop("query") == 19 and nices.pop("viz") == 10 and nices.pop("loop") == 10
    assert set(nices.values()) == {0}
    assert load_config(None, ["launch.agents.query.nice=10"]).launch.agents["query"].nice == 10
    with pytest.raises(ConfigError, match="nice"):
        load_config(None, ["launch.agents.query.nice=20"])


def test_the_exit_watchdog_ends_a_finished_agent_that_hangs():
    code = (
        "import logging, time; logging.basicConfig(); "
        "from cans.agents.runtime.process import _exit_watchdog; "
        "_exit_watchdog('x', 0.2, 3); time.sleep(30)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env(), timeout=20
    )
    assert out.returncode == 3
    assert "still not exited 0.2 s after it finished" in out.stderr


def test_the_signal_relay_sets_the_event_off_the_handler_so_a_wait_cannot_deadlock_it():
    # Event.wait holds the event's lock until its wait proper begins; a signal handler that
    # called set() right then waited for that lock on the same thread, forever (seen in CI:
    # an agent and a supervisor that did not stop on SIGTERM). Simulated here by holding it.
    import time

    from cans.agents.runtime.process import SignalRelay

    stop = threading.Event()
    seen = []
    relay = SignalRelay()
    handler = relay.handler(lambda signum: (seen.append(signum), stop.set()))
    bad = relay.handler(lambda signum: 1 / 0)  # a failing callback does not end the relay
    with pytest.raises(TypeError, match="callable"):
        relay.handler("stop")
    with stop._cond:  # the state of a thread inside stop.wait(), before it sleeps
        t0 = time.monotonic()
        bad(signal.SIGINT, None)
        handler(signal.SIGTERM, None)
        assert time.monotonic() - t0 < 0.5  # the handler returned at once
        assert not stop.is_set()
    assert stop.wait(5) and seen == [signal.SIGTERM]
    relay.close()
    assert not relay._thread.is_alive()
    handler(signal.SIGTERM, None)  # after close: dropped, no error
