"""A smoke run of the planning benchmark (``cans bench planning``)."""

from __future__ import annotations

import argparse
import json


def test_bench_smoke(tmp_path, capsys):
    from cans.agents.bench import planning as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    parser.add_argument("--json", action="store_true")
    png = tmp_path / "b.png"
    args = parser.parse_args(
        ["--sizes", "5", "--fields", "2", "--rrt-time", "0", "--plot", str(png), "--json"]
    )
    assert bench.main(args) == 0
    out = json.loads(capsys.readouterr().out)
    s = out["sizes"]["5"]
    assert s["fields"] == 2 and s["astro"]["success_rate"] == 1.0
    assert s["astro"]["max_bc_error_m"] < 1e-9
    assert png.stat().st_size > 1000
