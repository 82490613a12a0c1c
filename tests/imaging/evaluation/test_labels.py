"""cans.imaging.evaluation: whole/partial/none and repeatability on hand-made label maps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cans.config import InputError
from cans.config.imaging import PredicateConfig
from cans.imaging.channels import points_from_depth
from cans.imaging.evaluation import (
    FrameEvaluation,
    ObjectView,
    evaluate_frame,
    evaluate_result,
    summarize,
)
from cans.imaging.features import Feature
from cans.imaging.frames import Intrinsics, RGBDFrame
from cans.imaging.sources.synthetic import SceneObject, SyntheticSource

H, W = 60, 80
INTR = Intrinsics(fx=100.0, fy=100.0, cx=39.5, cy=29.5, width=W, height=H)
PRED = PredicateConfig(min_pixels=10, max_pixels=5000)


def _scene():
    """A wall at Z = 1 m with four labelled squares; returns depth, labels_gt, pipeline labels."""
    depth = np.ones((H, W), np.float32)
    gt = np.full((H, W), -1, np.int32)
    gt[5:25, 5:25] = 0  # 400 px: covered whole by segment 5
    gt[5:15, 40:50] = 1  # 100 px: segment 7 covers its left half
    gt[50:52, 70:71] = 2  # 2 px: fails P1
    gt[30:45, 40:55] = 3  # 225 px: no feature at all
    depth[7:10, 5:25] = 0.0  # 60 invalid pixels of object 0 (15 % of 400: passes P3)
    lab = np.full((H, W), -1, np.int32)
    lab[5:25, 5:25] = 5
    lab[5:15, 40:45] = 7
    lab[5:15, 45:50] = 8
    lab[40:60, 0:20] = 9  # background region
    return depth, gt, lab


def _feature(label: int, lab: np.ndarray, pts: np.ndarray, valid: np.ndarray) -> Feature:
    m = (lab == label) & valid
    c = pts[m].mean(axis=0)
    return Feature(
        "ellipsoid",
        c,
        np.array([0.1, 0.05, 0.01]),
        np.array([0.0, 0.0, 0.0, 1.0]),
        n_pixels=int((lab == label).sum()),
        label=label,
    )


def _inputs():
    depth, gt, lab = _scene()
    valid = depth > 0
    pts = points_from_depth(depth, INTR)
    feats = [_feature(x, lab, pts, valid) for x in (5, 7, 9)]
    return depth, gt, lab, valid, pts, feats


def test_outcomes_by_projection():
    _, gt, lab, valid, pts, feats = _inputs()
    ev = evaluate_frame(gt, valid, pts, lab, feats, predicates=PRED, intrinsics=INTR, index=3)
    by_id = {v.object_id: v for v in ev.views}
    assert sorted(by_id) == [0, 1, 2, 3]
    assert ev.index == 3
    assert by_id[0].qualifies and by_id[0].outcome == "whole"
    assert by_id[0].n_pixels == 400 and by_id[0].n_valid == 340
    assert by_id[0].coverage == pytest.approx(1.0)
    assert by_id[1].qualifies and by_id[1].outcome == "partial"
    assert by_id[1].coverage == pytest.approx(0.5) and by_id[1].feature_label == 7
    assert not by_id[2].qualifies  # 2 pixels: P1
    assert by_id[3].qualifies and by_id[3].outcome == "none" and by_id[3].n_inside == 0
    assert ev.counts() == {"whole": 1, "partial": 1, "none": 1}
    assert ev.n_ellipsoids == 3 and ev.n_unmatched == 1  # segment 9 is background


def test_outcomes_by_geometry_agree_with_projection():
    _, gt, lab, valid, pts, feats = _inputs()

    # Boxes around the squares on the wall (camera = world), 5 cm thick.
    def box(oid, r0, r1, c0, c1):
        x0, x1 = (c0 - 0.5 - INTR.cx) / 100, (c1 - 0.5 - INTR.cx) / 100
        y0, y1 = (r0 - 0.5 - INTR.cy) / 100, (r1 - 0.5 - INTR.cy) / 100
        return SceneObject(
            oid,
            "box",
            np.array([(x0 + x1) / 2, (y0 + y1) / 2, 1.0]),
            np.array([(x1 - x0) / 2, (y1 - y0) / 2, 0.05]),
            np.array([0.0, 0.0, 0.0, 1.0]),
        )

    objs = [box(0, 5, 25, 5, 25), box(1, 5, 15, 40, 50), box(3, 30, 45, 40, 55)]
    a = evaluate_frame(gt, valid, pts, lab, feats, predicates=PRED, intrinsics=INTR)
    b = evaluate_frame(
        gt, valid, pts, lab, feats, predicates=PRED, objects=objs, T_world_camera=np.eye(4),
        margin_m=0.0,
    )  # fmt: skip
    assert [(v.object_id, v.outcome) for v in a.views] == [
        (v.object_id, v.outcome) for v in b.views
    ]
    # Moving the camera 1 m along x moves every centroid out of its object.
    T = np.eye(4)
    T[0, 3] = 1.0
    c = evaluate_frame(gt, valid, pts, lab, feats, predicates=PRED, objects=objs, T_world_camera=T)
    assert c.counts() == {"whole": 0, "partial": 0, "none": 3}


def test_coverage_threshold_is_inclusive_and_configurable():
    _, gt, lab, valid, pts, feats = _inputs()
    ev = evaluate_frame(
        gt, valid, pts, lab, feats, predicates=PRED, intrinsics=INTR, min_coverage=0.5
    )
    assert {v.object_id: v.outcome for v in ev.qualifying}[1] == "whole"


def test_invalid_fraction_disqualifies_true_segment():
    depth, gt, lab = _scene()
    depth[5:25, 5:15] = 0.0  # half of object 0 invalid: fails P3
    valid = depth > 0
    pts = points_from_depth(depth, INTR)
    feats = [_feature(5, lab, pts, valid)]
    ev = evaluate_frame(gt, valid, pts, lab, feats, predicates=PRED, intrinsics=INTR)
    assert not {v.object_id: v for v in ev.views}[0].qualifies


def test_two_fragments_are_partial_and_counted_inside():
    depth, gt, lab = _scene()
    valid = depth > 0
    pts = points_from_depth(depth, INTR)
    feats = [_feature(7, lab, pts, valid), _feature(8, lab, pts, valid)]
    ev = evaluate_frame(gt, valid, pts, lab, feats, predicates=PRED, intrinsics=INTR)
    v1 = {v.object_id: v for v in ev.views}[1]
    assert v1.outcome == "partial" and v1.n_inside == 2


def test_prisms_are_not_scored():
    _, gt, lab, valid, pts, feats = _inputs()
    f = feats[0]
    prism = Feature("prism", f.centroid_m, f.axes_m, f.quat_xyzw, label=f.label)
    ev = evaluate_frame(gt, valid, pts, lab, [prism], predicates=PRED, intrinsics=INTR)
    assert ev.counts()["whole"] == 0 and ev.n_ellipsoids == 0


def test_evaluate_result_on_frame():
    depth, gt, lab = _scene()
    frame = RGBDFrame(
        index=4, stamp_s=0.1, rgb=np.zeros((H, W, 3), np.uint8), depth_m=depth,
        intrinsics=INTR, labels_gt=gt,
    )  # fmt: skip
    valid = depth > 0
    pts = points_from_depth(depth, INTR)
    feats = [_feature(x, lab, pts, valid) for x in (5, 7, 9)]
    from cans.config.imaging import ImagingConfig

    ev = evaluate_result(frame, lab, feats, config=ImagingConfig(predicates=PRED))
    assert ev.index == 4 and ev.counts() == {"whole": 1, "partial": 1, "none": 1}
    no_gt = RGBDFrame(index=0, stamp_s=0.0, rgb=frame.rgb, depth_m=depth, intrinsics=INTR)
    with pytest.raises(InputError, match="labels_gt"):
        evaluate_result(no_gt, lab, feats)
    with pytest.raises(InputError, match="ground-truth pose"):
        evaluate_result(frame, lab, feats, objects=[])


def _view(oid: int, outcome: str, qualifies: bool = True) -> ObjectView:
    return ObjectView(oid, 300, 290, qualifies, outcome, 0.9, int(outcome != "none"), 0)  # type: ignore[arg-type]


def test_summarize_repeatability_and_percentages():
    # Object 0: qualifies in 4 frames, found in 2 (1 whole). Object 1: 4 of 4, all whole.
    # Object 2: qualifies twice, never found. Object 3: found but never qualifies (ignored).
    frames = []
    plan0 = ["whole", "none", "partial", "none"]
    for k in range(4):
        views = [_view(0, plan0[k]), _view(1, "whole"), _view(3, "whole", qualifies=False)]
        if k < 2:
            views.append(_view(2, "none"))
        frames.append(FrameEvaluation(k, tuple(views), n_ellipsoids=3, n_unmatched=1))
    s = summarize(frames)
    assert s.frames == 4 and s.views == 10
    assert (s.whole, s.partial, s.none) == (5, 1, 4)
    assert s.whole_pct == pytest.approx(50.0) and s.none_pct == pytest.approx(40.0)
    assert s.repeat == pytest.approx((2 / 4 + 4 / 4) / 2)
    assert s.repeat_whole == pytest.approx((1 / 4 + 4 / 4) / 2)
    assert s.objects_qualifying == 3 and s.objects_found == 2
    assert s.per_object == {0: (4, 2, 1), 1: (4, 4, 4), 2: (2, 0, 0)}
    assert s.ellipsoids == 12 and s.unmatched == 4
    d = s.as_dict()
    assert d["repeat_pct"] == pytest.approx(75.0)


def test_summarize_empty():
    s = summarize([])
    assert s.views == 0 and math.isnan(s.whole_pct) and math.isnan(s.repeat)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"labels": np.zeros((3, 3), np.int32)}, "labels"),
        ({"valid": np.ones((H, W), np.uint8)}, "valid"),
        ({"labels_gt": np.zeros((H, W), np.float32)}, "labels_gt"),
        ({"points_m": np.zeros((H, W, 2))}, "points_m"),
        ({"min_coverage": 0.0}, "min_coverage"),
        ({"margin_m": -1.0}, "margin_m"),
        ({"intrinsics": None}, "intrinsics"),
        ({"features": ["x"]}, "features"),
        ({"objects": [{"id": 0}], "T_world_camera": np.eye(4)}, "objects"),
        ({"objects": [3], "T_world_camera": np.eye(4)}, "objects"),
        ({"objects": [], "T_world_camera": None}, "T_world_camera"),
    ],
)
def test_bad_input(kwargs, match):
    _, gt, lab, valid, pts, feats = _inputs()
    args = {
        "labels_gt": gt, "valid": valid, "points_m": pts, "labels": lab, "features": feats,
        "predicates": PRED, "intrinsics": INTR,
    }  # fmt: skip
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        evaluate_frame(**args)


def test_summarize_rejects_other_records():
    with pytest.raises(InputError, match="FrameEvaluation"):
        summarize([1])


@pytest.fixture(scope="module")
def tiny_synthetic():
    src = SyntheticSource(0, frames=1, width=160, height=120)
    frame = src.frame(0)
    valid = frame.depth_m > 0
    pts = points_from_depth(frame.depth_m, frame.intrinsics)
    return src, frame, valid, pts


def test_perfect_segmentation_is_whole_on_tiny_synthetic(tiny_synthetic):
    from cans.imaging.extraction import extract_features

    src, frame, valid, pts = tiny_synthetic
    pred = PredicateConfig(min_pixels=14, max_pixels=500)
    feats = extract_features(frame.labels_gt, valid, pts, predicates=pred, patches=False)
    ev = evaluate_frame(
        frame.labels_gt, valid, pts, frame.labels_gt, feats, predicates=pred,
        objects=src.scene.objects, T_world_camera=frame.T_world_camera_gt,
    )  # fmt: skip
    ell_labels = {f.label for f in feats}
    assert len(ev.qualifying) >= 3
    for v in ev.qualifying:
        if v.object_id in ell_labels:  # the true segment passed P6-P9 as well
            assert v.outcome == "whole" and v.coverage == pytest.approx(1.0)
        else:
            assert v.outcome == "none"
    assert ev.counts()["whole"] >= 3 and ev.n_unmatched == 0


def test_halved_objects_are_never_whole(tiny_synthetic):
    from cans.imaging.extraction import extract_features

    src, frame, valid, pts = tiny_synthetic
    gt = frame.labels_gt
    split = np.full_like(gt, -1)
    cols = np.arange(gt.shape[1])[None, :].repeat(gt.shape[0], 0)
    for oid in np.unique(gt[gt >= 0]):
        m = gt == oid
        mid = np.median(cols[m])
        split[m & (cols < mid)] = 2 * oid
        split[m & (cols >= mid)] = 2 * oid + 1
    pred = PredicateConfig(min_pixels=7, max_pixels=500)
    feats = extract_features(split, valid, pts, predicates=pred, patches=False)
    ev = evaluate_frame(
        gt, valid, pts, split, feats, predicates=pred,
        objects=src.scene.objects, T_world_camera=frame.T_world_camera_gt,
    )  # fmt: skip
    assert ev.counts()["whole"] == 0 and ev.counts()["partial"] >= 3
    for v in ev.qualifying:
        assert v.coverage <= 0.6
