"""A smoke run of the mission benchmark (``cans bench mission``): both runs, every figure."""

from __future__ import annotations

import json

from cans.agents.cli.main import main as cli_main


def test_bench_smoke(tmp_path, capsys) -> None:
    rc = cli_main(
        ["bench", "mission", "--seeds", "1", "--duration-s", "1", "--return-s", "0.5",
         "--sample-s", "0.5", "--rate-hz", "10", "--out", str(tmp_path), "--json", "--plots"]
    )  # fmt: skip
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    kinds = [r["kind"] for r in out["runs"]]
    assert kinds == ["mission", "sweep"]
    m, w = out["runs"]
    assert m["frames"] == w["frames"] == 10
    for r in (m, w):
        assert r["collisions"] == 0 and r["samples"][-1]["t_s"] == 0.9
        assert 0 <= r["objects_mapped"] <= r["objects_seen"] <= r["objects"]
    assert m["mission_state"] in ("running", "done", "finished")
    assert "return_error_m" in m and "plan_ms_median" in m
    assert set(out["summary"]) >= {"mission", "sweep", "coverage_per_m_ratio_mission_over_sweep"}
    assert (tmp_path / "bench_mission.json").is_file()
    for kind in kinds:
        assert (tmp_path / "seed1" / kind / "mission_topview.png").is_file()
