"""A smoke run of ``cans bench areas`` (a few frames of one seed) and its bad input."""

from __future__ import annotations

import argparse
import json

import pytest

from cans.config.errors import InputError


def _args(argv):
    from cans.agents.bench import areas as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    parser.add_argument("--json", action="store_true")
    parser.set_defaults(config=None, overrides=[])
    return bench, parser.parse_args(argv)


def test_bench_areas_smoke(capsys):
    bench, args = _args(["--seeds", "0", "--frames", "6", "--coverage-stride", "3", "--json"])
    assert bench.main(args) == 0
    out = json.loads(capsys.readouterr().out)
    (run,) = out["seeds"]
    assert run["frames"] == 6 and run["areas"] > 0
    s = run["score"]
    assert set(s["surfaces"]) >= {"floor", "table_top", "wall_x+"}
    assert s["surfaces"]["floor"]["areas"] >= 1  # the floor is in view from the first frame
    assert 0 < run["areas_over_imaging"] < 1  # a stage of the pipeline's frame time


def test_bench_areas_bad_input():
    for argv, msg in ((["--seeds", "x"], "--seeds"), (["--frames", "1"], "--frames")):
        bench, args = _args(argv)
        with pytest.raises(InputError, match=msg):
            bench.main(args)
