"""Predicates P1–P9 and ellipsoid / prism extraction against known shapes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config import ExtractionConfig, InputError, PredicateConfig
from cans.imaging.extraction import (
    classify_regions,
    extract_features,
    fit_ellipsoid,
    fit_prism,
    passes_post_predicates,
    region_stats,
    store_metric_sigmas,
)
from cans.imaging.pipeline import _count_nearby_invalid

AXES = np.array([0.3, 0.15, 0.06])
ROT = Rotation.from_euler("xyz", [20, 30, 40], degrees=True)


def _box_points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return ROT.apply(rng.uniform(-1, 1, size=(n, 3)) * AXES) + [0.2, 0.1, 1.5]


def _angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    return float(
        np.degrees(np.arccos(min(1.0, abs(u @ v) / np.linalg.norm(u) / np.linalg.norm(v))))
    )


def test_ellipsoid_axes_follow_the_shape():
    pts = _box_points(4000)
    c, a, q = fit_ellipsoid(pts, ExtractionConfig(point_exclusion=0.0))
    frame = Rotation.from_quat(q).as_matrix()
    true = ROT.as_matrix()
    assert np.allclose(c, [0.2, 0.1, 1.5], atol=0.01)
    assert _angle_deg(frame[:, 0], true[:, 0]) < 6
    assert _angle_deg(frame[:, 1], true[:, 1]) < 10
    assert np.linalg.det(frame) == pytest.approx(1.0)
    assert a[0] >= a[1] >= a[2] > 0
    # the default alpha on uniform box samples: within 25 % of the true semi-axes
    assert np.all(np.abs(a / AXES - 1) < 0.25), a / AXES
    assert q[3] >= 0


def test_ellipsoid_is_invariant_to_point_order_and_translation():
    pts = _box_points(2000, seed=1)
    perm = np.random.default_rng(2).permutation(len(pts))
    c1, a1, q1 = fit_ellipsoid(pts)
    c2, a2, q2 = fit_ellipsoid(pts[perm])
    c3, a3, q3 = fit_ellipsoid(pts + [1.0, -2.0, 0.5])
    assert np.allclose(c1, c2) and np.allclose(a1, a2) and np.allclose(q1, q2)
    assert np.allclose(c1 + [1.0, -2.0, 0.5], c3) and np.allclose(a1, a3) and np.allclose(q1, q3)


def test_point_exclusion_drops_outliers():
    pts = _box_points(1000, seed=3)
    far = np.array([[5.0, 5.0, 5.0]] * 20)
    mixed = np.vstack([pts, far])
    c, _, _ = fit_ellipsoid(mixed, ExtractionConfig(point_exclusion=0.25))
    c0, _, _ = fit_ellipsoid(mixed, ExtractionConfig(point_exclusion=0.0))
    err = np.linalg.norm(c - [0.2, 0.1, 1.5])
    assert err < 0.03 and err < np.linalg.norm(c0 - [0.2, 0.1, 1.5]) / 3


def test_prism_extents_of_a_box():
    pts = _box_points(20000, seed=4)
    c, h, q = fit_prism(pts)
    assert np.allclose(c, [0.2, 0.1, 1.5], atol=0.01)
    assert np.allclose(h, AXES * 0.98, rtol=0.03)
    frame = Rotation.from_quat(q).as_matrix()
    assert _angle_deg(frame[:, 0], ROT.as_matrix()[:, 0]) < 2


def test_fit_rejects_bad_points():
    with pytest.raises(InputError, match="at least 4 points"):
        fit_ellipsoid(np.zeros((3, 3)))
    with pytest.raises(InputError, match="finite"):
        fit_ellipsoid(np.array([[0, 0, np.nan]] * 10))
    with pytest.raises(InputError, match=r"shape \(\*, 3\)"):
        fit_prism(np.zeros((10, 2)))
    c, a, q = fit_ellipsoid(np.ones((10, 3)))  # degenerate: all at one point
    assert np.all(a == 0) and np.all(np.isfinite(q))


def test_post_predicates_p6_to_p9():
    cfg = PredicateConfig()
    assert passes_post_predicates(np.array([0.1, 0.05, 0.01]), cfg)
    assert not passes_post_predicates(np.array([0.28, 0.02, 0.01]), cfg)  # P6 aspect 14 > 13
    assert not passes_post_predicates(np.array([0.31, 0.2, 0.1]), cfg)  # P7 > 0.3 m
    assert not passes_post_predicates(np.array([0.1, 0.05, 0.0005]), cfg)  # P8 < 1 mm
    assert not passes_post_predicates(np.array([0.015, 0.01, 0.005]), cfg)  # P9 < 2 cm


def _scene():
    """A 60×80 frame: a wall at 1.5 m (label 0), a square patch (1) and a small far patch (2)."""
    h, w = 60, 80
    labels = np.zeros((h, w), np.int64)
    labels[20:40, 30:50] = 1  # 400 px
    labels[0:10, 0:10] = 2  # 100 px (too small for P1)
    valid = np.ones((h, w), bool)
    valid[0:5, 0:10] = False  # half of label 2 invalid
    rows, cols = np.mgrid[0:h, 0:w]
    z = np.full((h, w), 1.5)
    z[labels == 1] = 1.2
    z += np.random.default_rng(0).normal(0, 0.003, size=z.shape)  # sensor noise
    x = (cols - 40) / 100 * z
    y = (rows - 30) / 100 * z
    pts = np.dstack([x, y, z])
    return labels, valid, pts


def test_region_stats_and_p1_to_p5_against_brute_force():
    labels, valid, pts = _scene()
    st = region_stats(labels, valid, pts)
    for lab in range(3):
        m = labels == lab
        assert st.n_pixels[lab] == m.sum()
        assert st.n_invalid[lab] == (m & ~valid).sum()
        assert np.allclose(st.centroid_m[lab], pts[m & valid].mean(axis=0))
    cfg = PredicateConfig(min_pixels=200, max_pixels=4000)
    loi = classify_regions(st, cfg)
    # label 0 has 4300 px > max; label 1 passes; label 2 is too small and half invalid
    assert loi.tolist() == [False, True, False]


def test_extract_features_ellipsoid_and_patches():
    labels, valid, pts = _scene()
    rgb = np.zeros(labels.shape + (3,))
    rgb[labels == 1] = [200, 10, 10]
    cfg = PredicateConfig(min_pixels=200, max_pixels=4000)
    ecfg = ExtractionConfig(min_patch_points=20)
    feats = extract_features(
        labels, valid, pts, rgb, ["R", "G", "B"], predicates=cfg, extraction=ecfg
    )
    kinds = [f.kind for f in feats]
    assert kinds.count("ellipsoid") == 1
    e = feats[0]
    assert e.label == 1 and e.means["R"] == pytest.approx(200) and e.spreads["R"] == 0
    assert np.allclose(e.centroid_m, pts[labels == 1].mean(axis=0), atol=0.005)
    assert set(("x", "a", "qw", "R")) <= set(e.sigmas)
    prisms = [f for f in feats if f.kind == "prism"]
    assert {f.label for f in prisms} == {0, 2}
    only = extract_features(labels, valid, pts, predicates=cfg, patches=False)
    assert [f.kind for f in only] == ["ellipsoid"]
    one = extract_features(
        labels,
        valid,
        pts,
        predicates=cfg,
        extraction=ExtractionConfig(min_patch_points=20, max_patches=1),
    )
    assert [f.label for f in one if f.kind == "prism"] == [0]  # the largest patch only
    big = extract_features(labels, valid, pts, predicates=cfg)
    assert [f.label for f in big if f.kind == "prism"] == [0]  # label 2 is below 150 points


def test_extract_features_empty_and_invalid_inputs():
    labels, valid, pts = _scene()
    none_valid = np.zeros_like(valid)
    assert extract_features(labels, none_valid, pts) == []
    assert extract_features(-np.ones_like(labels), valid, pts) == []
    with pytest.raises(InputError, match="valid"):
        extract_features(labels, valid.astype(np.uint8), pts)
    with pytest.raises(InputError, match="points_m"):
        extract_features(labels, valid, pts[:, :, :2])
    with pytest.raises(InputError, match="channels"):
        extract_features(labels, valid, pts, np.zeros(labels.shape + (2,)), ["R"])


# --- the compiled all-labels path against a straightforward per-label computation ---


def _ref_ellipsoid(pts: np.ndarray, cfg: ExtractionConfig):
    """The thesis's method (module docstring of cans.imaging.extraction), written per label in
    plain numpy: subsample, exclusion, 16 regions, primary, 8 regions, secondary, tertiary."""
    pts = pts.astype(np.float64)
    if len(pts) > cfg.max_fit_points:
        pts = pts[:: int(np.ceil(len(pts) / cfg.max_fit_points))]
    n = len(pts)
    if cfg.point_exclusion > 0 and n >= 8:
        keep = max(4, int(np.ceil(n * (1 - cfg.point_exclusion))))
        d2 = ((pts - np.median(pts, axis=0)) ** 2).sum(axis=1)
        pts = pts[np.sort(np.argsort(d2, kind="stable")[:keep])]
    c = pts.mean(axis=0)
    d = pts - c
    rot = Rotation.from_euler("y", 45, degrees=True) * Rotation.from_euler("x", 45, degrees=True)
    e = rot.apply(d)

    def octant(v):
        return (v[:, 0] >= 0) + 2 * (v[:, 1] >= 0) + 4 * (v[:, 2] >= 0)

    regions = [octant(d) == i for i in range(8)] + [octant(e) == i for i in range(8)]
    r2 = (d**2).sum(axis=1)
    best = regions[int(np.argmax([r2[m].sum() for m in regions]))]
    e1 = d[best].mean(axis=0)
    e1 /= np.linalg.norm(e1)
    h = np.array([1.0, 0, 0]) if abs(e1[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(e1, h)
    u /= np.linalg.norm(u)
    w = np.cross(e1, u)
    pu, pw = d @ u, d @ w
    su, sw = (pu + pw) / np.sqrt(2), (pw - pu) / np.sqrt(2)
    quads = [((pu >= 0) + 2 * (pw >= 0)) == i for i in range(4)]
    quads += [((su >= 0) + 2 * (sw >= 0)) == i for i in range(4)]
    p2 = pu**2 + pw**2
    best2 = quads[int(np.argmax([p2[m].sum() for m in quads]))]
    g = d[best2].mean(axis=0)
    e2 = g - (g @ e1) * e1
    e2 /= np.linalg.norm(e2)
    e3 = np.cross(e1, e2)
    rms = np.array(
        [
            np.sqrt(np.mean((d[best] @ e1) ** 2)),
            np.sqrt(np.mean((d[best2] @ e2) ** 2)),
            np.sqrt(np.mean((d @ e3) ** 2)),
        ]
    )
    axes = cfg.alpha * rms
    order = np.argsort(-axes, kind="stable")
    frame = np.column_stack([e1, e2, e3])[:, order]
    if np.linalg.det(frame) < 0:
        frame[:, 2] *= -1
    return c, axes[order], frame


def _random_scene(seed: int, h: int = 90, w: int = 120, n_labels: int = 40):
    """Voronoi label map with unlabelled and invalid pixels; per label a rotated Gaussian
    point cloud at 0.4–1.8 m; three float32 channels; all in one float32 (H, W, 6) stack."""
    rng = np.random.default_rng(seed)
    seeds = rng.uniform([0, 0], [h, w], size=(n_labels, 2))
    rr, cc = np.mgrid[0:h, 0:w]
    dist = (rr[..., None] - seeds[:, 0]) ** 2 + (cc[..., None] - seeds[:, 1]) ** 2
    labels = np.argmin(dist, axis=2).astype(np.int32)
    labels[rng.random((h, w)) < 0.05] = -1
    valid = rng.random((h, w)) > 0.1
    stack = np.zeros((h, w, 6), np.float32)
    for lab in range(n_labels):
        m = labels == lab
        rot = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
        scale = rng.uniform(0.005, 0.1, 3)
        centre = [rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.4, 1.8)]
        stack[m, :3] = (rng.normal(size=(m.sum(), 3)) * scale) @ rot.T + centre
        stack[m, 3:] = rng.normal(rng.uniform(0, 200, 3), rng.uniform(0.5, 20, 3), (m.sum(), 3))
    return labels, valid, stack


LOOSE = PredicateConfig(
    min_pixels=20,
    max_pixels=100000,
    max_invalid_fraction=0.5,
    max_aspect_ratio=1e6,
    max_axis_m=100.0,
    min_axis_m=0.0,
    min_largest_axis_m=0.0,
)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_all_labels_extraction_equals_per_label_reference(seed):
    labels, valid, stack = _random_scene(seed)
    names = ["R", "G", "B"]
    # a small max_fit_points exercises the subsample; patches: labels failing P1–P5
    # prisms by the one-box fit, whose reference is simple (the plane fit: tests below)
    ecfg = ExtractionConfig(
        max_fit_points=60, min_patch_points=10, max_patches=1000, prism_fit="box"
    )
    pcfg = LOOSE.model_copy(update={"max_distance_m": 1.2})  # about half the labels pass
    feats = extract_features(
        labels, valid, stack[:, :, :3], stack[:, :, 3:], names, predicates=pcfg, extraction=ecfg
    )
    kinds = [f.kind for f in feats]
    assert 5 < kinds.count("ellipsoid") and 5 < kinds.count("prism")
    assert kinds == sorted(kinds)  # ellipsoids first
    seen = set()
    for f in feats:
        m = labels == f.label
        mv = m & valid
        pts = stack[mv, :3].astype(np.float64)
        ch = stack[mv, 3:].astype(np.float64)
        assert f.n_pixels == m.sum() and f.n_invalid == (m & ~valid).sum()
        assert np.linalg.norm(pts.mean(axis=0)) < 1.2 if f.kind == "ellipsoid" else True
        np.testing.assert_allclose([f.means[k] for k in names], ch.mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose([f.spreads[k] for k in names], ch.std(axis=0), rtol=1e-9)
        frame = Rotation.from_quat(f.quat_xyzw).as_matrix()
        if f.kind == "ellipsoid":
            c, axes, ref_frame = _ref_ellipsoid(pts, ecfg)
            np.testing.assert_allclose(f.centroid_m, c, atol=1e-12)
            np.testing.assert_allclose(f.axes_m, axes, rtol=1e-9)
            np.testing.assert_allclose(frame, ref_frame, atol=1e-9)
            # the public single-segment fit gives the same
            c1, a1, q1 = fit_ellipsoid(pts, ecfg)
            np.testing.assert_allclose(c1, f.centroid_m, atol=1e-12)
            np.testing.assert_allclose(a1, f.axes_m, rtol=1e-9)
            np.testing.assert_allclose(q1, f.quat_xyzw, atol=1e-9)
        else:
            mean = pts.mean(axis=0)
            _, vecs = np.linalg.eigh(np.cov(pts.T, bias=True))
            proj = (pts - mean) @ vecs
            lo, hi = proj.min(axis=0), proj.max(axis=0)
            np.testing.assert_allclose(f.centroid_m, mean + vecs @ ((lo + hi) / 2), atol=1e-9)
            np.testing.assert_allclose(f.axes_m, np.sort((hi - lo) / 2)[::-1], rtol=1e-9)
            # box axes: the covariance's eigenvectors (up to sign), largest extent first
            order = np.argsort(-(hi - lo), kind="stable")
            assert np.allclose(np.abs(np.sum(frame * vecs[:, order], axis=0)), 1, atol=1e-9)
        assert np.linalg.det(frame) == pytest.approx(1.0) and f.quat_xyzw[3] >= 0
        ref_sig = store_metric_sigmas(
            f.centroid_m, f.axes_m, int(mv.sum()), f.spreads, ecfg.centroid_view_sigma
        )
        assert list(f.sigmas) == list(ref_sig)
        np.testing.assert_allclose(list(f.sigmas.values()), list(ref_sig.values()), rtol=1e-12)
        seen.add(f.label)
    # every label with enough points became exactly one feature
    n_valid = np.bincount(labels[valid & (labels >= 0)], minlength=labels.max() + 1)
    assert seen == set(np.flatnonzero(n_valid >= ecfg.min_patch_points).tolist())


def test_strided_float32_views_equal_contiguous_float64():
    labels, valid, stack = _random_scene(3)
    pcfg = LOOSE.model_copy(update={"max_distance_m": 1.2})
    a = extract_features(labels, valid, stack[:, :, :3], stack[:, :, 3:], "RGB", predicates=pcfg)
    b = extract_features(
        labels.astype(np.int64),
        valid,
        np.ascontiguousarray(stack[:, :, :3], np.float64),
        np.ascontiguousarray(stack[:, :, 3:], np.float64),
        "RGB",
        predicates=pcfg,
    )
    assert [(f.kind, f.label) for f in a] == [(f.kind, f.label) for f in b] and len(a) > 5
    for f, g in zip(a, b, strict=True):
        for x, y in [
            (f.centroid_m, g.centroid_m),
            (f.axes_m, g.axes_m),
            (f.quat_xyzw, g.quat_xyzw),
        ]:
            np.testing.assert_array_equal(x, y)
        assert f.means == g.means and f.spreads == g.spreads and f.sigmas == g.sigmas


def test_non_finite_points_of_a_feature_are_refused():
    labels, valid, stack = _scene()
    pts = stack.copy()
    pts[5, 50] = [np.nan, 0, 1]  # a valid pixel of the wall (label 0, a patch)
    with pytest.raises(InputError, match="points_m: expected finite"):
        extract_features(labels, valid, pts, predicates=PredicateConfig(min_pixels=200))


@pytest.mark.parametrize("radius", [1, 2, 4])
def test_count_nearby_invalid_equals_brute_force_window_maximum(radius):
    rng = np.random.default_rng(radius)
    for _ in range(20):
        h, w = rng.integers(1, 25, 2)
        labels = rng.integers(-3, 6, (h, w)).astype(np.int32)
        labels[rng.random((h, w)) < 0.4] = -1
        valid = rng.random((h, w)) < 0.5
        want = labels.copy()
        for r in range(h):
            for c in range(w):
                if valid[r, c] or labels[r, c] >= 0:
                    continue
                win = labels[
                    max(r - radius, 0) : r + radius + 1, max(c - radius, 0) : c + radius + 1
                ]
                if win.max() >= 0:
                    want[r, c] = win.max()
        np.testing.assert_array_equal(_count_nearby_invalid(labels, valid, radius), want)
        np.testing.assert_array_equal(
            _count_nearby_invalid(labels.astype(np.int64), valid, radius), want
        )
    assert _count_nearby_invalid(labels, valid, 0) is labels


def _render_planes(T_world_camera, planes, rng, h=60, w=80, f=70.0):
    """Points (camera frame) of the nearest of ``planes`` ((n, d, in_patch) world planes
    ``n . x = d``, ``in_patch(world points) -> bool``) along each pixel ray, with Kinect-like
    axial noise; label 0 where a patch is hit, -1 elsewhere."""
    rows, cols = np.mgrid[0:h, 0:w]
    rays = np.dstack([(cols - w / 2) / f, (rows - h / 2) / f, np.ones((h, w))])  # z = 1
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    rw = rays @ R.T
    best = np.full((h, w), np.inf)
    for n, d, inside in planes:
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (d - t @ n) / (rw @ n)  # ray parameter = depth (rays have z = 1)
        ok = (s > 0.3) & inside(t + rw * s[..., None]) & (s < best)
        best = np.where(ok, s, best)
    hit = np.isfinite(best)
    z = np.where(hit, best, 1.0)
    z = z + (0.0012 + 0.0019 * (np.maximum(z, 0.4) - 0.4) ** 2) * rng.normal(size=z.shape)
    pts = rays * z[..., None]
    labels = np.where(hit, 0, -1)
    return labels, hit, pts


def _look_at(eye, target):
    fwd = np.asarray(target, float) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, np.cross(fwd, right), fwd], axis=1)
    T[:3, 3] = eye
    return T


_PATCH_ONLY = PredicateConfig(min_pixels=1, max_pixels=10)  # every segment is a patch


def test_a_plane_seen_from_several_poses_stays_thin_through_extraction_and_fusion():
    from cans.kvdb.ops import Buffer, collapse_buffer
    from cans.slam.association import globalise_values

    rng = np.random.default_rng(11)
    # a wall x = 2 (world), 1.2 m wide (y in [-0.6, 0.6]) and 1 m tall (z in [0.5, 1.5])
    wall = (
        np.array([1.0, 0.0, 0.0]),
        2.0,
        lambda p: (np.abs(p[..., 1]) < 0.6) & (np.abs(p[..., 2] - 1.0) < 0.5),
    )
    metrics = ["x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw"]
    buf = Buffer(metrics)
    for eye in ([0.0, 0.0, 1.0], [0.3, -0.5, 1.2], [0.2, 0.6, 0.8], [-0.5, 0.2, 1.1]):
        T = _look_at(np.array(eye), [2.0, 0.0, 1.0])
        labels, valid, pts = _render_planes(T, [wall], rng)
        feats = extract_features(labels, valid, pts, predicates=_PATCH_ONLY)
        assert len(feats) == 1 and feats[0].kind == "prism"
        f = feats[0]
        assert f.axes_m[2] < 0.01  # thin already in each view (the box fit gave the noise)
        v = np.array([[*f.centroid_m, *f.axes_m, *f.quat_xyzw]])
        s = np.array([[f.sigmas[k] for k in metrics]])
        buf.add(globalise_values(v, metrics, T), s, "prism")
    col = collapse_buffer(buf)
    assert len(col) == 1
    v = col.values[0]
    normal = Rotation.from_quat(v[6:10]).as_matrix()[:, 2]
    assert abs(normal[0]) > 0.999  # the wall's normal is world x
    assert v[5] < 0.01 and abs(v[0] - 2.0) < 0.01
    assert np.linalg.norm(v[6:10]) == pytest.approx(1.0)
    # the views see the whole wall: extents within 5 cm of 0.6 x 0.5
    assert np.allclose(v[3:5], [0.6, 0.5], atol=0.05)


def test_a_corner_becomes_two_thin_boxes_that_leave_its_inside_free():
    from cans.planning.obstacles import Obstacle, clearance

    rng = np.random.default_rng(12)
    # a floor z = 0 and a wall x = 2 meeting in a corner, seen from (0, 0, 1.2)
    floor = (np.array([0.0, 0.0, 1.0]), 0.0, lambda p: (p[..., 0] < 2.0) & (np.abs(p[..., 1]) < 1))
    wall = (np.array([1.0, 0.0, 0.0]), 2.0, lambda p: (p[..., 2] > 0) & (np.abs(p[..., 1]) < 1))
    T = _look_at(np.array([0.0, 0.0, 1.2]), [2.0, 0.0, 0.3])
    labels, valid, pts = _render_planes(T, [floor, wall], rng)
    boxes = extract_features(labels, valid, pts, predicates=_PATCH_ONLY)
    fat = extract_features(
        labels, valid, pts, predicates=_PATCH_ONLY, extraction=ExtractionConfig(prism_fit="box")
    )
    assert len(fat) == 1 and len(boxes) == 2
    assert all(f.axes_m[2] < 0.015 for f in boxes) and fat[0].axes_m[2] > 0.2
    # a point 15 cm off both surfaces, inside the corner, is free with the planes only
    probe = np.linalg.inv(T)[:3, :3] @ np.array([1.85, 0.0, 0.15]) + np.linalg.inv(T)[:3, 3]
    obs = [Obstacle.from_feature(f) for f in boxes]
    assert clearance(probe[None], obs)[0] > 0.1
    assert clearance(probe[None], [Obstacle.from_feature(fat[0])])[0] < 0
