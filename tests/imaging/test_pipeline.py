"""ImagingPipeline end to end on small synthetic frames, and on bad input."""

from __future__ import annotations

import numpy as np
import pytest

from cans.config import ImagingConfig, InputError
from cans.config.imaging import PredicateConfig, SegmentationConfig
from cans.imaging.evaluation import evaluate_result
from cans.imaging.frames import Intrinsics, RGBDFrame
from cans.imaging.pipeline import ImagingPipeline
from cans.imaging.sources.synthetic import SyntheticSource

# At 320 x 240 a segment has a quarter of the pixels it has at 640 x 480.
SMALL = ImagingConfig(
    predicates=PredicateConfig(min_pixels=57, max_pixels=2000),
    segmentation=SegmentationConfig(min_size=12),
)


@pytest.fixture(scope="module")
def small_run():
    src = SyntheticSource(0, frames=2, width=320, height=240)
    frame = src.frame(0)
    return src, frame, ImagingPipeline(SMALL).process(frame)


def _check_clean(res, shape):
    assert res.labels.shape == shape and res.labels.dtype == np.int32
    assert set(res.timings_ms) == {"channels", "segment", "extract", "areas", "total"}
    assert all(np.isfinite(v) and v >= 0 for v in res.timings_ms.values())
    for f in res.features:
        assert np.isfinite(f.centroid_m).all() and np.isfinite(f.axes_m).all()
        assert np.isfinite(f.quat_xyzw).all()
        assert all(np.isfinite(v) for v in f.means.values())
        assert all(np.isfinite(v) for v in f.spreads.values())
        assert all(np.isfinite(v) for v in f.sigmas.values())
        assert (np.diff(f.axes_m) <= 1e-12).all()  # a >= b >= c


def test_features_in_camera_frame_near_true_objects(small_run):
    src, frame, res = small_run
    _check_clean(res, (240, 320))
    ells = [f for f in res.features if f.kind == "ellipsoid"]
    assert len(ells) >= 3
    # Ground truth: object centres mapped into the camera optical frame.
    T = frame.T_world_camera_gt
    R, t = T[:3, :3], T[:3, 3]
    objs = src.scene.objects
    centres_cam = np.array([R.T @ (o.centre_m - t) for o in objs])
    radii = np.array([o.bounding_radius_m for o in objs])
    ev = evaluate_result(frame, res.labels, res.features, objects=objs, config=SMALL)
    whole = [v for v in ev.qualifying if v.outcome == "whole"]
    assert len(whole) >= 0.5 * len(ev.qualifying) > 0
    by_label = {f.label: f for f in ells}
    for v in whole:
        f = by_label[v.feature_label]
        c = centres_cam[v.object_id]
        # the centroid of the visible surface is within the object's bounding sphere
        assert np.linalg.norm(f.centroid_m - c) <= radii[v.object_id] + 0.01
        # and the feature is on the camera side of the object centre (z forward)
        assert f.centroid_m[2] < c[2] + 0.01
        assert f.axes_m[0] <= 2.5 * radii[v.object_id]
    assert all(f.centroid_m[2] > 0 for f in res.features)


def test_deterministic(small_run):
    src, frame, res = small_run
    again = ImagingPipeline(SMALL).process(frame)
    np.testing.assert_array_equal(again.labels, res.labels)
    assert [(f.kind, f.label) for f in again.features] == [(f.kind, f.label) for f in res.features]
    for a, b in zip(again.features, res.features, strict=True):
        np.testing.assert_array_equal(a.centroid_m, b.centroid_m)


INTR = Intrinsics(fx=80.0, fy=80.0, cx=39.5, cy=29.5, width=80, height=60)


def _frame(depth, rgb=None, **kw):
    if rgb is None:
        rgb = np.full((60, 80, 3), 128, np.uint8)
    return RGBDFrame(index=0, stamp_s=0.0, rgb=rgb, depth_m=depth, intrinsics=INTR, **kw)


def test_all_invalid_depth_gives_empty_result():
    res = ImagingPipeline().process(_frame(np.zeros((60, 80), np.float32)))
    _check_clean(res, (60, 80))
    assert res.features == [] and (res.labels == -1).all()


def test_constant_colour_flat_wall_no_nan_no_ellipsoid():
    res = ImagingPipeline().process(_frame(np.full((60, 80), 1.0, np.float32)))
    _check_clean(res, (60, 80))
    # one wall-sized segment: no label of interest (P2 at this size admits it, P6-P9 decide)
    assert all(f.kind == "prism" or f.axes_m[2] > 0 for f in res.features)
    assert (res.labels >= 0).all()


