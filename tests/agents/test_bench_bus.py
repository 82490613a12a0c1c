"""Smoke test of ``cans bench bus --only query`` (figures are never asserted, only accounting)."""

from __future__ import annotations

import argparse
import json

import pytest

from cans.agents import bench_bus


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
    assert set(q) == {"zenoh_raw", "zenoh", "zenoh_query_agent", "tcp_msgpack"}
    for name, v in q.items():
        idle = v["probes"]["idle"]
        assert idle["answered"] + idle["refused"] + idle["failed"] == 8, name
        assert v["load"]["sent"] > 0 and v["load"]["loader_cpu"] >= 0
    # a rate limit of 4 q/s (burst 10) refuses part of the 20 warm-up and 8 idle probes at once
    assert q["zenoh_query_agent"]["probes"]["idle"]["refused"] > 0
    assert q["zenoh"]["probes"]["idle"]["refused"] == 0
    assert res["query_reply_bytes"] > 0
