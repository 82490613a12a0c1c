"""``cans subscribe``: live messages printed one per line, arrays summarised."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from realtime_harness import Watcher, free_port

from cans.agents.cli import main as cli_main
from cans.agents.cli.subscribe import summarise
from cans.agents.runtime.bus import Topic
from cans.agents.runtime.messages import GoalMsg, SlamStateMsg


def test_summarise_keeps_small_arrays_and_summarises_big_ones():
    assert summarise(np.array([1.0, 2.0])) == [1.0, 2.0]
    big = summarise(np.arange(100, dtype=np.float32).reshape(10, 10))
    assert big == {"dtype": "float32", "shape": [10, 10], "min": 0.0, "max": 99.0}
    assert summarise([1] * 40) == {"count": 40, "first": 1}
    assert summarise(float("nan")) is None
    msg = SlamStateMsg(
        stamp_s=1.0,
        position_m=np.zeros(3),
        velocity_mps=np.zeros(3),
        quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
        angular_rate_rps=np.zeros(3),
        covariance=np.eye(12),
    )
    out = {f: summarise(getattr(msg, f)) for f in type(msg).model_fields}
    assert out["covariance"]["shape"] == [12, 12] and out["quat_xyzw"] == [0.0, 0.0, 0.0, 1.0]
    json.dumps(out)


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_cans_subscribe_prints_live_messages(capsys):
    w = Watcher(f"tcp/127.0.0.1:{free_port()}")
    rc = []
    try:
        args = ["subscribe", "goal", "--connect", w.endpoint, "--count", "3", "--json"]
        args += ["--timeout", "30"]
        t = threading.Thread(target=lambda: rc.append(cli_main(args)))
        t.start()
        assert w.bus.wait_for_subscriber(Topic.GOAL, 20)
        for i in range(3):
            w.bus.publish(Topic.GOAL, GoalMsg(position_m=np.array([float(i), 0.0, 0.0])))
        t.join(30)
    finally:
        w.close()
    assert rc == [0]
    lines = [json.loads(ln) for ln in capsys.readouterr().out.splitlines()]
    assert [ln["position_m"][0] for ln in lines] == [0.0, 1.0, 2.0]
    assert all(ln["key"] == "cans/r0/planning/goal" and ln["kind"] == "goal" for ln in lines)


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_cans_subscribe_reports_a_short_count(capsys):
    w = Watcher(f"tcp/127.0.0.1:{free_port()}")
    try:
        rc = cli_main(
            ["subscribe", "state", "--connect", w.endpoint, "--count", "1", "--timeout", "0.3"]
        )
    finally:
        w.close()
    assert rc == 2
    assert "received 0 of 1 messages on cans/r0/slam/state" in capsys.readouterr().err
