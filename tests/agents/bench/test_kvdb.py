"""`cans bench kvdb` runs end to end on tiny sizes (no timing assertions)."""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_kvdb_json_smoke(tmp_path):
    plot = tmp_path / "bench.png"
    out = subprocess.run(
        [sys.executable, "-m", "cans.agents.cli", "bench", "kvdb", "--json", "--sizes", "60", "200",
         "--queries", "20", "--subset", "5", "--repeat", "1", "--plot", str(plot),
         "--single-calls", "20", "--single-sizes", "50", "3000",
         "--sustain-rows", "3000", "--sustain-window", "1000"],
        capture_output=True, text=True, timeout=240, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep["sizes"] == [60, 200] and plot.stat().st_size > 1000
    for n in ("60", "200"):
        side = rep["side_by_side"][n]
        assert side["kvdb"]["mismatches"] == 0
        assert {"scipy cKDTree", "rtree (libspatialindex)", "SQLite R*Tree"} <= set(side)
        assert all(v.get("mismatches", 0) == 0 for v in side.values())
        assert rep["insert"][n]["exact_after_inserts"] is True
    assert set(rep["fits"]) >= {"sort", "build", "search", "define_search_range"}
    sus = rep["sustained"]
    assert [w["rows_inserted"] for w in sus["windows"]] == [1000, 2000, 3000]
    assert sus["summary"]["exact_at_end"] is True and sus["summary"]["differ_from_ckdtree"] == 0
    assert all(w["rows_per_s"] > 0 and w["ckdtree_rebuild_ms"] > 0 for w in sus["windows"])
    single = rep["single_call"]
    assert set(single) == {"50", "3000"}
    for rows in single.values():
        assert len(rows) == 7 and all(r["mismatches"] == 0 for r in rows.values())
        assert rows["StoreView.search (shared memory)"]["median_us"] > 0


def test_bench_rejects_bad_sizes():
    out = subprocess.run(
        [sys.executable, "-m", "cans.agents.cli", "bench", "kvdb", "--sizes", "3"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert out.returncode == 2 and "--sizes" in out.stderr
