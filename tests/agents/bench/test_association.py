"""A smoke run of ``cans bench association`` (a few frames)."""

from __future__ import annotations

import argparse
import json


def test_bench_association_smoke(capsys):
    from cans.agents.bench import association as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    parser.add_argument("--json", action="store_true")
    parser.set_defaults(config=None, overrides=[])
    args = parser.parse_args(
        ["--seeds", "0", "--frames", "4", "--step", "2", "--pose-errors", "0", "--json"]
    )
    assert bench.main(args) == 0
    out = json.loads(capsys.readouterr().out)
    (run,) = out["runs"]
    assert set(run["results"]) == {"no_gis", "gis_config", "gis_sigma"}
    assert run["results"]["no_gis"] == run["results"]["gis_config"]  # sigma 130: no influence
