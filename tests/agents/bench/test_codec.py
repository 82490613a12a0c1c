"""Smoke test of the codec benchmark (no timing assertions)."""

from __future__ import annotations

import argparse
import json

from cans.agents.bench import codec as bench_codec


def test_bench_codec_runs_and_prints_json(capsys) -> None:
    parser = argparse.ArgumentParser()
    bench_codec.add_arguments(parser)
    args = parser.parse_args(["--json", "--repeat", "1"])
    assert bench_codec.main(args) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res) == {
        "rgbd_640x480",
        "features_100",
        "range_reply_1000",
        "slam_state",
        "range_query",
    }
    assert res["rgbd_640x480"]["bytes"] > 640 * 480 * 7  # rgb (3 B) + depth (4 B) per pixel
    assert all(r["encode_us"] > 0 and r["decode_us"] > 0 for r in res.values())