def test_nan_and_inf_depth_are_invalid_pixels():
    rng = np.random.default_rng(0)
    depth = np.full((60, 80), 1.2, np.float32)
    depth[rng.random((60, 80)) < 0.3] = np.nan
    depth[rng.random((60, 80)) < 0.1] = np.inf
    depth[rng.random((60, 80)) < 0.1] = -1.0
    rgb = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    res = ImagingPipeline().process(_frame(depth, rgb))
    _check_clean(res, (60, 80))
    f = _frame(depth, rgb)
    assert (res.labels[f.depth_m == 0] == -1).all()


def test_scattered_valid_points_fewer_than_four_per_region():
    depth = np.zeros((60, 80), np.float32)
    depth[::7, ::9] = 1.0  # isolated single valid pixels
    res = ImagingPipeline(SMALL).process(_frame(depth))
    _check_clean(res, (60, 80))
    assert [f for f in res.features if f.kind == "ellipsoid"] == []


def test_nothing_qualifies_gives_no_ellipsoid(small_run):
    _, frame, _ = small_run
    cfg = ImagingConfig(
        predicates=PredicateConfig(max_distance_m=0.3, min_distance_m=0.2),
        segmentation=SegmentationConfig(min_size=12),
    )
    res = ImagingPipeline(cfg, patches=False).process(frame)
    assert [f for f in res.features if f.kind != "area"] == []
    res = ImagingPipeline(cfg).process(frame)
    objects = [f for f in res.features if f.kind != "area"]
    assert objects and all(f.kind == "prism" for f in objects)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: _frame(np.zeros((60, 80), np.uint16)), "floating-point depth"),
        (lambda: _frame(np.zeros((60, 81), np.float32)), "depth_m"),
        (lambda: _frame(np.zeros((60, 80), np.float32), np.zeros((60, 80, 3), np.float32)),
         "uint8"),
        (lambda: _frame(np.zeros((60, 80), np.float32), np.zeros((60, 80), np.uint8)), "rgb"),
        (lambda: _frame(np.zeros((60, 80), np.float32), labels_gt=np.zeros((6, 8), np.int32)),
         "labels_gt"),
    ],
)  # fmt: skip
def test_malformed_frames_raise_input_error(make, match):
    with pytest.raises(InputError, match=match):
        make()


def test_process_rejects_non_frames_and_bad_config():
    p = ImagingPipeline()
    with pytest.raises(InputError, match="RGBDFrame"):
        p.process({"rgb": None})  # type: ignore[arg-type]
    with pytest.raises(InputError, match="config"):
        ImagingPipeline(config="graph")  # type: ignore[arg-type]


def test_chromaticity_merge_joins_box_faces(small_run):
    src, frame, _ = small_run
    # the defaults (merging on, invalid pixels counted within 1 px) against merging off with
    # invalid pixels counted within 4 px (docs/imaging.md); on the 8-connected grid, where the
    # faces of this frame's boxes come out as separate segments without the merge
    seg8 = SMALL.segmentation.model_copy(update={"connectivity": 8})
    merged_cfg = SMALL.model_copy(update={"segmentation": seg8})
    off_cfg = merged_cfg.model_copy(
        update={
            "merge": merged_cfg.merge.model_copy(update={"enabled": False}),
            "extraction": SMALL.extraction.model_copy(update={"invalid_radius_px": 4}),
        }
    )
    res = ImagingPipeline(off_cfg).process(frame)
    merged = ImagingPipeline(merged_cfg).process(frame)
    _check_clean(merged, (240, 320))
    assert merged.labels.max() < res.labels.max()  # fewer segments
    objs = src.scene.objects
    a = evaluate_result(frame, res.labels, res.features, objects=objs, config=off_cfg)
    b = evaluate_result(frame, merged.labels, merged.features, objects=objs, config=merged_cfg)
    boxes = {o.id for o in objs if o.kind == "box"}
    box_views = [v for v in b.qualifying if v.object_id in boxes]
    assert len(box_views) >= 2 and all(v.outcome == "whole" for v in box_views)
    assert any(v.outcome == "partial" and v.object_id in boxes for v in a.qualifying)
    assert b.counts()["whole"] > a.counts()["whole"]
