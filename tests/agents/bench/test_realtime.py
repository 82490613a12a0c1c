"""``cans bench realtime``: its options and its arithmetic (figures are never asserted).

Its whole runs are not part of the suite: two realtime runs with seven agents each load both
cores for half a minute, which made the timing tests running beside them fail one time in
three. Its parts are tested here and elsewhere: the ratios and the probe below, the load in
``test_supervisor.py`` (the flood test); ``fault_run`` (the faults harness) is run by hand,
with its figures in docs/realtime.md.
"""

from __future__ import annotations

import json
import math

import pytest
from realtime_harness import free_port

from cans.agents.bench.bus import _Peer, _store
from cans.agents.bench.realtime import flood_ratios
from cans.agents.cli import main as cli_main


def test_bad_options_are_refused(capsys) -> None:
    for bad in (["--pairs", "0"], ["--frames", "0"], ["--flood-qps", "0"], ["--probe-qps", "-1"]):
        assert cli_main(["bench", "realtime", *bad]) == 2, bad
        assert "expected" in capsys.readouterr().err


def test_flood_ratios_against_a_hand_computation() -> None:
    rows = lambda *v: [{"fps_while_running": x} for x in v]  # noqa: E731
    r = flood_ratios({"baseline": rows(16.0, 18.0, 17.0), "flood": rows(12.0, 15.0, None)})
    assert r["flood_fps_over_baseline"] == pytest.approx(12.0 / 17.0)  # medians 12 and 17
    assert r["per_pair"] == pytest.approx([0.75, 15.0 / 18.0, 0.0])
    zero = flood_ratios({"baseline": rows(0.0), "flood": rows(3.0)})
    assert math.isnan(zero["flood_fps_over_baseline"]) and math.isnan(zero["per_pair"][0])
    with pytest.raises(ValueError, match="pairs"):
        flood_ratios({"baseline": rows(1.0), "flood": []})


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_the_probe_times_answered_queries_and_counts_refusals() -> None:
    from cans.agents.nodes.query import QueryAgent
    from cans.agents.runtime.agent import RunContext
    from cans.agents.runtime.bus import ZenohBus
    from cans.config import CansConfig
    from cans.config.bus import BusConfig
    from cans.config.launch import AgentSpec

    ep = f"tcp/127.0.0.1:{free_port()}"
    store = _store(200, seed=3)
    spec = AgentSpec(queryables=["kvdb/query"], max_queries_per_s=20.0)  # burst 10
    with ZenohBus(BusConfig(mode="router", listen=[ep], connect=[])) as bus:
        agent = QueryAgent(bus, RunContext(config=CansConfig(), store=store, agent_spec=spec))
        agent.setup()
        probe = _Peer("zenoh-probe", ep, 200.0, 0.5)
        try:
            probe.go()
            got = json.loads(probe.result())  # ends by itself after 0.5 s
        finally:
            probe.close()
        agent.close()
    sent = got["answered"] + got["refused"] + got["failed"]
    assert (
        got["failed"] == 0
        and sent == agent.counters["queries"] + agent.counters["query_overloaded"]
    )
    assert got["answered"] == agent.counters["queries"] > 0 and got["refused"] > 0
    assert got["p50_us"] > 0 and got["p99_us"] >= got["p50_us"]
