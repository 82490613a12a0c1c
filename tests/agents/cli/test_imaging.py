"""``cans imaging``: files written, byte-identical features.jsonl, refusal of a non-empty DIR."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cans.agents.cli import main
from cans.imaging.io import read_label_png


def _run(tmp_path, name, src, *extra):
    out = tmp_path / name
    rc = main(["imaging", src, "--out", str(out), *extra])
    return rc, out


def _check_outputs(out, n_frames, stages=("channels", "segment", "extract", "areas", "total")):
    lines = (out / "features.jsonl").read_text().splitlines()
    assert len(lines) == n_frames
    recs = [json.loads(x) for x in lines]
    for r in recs:
        assert set(r) == {"stamp", "features"}
        for f in r["features"]:
            assert set(f) == {"kind", "centroid", "axes", "quat_xyzw", "metrics", "n_pixels"}
            assert f["kind"] in ("ellipsoid", "prism", "area")
            assert len(f["centroid"]) == 3 and len(f["axes"]) == 3 and len(f["quat_xyzw"]) == 4
            assert f["centroid"][2] > 0  # in front of the camera (optical frame, z forward)
    with open(out / "timing.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["stage"] for r in rows] == list(stages) * n_frames
    assert all(float(r["ms"]) >= 0 for r in rows)
    return recs, rows


def test_synthetic_three_frames_deterministic(tmp_path, capsys):
    rc, a = _run(tmp_path, "a", "synthetic:0", "--frames", "3", "--labels")
    assert rc == 0
    recs, rows = _check_outputs(a, 3)
    assert [r["stamp"] for r in recs] == pytest.approx([0.0, 1 / 30, 2 / 30])
    assert sum(f["kind"] == "ellipsoid" for r in recs for f in r["features"]) > 0
    assert [r["frame"] for r in rows[::5]] == ["0", "1", "2"]
    for k in range(3):
        lab = read_label_png(a / "labels" / f"{k:06d}.png")
        assert lab.shape == (480, 640) and lab.min() >= -1 and lab.max() > 10
    assert "3 frames" in capsys.readouterr().out
    rc, b = _run(tmp_path, "b", "synthetic:0", "--frames", "3")
    assert rc == 0
    assert (a / "features.jsonl").read_bytes() == (b / "features.jsonl").read_bytes()
    assert not (b / "labels").exists()


def test_tum_two_frames(tmp_path, shared_data):
    tum = shared_data / "tum_fr1_rpy"
    if not tum.is_dir():
        pytest.skip("tum_fr1_rpy is absent")
    rc, out = _run(tmp_path, "t", f"tum:{tum}", "--frames", "2", "--labels")
    assert rc == 0
    recs, _ = _check_outputs(out, 2)
    assert recs[0]["stamp"] == pytest.approx(1305031229.528748, abs=1e-3)
    lab = read_label_png(out / "labels" / "000000.png")
    assert lab.shape == (480, 640)
    # features carry the colour and GIS metric means, never NaN in the file
    text = (out / "features.jsonl").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert any(f["metrics"] for r in recs for f in r["features"])


def test_refuses_non_empty_dir_unless_forced(tmp_path, capsys):
    out = tmp_path / "x"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    rc = main(["imaging", "synthetic:1", "--out", str(out), "--frames", "1"])
    assert rc == 2
    assert "not empty" in capsys.readouterr().err
    assert not (out / "features.jsonl").exists()
    rc = main(["imaging", "synthetic:1", "--out", str(out), "--frames", "1", "--force"])
    assert rc == 0 and (out / "keep.txt").read_text() == "mine"
    _check_outputs(out, 1)


@pytest.mark.parametrize(
    "args, msg",
    [
        (["bogus:1"], "unknown source kind"),
        (["synthetic:0", "--frames", "0"], "--frames"),
        (["synthetic:0", "--set", "imaging.segmentation.method=nope"], "method"),
    ],
)
def test_errors_exit_2(tmp_path, capsys, args, msg):
    rc = main(["imaging", *args, "--out", str(tmp_path / "e")])
    assert rc == 2
    assert msg in capsys.readouterr().err


def test_config_override_reaches_pipeline(tmp_path):
    # P1 above any segment's size: no ellipsoid can qualify.
    rc, out = _run(
        tmp_path, "p", "synthetic:0", "--frames", "1",
        "--set", "imaging.predicates.min_pixels=7999",
    )  # fmt: skip
    assert rc == 0
    recs = [json.loads(x) for x in (out / "features.jsonl").read_text().splitlines()]
    kinds = [f["kind"] for f in recs[0]["features"]]
    assert "ellipsoid" not in kinds and np.all([k in ("prism", "area") for k in kinds])
