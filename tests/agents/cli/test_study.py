"""``cans study segmentation``: smoke test on two tiny frames; unlabelled sources exit 2."""

from __future__ import annotations

import csv

import pytest

from cans.agents.cli import main
from cans.agents.cli.study import CSV_COLUMNS


def test_study_two_tiny_frames(tmp_path, capsys):
    out = tmp_path / "s"
    rc = main([
        "study", "segmentation", "synthetic:0", "--frames", "2", "--downscale", "4",
        "--out", str(out),
        "--set", "imaging.predicates.min_pixels=14", "--set", "imaging.predicates.max_pixels=500",
        "--set", "imaging.segmentation.kmeans_attempts=1",
    ])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    for m in ("graph", "kmeans", "watershed", "olt"):
        assert m in text
    with open(out / "study.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert [(r["method"], r["gis"]) for r in rows] == [
        (m, g) for m in ("graph", "kmeans", "watershed", "olt") for g in ("NO GIS", "GIS")
    ]
    assert all(int(r["frames"]) == 2 and float(r["segment_ms_mean"]) > 0 for r in rows)
    png = (out / "study.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_source_without_labels_exit_2(tmp_path, capsys, shared_data):
    tum = shared_data / "tum_fr1_rpy"
    if not tum.is_dir():
        pytest.skip("tum_fr1_rpy is absent")
    rc = main(["study", "segmentation", f"tum:{tum}", "--frames", "1", "--out", str(tmp_path)])
    assert rc == 2
    assert "ground-truth labels" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, msg",
    [(["--methods", "graph,foo"], "methods"), (["--frames", "0"], "--frames"),
     (["--downscale", "0"], "--downscale")],
)  # fmt: skip
def test_bad_arguments_exit_2(tmp_path, capsys, args, msg):
    rc = main(["study", "segmentation", "synthetic:0", "--out", str(tmp_path), *args])
    assert rc == 2
    assert msg in capsys.readouterr().err
