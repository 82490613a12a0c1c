"""A smoke run of the SLAM benchmark (``cans bench slam``): every column on tiny cases."""

from __future__ import annotations

import json

import pytest

from cans.agents.cli.main import main as cli_main


def test_bench_smoke(tmp_path, capsys, shared_data) -> None:
    rc = cli_main(
        ["bench", "slam", "--seeds", "0", "--laps", "2", "--lap-frames", "6", "--real",
         "tum_fr1_rpy", "--real-frames", "6", "--data", str(shared_data), "--out", str(tmp_path),
         "--json"]
    )  # fmt: skip
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    syn, rpy = out["cases"]
    assert syn["source"] == "synthetic:0" and rpy["case"] == "tum_fr1_rpy"
    o = syn["odometry"]
    assert o["frames"] == 12 and o["ok_fraction"] == 1.0
    # a short, well-tracked stretch: the motion is measured to a few per cent
    assert o["motion_ratio_t"] == pytest.approx(1.0, abs=0.05)
    assert o["motion_ratio_rot"] == pytest.approx(1.0, abs=0.05)
    assert o["ate_m"] < 0.01 and "ate_laps_after_m" in o
    y = syn["system"]
    assert y["frames"] == 12 and y["ate_m"] < 0.02
    assert {"loop_closures", "false_closures", "ellipsoids_per_mapped_object"} <= set(y)
    assert rpy["odometry"]["frames"] == 6 and "ellipsoids_per_mapped_object" not in rpy["system"]
    try:
        import open3d  # noqa: F401

        assert syn["open3d"]["frames"] == 6 and syn["odometry_fps_over_open3d"] > 0
    except ImportError:
        assert "open3d" not in syn and any("pip install" in n for n in out["notes"])
    assert set(out["summary"]) >= {"odometry_motion_ratio_t", "odometry_motion_unbiased"}
    assert (tmp_path / "bench_slam.json").is_file()


def test_bench_rejects_bad_arguments(capsys) -> None:
    assert cli_main(["bench", "slam", "--seeds", "x", "--real", ""]) == 2
    assert "--seeds" in capsys.readouterr().err
