"""Smoke test of ``cans bench bus --only query`` (figures are never asserted, only accounting)."""

from __future__ import annotations

import argparse
import json

import pytest

from cans.agents.bench import bus as bench_bus


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_query_part_accounts_for_every_probe(capsys) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--json", action="store_true")
    bench_bus.add_arguments(parser)
    args = parser.parse_args(
        ["--json", "--only", "query", "--queries", "8", "--store-size", "50"]
        + ["--load-qps", "100", "--load-s", "0.4", "--probe-qps", "100", "--agent-max-qps", "4"]
    )
    assert bench_bus.main(args) == 0
    res = json.loads(capsys.readouterr().out)
    assert "frame_hop_ms" not in res and "features" not in res  # --only query
    q = res["query_us"]
    assert set(q) == {"zenoh_raw", "zenoh_raw_direct", "zenoh", "zenoh_query_agent", "tcp_msgpack"}
    for name, v in q.items():
        idle = v["probes"]["idle"]
        assert idle["answered"] + idle["refused"] + idle["failed"] == 8, name
        assert v["load"]["sent"] > 0 and v["load"]["loader_cpu"] >= 0
    # a rate limit of 4 q/s (burst 10) refuses part of the 20 warm-up and 8 idle probes at once
    assert q["zenoh_query_agent"]["probes"]["idle"]["refused"] > 0
    assert q["zenoh"]["probes"]["idle"]["refused"] == 0
    assert res["query_reply_bytes"] > 0 and res["query_reply_features"] > 0
    assert "query_idle_p50_agent_over_raw_direct" in res["ratios"]


def _state(stamp: float):
    import numpy as np

    from cans.agents.runtime.messages import SlamStateMsg

    return SlamStateMsg(
        stamp_s=stamp,
        position_m=np.zeros(3),
        velocity_mps=np.zeros(3),
        quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
        angular_rate_rps=np.zeros(3),
        covariance=np.eye(12),
    )


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_the_e2e_watcher_pairs_each_frame_with_its_state_and_its_features() -> None:
    """What ``cans bench bus --only e2e`` (and the fault runs) time: a frame's arrival at the
    watcher against its state's and its features' (same stamp), garbage ignored."""
    import time

    from cans.agents.bench.bus import _frame_msg, _free_port
    from cans.agents.bench.faults import _Watch
    from cans.agents.runtime.bus import ZenohBus
    from cans.agents.runtime.messages import FeaturesMsg
    from cans.config.bus import BusConfig

    ep = f"tcp/127.0.0.1:{_free_port()}"
    watch = _Watch(ep, "r0")
    try:
        assert watch.latency_ms() is None  # nothing paired yet
        with ZenohBus(BusConfig(mode="client", listen=[], connect=[ep])) as bus:
            assert bus.wait_for_subscriber("slam/state", 10)
            frame = _frame_msg()
            for k, stamp in enumerate((1.0, 2.0, 3.0)):
                bus.publish("sensor/rgbd", frame.model_copy(update={"stamp_s": stamp}))
                time.sleep(0.02)
                bus.publish("imaging/features", FeaturesMsg.from_features(stamp, k, []))
                bus.publish("slam/state", _state(stamp))
                bus.publish("slam/state", _state(stamp))  # only a stamp's first state counts
            bus.publish_bytes("slam/state", b"\xc1garbage")
            bus.publish("slam/state", _state(9.0))  # no frame of that stamp: not paired
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and len(watch.state_seen) < 4:
                time.sleep(0.01)
        for to in ("state", "features"):
            lat = watch.latency_ms(to=to)
            assert lat is not None and lat["n"] == 3, (to, lat)
            # each came about 20 ms after its frame (the sleep; less if the 2 MB frame was slow)
            assert 0.0 < lat["p50"] <= lat["p90"] <= lat["max"] < 1000.0, (to, lat)
        assert set(watch.frame_seen) == {1.0, 2.0, 3.0}
    finally:
        watch.close()
