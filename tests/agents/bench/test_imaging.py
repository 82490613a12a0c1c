"""``cans bench imaging`` smoke test (one synthetic frame, no peers but skimage; no timing checks)."""

from __future__ import annotations

import json

from cans.agents.cli import main


def test_bench_json_one_frame(capsys):
    rc = main(["bench", "imaging", "--json", "--frames", "1", "--tum", "none", "--no-contrib"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["opencv_contrib"].startswith("skipped")
    assert len(rep["loadavg_start"]) == 3
    (seq,) = rep["sequences"]
    assert seq["sequence"].startswith("synthetic:0") and seq["size"] == [640, 480]
    assert set(seq["pipeline_ms"]) == {"channels", "segment", "extract", "areas", "total"}
    assert seq["skimage_ms"] > 0 and seq["opencv_ms"] is None
    ev = seq["evaluation"]
    assert ev["views"] > 0 and 0 <= ev["whole_pct"] <= 100
    assert any("TUM sequence skipped: --tum none" in n for n in rep["notes"])
    assert seq["cpu_ms"]["pipeline_total"] > 0 and seq["cpu_ratio_total_skimage"] > 0
