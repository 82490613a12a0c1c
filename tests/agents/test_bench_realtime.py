"""Smoke test of ``cans bench realtime`` (figures are never asserted, only accounting)."""

from __future__ import annotations

import json

import pytest

from cans.agents.cli import main as cli_main
from cans.agents.faults import AGENTS


def test_bad_options_are_refused(capsys) -> None:
    for bad in (["--pairs", "0"], ["--frames", "0"], ["--flood-qps", "0"], ["--probe-qps", "-1"]):
        assert cli_main(["bench", "realtime", *bad]) == 2, bad
        assert "expected" in capsys.readouterr().err


@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_one_pair_accounts_for_the_load_and_the_probe(tmp_path, capsys) -> None:
    # one short pair: every run completes, the load reaches the query agent (answered and
    # refused), the probe times its queries; the rates are reported, never judged here
    rc = cli_main(
        ["bench", "realtime", "--json", "--source", "synthetic", "--frames", "30"]
        + ["--flood-qps", "400", "--probe-qps", "20", "--out", str(tmp_path)]
        + ["--set", "launch.agents.query.max_queries_per_s=100"]
        + [x for a in AGENTS for x in ("--set", f"launch.agents.{a}.standby=false")]  # lighter
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    (base,), (flood,) = res["runs"]["baseline"], res["runs"]["flood"]
    for r in (base, flood):
        assert r["rc"] == 0 and r["restarts"] == {} and r["fps_while_running"] > 0
        p = r["probe"]
        assert p["answered"] + p["refused"] + p["failed"] > 0
    assert "flood" not in base and flood["flood"]["sent"] > 0
    q = flood["query_counters"]
    assert q["queries"] > 0 and q["query_overloaded"] > 0  # 400 q/s against a limit of 100
    assert res["ratios"]["flood_fps_over_baseline"] > 0
    assert len(res["ratios"]["per_pair"]) == 1
