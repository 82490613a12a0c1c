"""Segmentation: graph (against scikit-image and a brute-force reference), k-means, watershed,
OLT + N-cut, the kernels, and bad input."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cans.config.errors import InputError
from cans.config.imaging import SegmentationConfig
from cans.imaging import _felzenszwalb as fhk
from cans.imaging.segmentation import (
    adjusted_rand_index,
    segment,
    zhang_suen_thinning,
)
from cans.imaging.sigmoid import solve_sigmoid

skimage_seg = pytest.importorskip("skimage.segmentation")


# ----------------------------------------------------------------------------------------------
# helpers


def ari(a: np.ndarray, b: np.ndarray) -> float:
    """Adjusted Rand index from the contingency table, written out here (sklearn is absent)."""
    a = np.asarray(a).ravel()
    b = np.asarray(b).ravel()
    ua, ai = np.unique(a, return_inverse=True)
    ub, bi = np.unique(b, return_inverse=True)
    table = np.zeros((ua.size, ub.size), dtype=np.int64)
    np.add.at(table, (ai, bi), 1)

    def comb2(x):
        x = np.asarray(x, dtype=np.float64)
        return x * (x - 1) / 2

    index = comb2(table).sum()
    sa = comb2(table.sum(axis=1)).sum()
    sb = comb2(table.sum(axis=0)).sum()
    expected = sa * sb / comb2(a.size)
    top = (sa + sb) / 2
    return 1.0 if top == expected else float((index - expected) / (top - expected))


def scene(seed: int = 0, noise: float = 2.0):
    """A flat background with three flat-coloured shapes at other depths: (H, W, 6) XYZRGB."""
    h, w = 120, 160
    rng = np.random.default_rng(seed)
    truth = np.zeros((h, w), dtype=np.int32)
    ii, jj = np.mgrid[0:h, 0:w]
    truth[(ii - 40) ** 2 + (jj - 40) ** 2 < 22**2] = 1
    truth[70:110, 70:120] = 2
    truth[(ii - 35) ** 2 + (jj - 120) ** 2 < 18**2] = 3
    colours = np.array([[50, 90, 140], [120, 200, 40], [190, 40, 60], [250, 220, 120]], float)
    depths = np.array([2.0, 1.2, 1.5, 0.9])
    rgb = colours[truth] + rng.normal(0, noise, (h, w, 3))
    z = depths[truth] + rng.normal(0, 0.002, (h, w))
    x = (jj - w / 2) * z / 500.0
    y = (ii - h / 2) * z / 500.0
    ch = np.dstack([x, y, z, rgb]).astype(np.float32)
    return ch, truth


XYZRGB = ["X", "Y", "Z", "R", "G", "B"]


def is_contiguous(labels: np.ndarray) -> bool:
    lab = labels[labels >= 0]
    if lab.size == 0:
        return True
    u = np.unique(lab)
    if not np.array_equal(u, np.arange(u.size)):
        return False
    # raster order of first appearance
    _, first = np.unique(lab, return_index=True)
    return bool(np.all(np.diff(first) > 0))


def brute_force_fh(
    weights: dict, npx: int, k: float, min_size: int, presorted: bool = False
) -> np.ndarray:
    """Felzenszwalb-Huttenlocher straight from the paper with plain lists (no tricks).

    Edges are taken by increasing weight (stable: insertion order on ties), or in insertion
    order with ``presorted``."""
    edges = list(weights.items())
    if not presorted:
        edges.sort(key=lambda kv: kv[1])
    comp = list(range(npx))
    internal = {i: 0.0 for i in range(npx)}
    members = {i: [i] for i in range(npx)}
    for (p, q), wt in edges:
        a, b = comp[p], comp[q]
        if a == b:
            continue
        ta = internal[a] + k / len(members[a])
        tb = internal[b] + k / len(members[b])
        if wt <= min(ta, tb):
            for m in members[b]:
                comp[m] = a
            members[a] += members.pop(b)
            internal[a] = wt  # Int(C): the weight that last merged C (the MST maximum if sorted)
            internal.pop(b)
    for (p, q), _ in edges:
        a, b = comp[p], comp[q]
        if a != b and (len(members[a]) < min_size or len(members[b]) < min_size):
            for m in members[b]:
                comp[m] = a
            members[a] += members.pop(b)
    return np.array(comp)


# ----------------------------------------------------------------------------------------------
# ARI itself


def test_library_ari_matches_pair_counting():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = rng.integers(0, 4, 30)
        b = rng.integers(0, 3, 30)
        # Rand-type counts by brute force over all pairs
        same_a = np.array([a[i] == a[j] for i, j in itertools.combinations(range(30), 2)])
        same_b = np.array([b[i] == b[j] for i, j in itertools.combinations(range(30), 2)])
        n11 = float(np.sum(same_a & same_b))
        npairs = len(same_a)
        expected = same_a.sum() * same_b.sum() / npairs
        brute = (n11 - expected) / (0.5 * (same_a.sum() + same_b.sum()) - expected)
        assert adjusted_rand_index(a, b) == pytest.approx(brute, abs=1e-12)
        assert ari(a, b) == pytest.approx(brute, abs=1e-12)
    perm = rng.permutation(5)
    a = rng.integers(0, 5, 100)
    assert adjusted_rand_index(a, perm[a]) == pytest.approx(1.0)


# ----------------------------------------------------------------------------------------------
# graph: kernels


def test_sorted_edges_is_a_stable_sort():
    rng = np.random.default_rng(1)
    h, w = 17, 23
    weights = rng.random((4, h, w)).astype(np.float32)
    weights[rng.random((4, h, w)) < 0.3] = 0.25  # many ties
    weights[rng.random((4, h, w)) < 0.1] = 0.0
    weights[rng.random((4, h, w)) < 0.1] = -1.0  # dropped (invalid)
    weights[0, 0, 0] = np.inf
    weights[1, 0, 0] = np.nan
    keys, ids = [], []
    for d in range(4):
        for i in range(h):
            for j in range(w):
                if weights[d, i, j] >= 0 and np.isfinite(weights[d, i, j]):
                    keys.append(weights[d, i, j])
                    ids.append(4 * (i * w + j) + d)
    keys = np.array(keys, np.float32)
    ids = np.array(ids, np.int32)
    order = np.argsort(keys, kind="stable")
    sk, si = fhk.unpack_edges(fhk.sorted_edges(weights))
    np.testing.assert_array_equal(sk, keys[order])
    np.testing.assert_array_equal(si, ids[order])


def quantised_key_reference(w: np.ndarray, scale: float) -> np.ndarray:
    """The documented 17-bit key in numpy: float32 bits of w * scale + 2**-13, >> 10, - 2**-13's."""
    x = (w.astype(np.float32) * np.float32(scale) + np.float32(2.0**-13)).astype(np.float32)
    base = np.float32(2.0**-13).view(np.uint32) >> 10
    return np.clip((x.view(np.uint32) >> 10).astype(np.int64) - int(base), 0, 2**17 - 1)


def test_quantised_sort_is_a_stable_sort_of_the_keys():
    rng = np.random.default_rng(5)
    h, w = 31, 29
    weights = (rng.random((4, h, w)) ** 3 * 2.5).astype(np.float32)  # many small weights
    weights[rng.random((4, h, w)) < 0.2] = 0.5  # exact ties
    weights[rng.random((4, h, w)) < 0.1] = 0.0
    weights[rng.random((4, h, w)) < 0.1] = -1.0  # dropped
    weights[2, 3, 4] = np.inf
    weights[3, 5, 6] = np.nan
    weights[0, 1, 1] = 1e30  # beyond the scale: the last key
    keys, ids, vals = [], [], []
    for d in range(4):
        for i in range(h):
            for j in range(w):
                v = weights[d, i, j]
                if v >= 0 and np.isfinite(v):
                    vals.append(v)
                    ids.append(4 * (i * w + j) + d)
    vals = np.array(vals, np.float32)
    ids = np.array(ids, np.int32)
    scale = float(fhk.quantised_keys_scale(np.float32(2.5)))
    assert scale == pytest.approx(7.99 / 2.5, rel=1e-6)
    keys = quantised_key_reference(vals, scale)
    order = np.argsort(keys, kind="stable")
    sk, si = fhk.unpack_edges(fhk.sorted_edges_quantised(weights, np.float32(scale)))
    np.testing.assert_array_equal(si, ids[order])
    np.testing.assert_array_equal(sk, vals[order])  # the exact weights travel with the ids
    # keys order like the weights and only merge weights within 2**-13 of each other
    srt = np.sort(vals[vals < 2.5])
    ks = quantised_key_reference(srt, scale)
    assert np.all(np.diff(ks) >= 0)
    same = np.diff(ks) == 0
    gap = np.diff(srt)[same]
    assert np.all(gap <= np.maximum(srt[1:][same] * 2.0**-13, 2.0**-26 / scale))
    assert same.any() and not same.all()


@pytest.mark.parametrize("mode", ["absolute", "sigmoid"])
def test_edge_weights_match_float64_formulas(mode):
    rng = np.random.default_rng(2)
    ch, _ = scene(1)
    chm = np.ascontiguousarray(np.moveaxis(ch, -1, 0))
    wts = np.array([1.0, 0.5, 2.0, 1.0, 0.0, 0.3], np.float32)
    if mode == "sigmoid":
        params = [solve_sigmoid(0.12, 0.4, 0.5)] * 3 + [solve_sigmoid(30, 150, 180)] * 3
    else:
        params = [None] * 6
    from cans.imaging.segmentation import _sigmoid_arrays

    out = np.empty((4,) + chm.shape[1:], np.float32)
    valid = rng.random(chm.shape[1:]) > 0.05
    fhk.edge_weights(chm, wts, *_sigmoid_arrays(params), valid, out)
    h, w = chm.shape[1:]
    for d, (di, dj) in enumerate(fhk.DIRS):
        j0, j1 = max(0, -dj), w - max(0, dj)
        a = chm[:, : h - di, j0:j1].astype(np.float64)
        b = chm[:, di:, j0 + dj : j1 + dj].astype(np.float64)
        diff = np.abs(a - b)
        ref = np.zeros(a.shape[1:])
        for k in range(6):
            if params[k] is None:
                ref += wts[k] * diff[k]
            else:
                ref += wts[k] * params[k](np.minimum(diff[k], params[k].L))
        got = out[d, : h - di, j0:j1]
        both = valid[: h - di, j0:j1] & valid[di:, j0 + dj : j1 + dj]
        np.testing.assert_allclose(got[both], ref[both], rtol=2e-6, atol=2e-6)
        assert np.all(got[~both] == -1)
        # edges leaving the image are marked -1
        if dj == 1:
            assert np.all(out[d, :, -1] == -1)


@pytest.mark.parametrize(
    ("shape", "sigma", "mode"),
    [((40, 53), 0.5, "sigmoid"), ((40, 53), 1.0, "absolute"), ((40, 53), 0.0, "sigmoid"),
     ((3, 2), 0.8, "absolute"), ((1, 7), 0.5, "sigmoid"), ((9, 1), 1.2, "absolute")],
)  # fmt: skip
def test_fused_weights_equal_the_separate_stages(shape, sigma, mode):
    # graph_weights = prepare_stack + mask-normalised smoothing (cv2) + edge_weights, streamed
    from cans.imaging import _regions
    from cans.imaging.segmentation import _BIG, _gaussian_taps, _sigmoid_arrays, _smooth

    rng = np.random.default_rng(7)
    h, w = shape
    arr = rng.uniform(0, 255, (h, w, 8)).astype(np.float32)  # colour-like
    arr[..., :3] = rng.uniform(-2, 2, (h, w, 3))  # X Y Z-like, metres
    arr[..., 2] += 3.0
    arr[rng.random((h, w)) < 0.05, 4] = np.nan
    arr[rng.random((h, w)) < 0.03, 1] = np.inf
    arr[rng.random((h, w)) < 0.03, 7] = np.nan  # an unused channel: no effect
    valid = rng.random((h, w)) > 0.1
    idx = np.array([2, 0, 1, 4, 5, 3], dtype=np.int64)
    wts = np.array([1.0, 0.5, 2.0, 1.0, 0.0, 0.3], np.float32)
    if mode == "sigmoid":
        params = [solve_sigmoid(0.12, 0.4, 0.5)] * 3 + [solve_sigmoid(30, 150, 180)] * 3
    else:
        params = [None] * 6
    sel, use_ref = _regions.prepare_stack(arr, idx, valid, _BIG)
    ref = np.empty((4, h, w), np.float32)
    fhk.edge_weights(_smooth(sel, use_ref, sigma), wts, *_sigmoid_arrays(params), use_ref, ref)
    got = np.empty((4, h, w), np.float32)
    use, n_edges, wmax = fhk.graph_weights(
        arr, idx, valid, _BIG, _gaussian_taps(sigma), wts, *_sigmoid_arrays(params), got
    )
    np.testing.assert_array_equal(use, use_ref)
    assert n_edges == int(np.sum(ref >= 0))
    assert wmax == (got.max() if n_edges else 0.0)
    np.testing.assert_array_equal(got < 0, ref < 0)
    # float32 rounding of the smoothed channels (another summation order than cv2's), which
    # differences of large channel values carry into small weights
    scale = 1.0 if mode == "sigmoid" else float(np.sum(wts * np.nanmax(np.abs(sel), axis=(1, 2))))
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6 * scale + 1e-6)
    if sigma == 0:
        np.testing.assert_array_equal(got, ref)  # no smoothing: bit for bit


@pytest.mark.parametrize("connectivity", [8, 4])
@pytest.mark.parametrize(
    ("seed", "order"),
    [(0, "exact"), (1, "exact"), (2, "exact"), (0, "quantised"), (1, "quantised")],
)
def test_fh_kernel_equals_brute_force_reference(seed, order, connectivity):
    rng = np.random.default_rng(seed)
    h, w = 9, 11
    vals = rng.integers(0, 6, (h, w)).astype(np.float32) * 3.0
    valid = rng.random((h, w)) > 0.15
    cfg = SegmentationConfig(
        channels=["R"],
        weights=[1.0],
        difference="absolute",
        k=4.0,
        sigma=0.0,
        min_size=4,
        edge_order=order,
        connectivity=connectivity,
    )
    got = segment(vals[..., None], valid, cfg)
    # 4-connected: right and down only; 8-connected: also down-right and down-left
    dirs = {8: [(0, 1), (1, 0), (1, 1), (1, -1)], 4: [(0, 1), (1, 0)]}[connectivity]
    assert list(fhk.DIRS[: len(dirs)]) == dirs
    weights = {}  # insertion order = the kernel's generation order: direction, then raster
    for di, dj in dirs:
        for i in range(h):
            for j in range(w):
                ii, jj = i + di, j + dj
                if 0 <= ii < h and 0 <= jj < w and valid[i, j] and valid[ii, jj]:
                    weights[(i * w + j, ii * w + jj)] = float(abs(vals[i, j] - vals[ii, jj]))
    ref = brute_force_fh(weights, h * w, 4.0, 4).reshape(h, w)
    assert np.all(got[~valid] == -1)
    assert ari(got[valid], ref[valid]) == 1.0


@pytest.mark.parametrize("nd", [4, 2])
@pytest.mark.parametrize("order", ["exact", "quantised"])
def test_fh_on_float_weights_equals_brute_force_in_the_same_order(order, nd):
    # sigmoid weights of a noisy scene (almost no ties): the kernels' sort + union-find against
    # np.argsort (stable) of the documented keys + the plain reference FH above
    from cans.imaging.segmentation import _BIG, _gaussian_taps, _sigmoid_arrays

    ch, _ = scene(3, noise=8.0)
    ch = np.ascontiguousarray(ch[40:70, 30:75])
    h, w = ch.shape[:2]
    valid = np.random.default_rng(3).random((h, w)) > 0.05
    params = [solve_sigmoid(0.12, 0.4, 0.5)] * 3 + [solve_sigmoid(30, 150, 180)] * 3
    out = np.empty((nd, h, w), np.float32)  # nd = 4: 8-connected grid, 2: 4-connected
    use, _, wmax = fhk.graph_weights(
        ch, np.arange(6), valid, _BIG, _gaussian_taps(0.5), np.ones(6, np.float32),
        *_sigmoid_arrays(params), out,
    )  # fmt: skip
    vals, pairs = [], []
    for d, (di, dj) in enumerate(fhk.DIRS[:nd]):
        for i in range(h):
            for j in range(w):
                if out[d, i, j] >= 0:
                    vals.append(out[d, i, j])
                    pairs.append((i * w + j, (i + di) * w + j + dj))
    vals = np.array(vals, np.float32)
    if order == "exact":
        perm = np.argsort(vals, kind="stable")
        edges = fhk.sorted_edges(out)
    else:
        scale = fhk.quantised_keys_scale(np.float32(wmax))
        perm = np.argsort(quantised_key_reference(vals, scale), kind="stable")
        edges = fhk.sorted_edges_quantised(out, scale)
        assert np.any(np.diff(vals[perm]) < 0)  # the quantised order really differs here
    k, min_size = 0.3, 6
    got = fhk.fh_segment(edges, use, k, min_size)
    ordered = {pairs[t]: float(vals[t]) for t in perm}
    ref = brute_force_fh(ordered, h * w, k, min_size, presorted=True).reshape(h, w)
    assert np.all(got[~use] == -1)
    assert ari(got[use], ref[use]) == 1.0
    assert 3 < got.max() < h * w // 4  # a real segmentation, not all-one or all-singletons


# ----------------------------------------------------------------------------------------------
# graph: against scikit-image


def grey_cfg(scale: float, sigma: float, min_size: int) -> SegmentationConfig:
    # one channel, W = 1, plain absolute difference on the 8-connected grid: eq. 3.16, which is
    # what skimage computes
    return SegmentationConfig(
        channels=["R"],
        weights=[1.0],
        difference="absolute",
        k=float(scale),
        sigma=sigma,
        min_size=min_size,
        connectivity=8,
    )


def test_graph_matches_skimage_on_synthetic_grey():
    ch, _ = scene(4, noise=6.0)
    grey = np.clip(ch[..., 3], 0, 255).astype(np.uint8)
    for scale, sigma, min_size in [(100, 0.5, 50), (300, 0.8, 20), (200, 1.0, 30)]:
        ref = skimage_seg.felzenszwalb(
            grey, scale=scale, sigma=sigma, min_size=min_size, channel_axis=None
        )
        got = segment(grey[..., None], None, grey_cfg(scale, sigma, min_size))
        assert ari(got, ref) >= 0.99, (scale, sigma, min_size)


def test_graph_matches_skimage_on_tum_frames(shared_data: Path):
    folder = shared_data / "tum_fr1_rpy" / "rgb"
    files = sorted(folder.glob("*.png"))[:3]
    assert files
    for f in files:
        grey = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2GRAY)
        ref = skimage_seg.felzenszwalb(grey, scale=100, sigma=0.5, min_size=50, channel_axis=None)
        got = segment(grey[..., None], None, grey_cfg(100, 0.5, 50))
        assert ari(got, ref) >= 0.99, f.name


# ----------------------------------------------------------------------------------------------
# graph: behaviour


def test_two_constant_regions_split_exactly():
    img = np.zeros((30, 50, 1), np.float32)
    img[:, 23:] = 80.0
    truth = (np.arange(50) >= 23)[None, :].repeat(30, 0)
    cfg = SegmentationConfig(
        channels=["R"], weights=[1.0], difference="absolute", k=10.0, sigma=0.0, min_size=5
    )
    lab = segment(img, None, cfg)
    assert lab.dtype == np.int32 and lab.shape == (30, 50)
    np.testing.assert_array_equal(lab, truth.astype(np.int32))


def test_default_sigmoid_graph_finds_the_objects():
    ch, truth = scene(0)
    cfg = SegmentationConfig()  # Table V.1: graph, sigmoid on X Y Z R G B, k = 1, sigma 0.5
    lab = segment(ch, None, cfg)
    assert is_contiguous(lab)
    assert ari(lab, truth) >= 0.9


def test_channel_names_select_from_a_larger_stack():
    ch, truth = scene(0)
    extra = np.dstack([ch, np.zeros(ch.shape[:2], np.float32)])
    names = XYZRGB + ["L"]
    cfg = SegmentationConfig()
    a = segment(extra, None, cfg, channel_names=names)
    b = segment(ch, None, cfg)
    np.testing.assert_array_equal(a, b)
    # order of the stack does not matter when names are given
    perm = [5, 0, 4, 1, 3, 2]
    c = segment(ch[..., perm], None, cfg, channel_names=[XYZRGB[i] for i in perm])
    np.testing.assert_array_equal(a, c)


def test_invalid_pixels_are_minus_one_and_separate():
    img = np.full((20, 30, 1), 7.0, np.float32)
    valid = np.ones((20, 30), bool)
    valid[:, 14] = False  # an invalid column cuts the (8-connected) grid in two
    cfg = SegmentationConfig(
        channels=["R"], weights=[1.0], difference="absolute", k=10.0, sigma=0.5, min_size=5
    )
    lab = segment(img, valid, cfg)
    assert np.all(lab[:, 14] == -1)
    assert np.all(lab[:, :14] == 0) and np.all(lab[:, 15:] == 1)


# ----------------------------------------------------------------------------------------------
# every method


METHODS = ["graph", "kmeans", "watershed", "olt"]


def method_cfg(method: str, **kw) -> SegmentationConfig:
    base = dict(
        method=method,
        channels=["R", "G", "B"],
        weights=[1.0, 1.0, 1.0],
        difference="absolute",
        k=300.0,
        min_size=20,
        kmeans_clusters=4,
        kmeans_attempts=3,
        watershed_channel="R",
        olt_alpha=-0.1,
    )
    base.update(kw)
    return SegmentationConfig(**base)


@pytest.mark.parametrize("method", METHODS)
def test_methods_recover_flat_shapes(method):
    ch, truth = scene(5)
    rgb = ch[..., 3:]
    lab = segment(rgb, None, method_cfg(method))
    assert lab.dtype == np.int32
    assert lab.min() >= 0
    assert is_contiguous(lab)
    assert ari(lab, truth) >= 0.9, method
    # every true object is mostly one label
    for t in range(4):
        _, counts = np.unique(lab[truth == t], return_counts=True)
        assert counts.max() >= 0.9 * (truth == t).sum()


@pytest.mark.parametrize("method", METHODS)
def test_methods_are_deterministic(method):
    ch, _ = scene(6, noise=8.0)
    cfg = method_cfg(method)
    a = segment(ch[..., 3:], None, cfg)
    b = segment(ch[..., 3:].copy(), None, cfg)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("method", METHODS)
def test_constant_image_is_one_label(method):
    img = np.full((25, 35, 3), 42.0, np.float32)
    lab = segment(img, None, method_cfg(method))
    assert np.all(lab == 0)


def test_sigmoid_weight_of_equal_pixels_is_zero_not_negative():
    # Table III.6's levels (10, 150, 200): in float32, C / (1 + P e^(Omega L / 2)) - C Z rounds
    # to about -2e-7; a negative weight would mark the edge as dropped, splitting flat regions
    from cans.config.imaging import SigmoidLevels
    from cans.imaging.segmentation import _sigmoid_arrays

    lv = SigmoidLevels(noise=10.0, saturation=150.0, range_L=200.0)
    p = solve_sigmoid(10.0, 150.0, 200.0)
    _, ln_a, _, cs, czs, _ = _sigmoid_arrays([p])
    raw = np.float32(cs[0]) / (np.float32(1) + np.float32(np.exp(ln_a[0]))) - czs[0]
    assert raw < 0  # the rounding this guards against
    img = np.full((12, 15, 1), 77.0, np.float32)
    cfg = SegmentationConfig(
        channels=["R"], weights=[1.0], sigmoid={"R": lv}, k=1e-6, sigma=0.5, min_size=1
    )
    assert np.all(segment(img, None, cfg) == 0)
    out = np.empty((4, 12, 15), np.float32)
    fhk.edge_weights(img.transpose(2, 0, 1).copy(), np.ones(1, np.float32),
                     *_sigmoid_arrays([p]), np.ones((12, 15), bool), out)  # fmt: skip
    assert np.all(out[0, :, :-1] == 0.0)


@pytest.mark.parametrize("order", ["exact", "quantised"])
def test_overflowing_weights_drop_their_edges(order):
    # W = 1e30 on a step of 1e10: the weights across the step overflow to inf (dropped edges),
    # the small ones inside each half still order and merge
    rng = np.random.default_rng(4)
    img = rng.normal(0, 1e-6, (10, 16, 1)).astype(np.float32)
    img[:, 8:] += 1e10
    cfg = SegmentationConfig(
        channels=["R"], weights=[1e30], difference="absolute", k=1e30, sigma=0.0, min_size=1,
        edge_order=order,
    )  # fmt: skip
    lab = segment(img, None, cfg)
    assert lab.max() == 1
    assert np.all(lab[:, :8] == 0) and np.all(lab[:, 8:] == 1)


@pytest.mark.parametrize("method", METHODS)
def test_all_invalid_gives_all_minus_one(method):
    img = np.random.default_rng(0).random((10, 12, 3)).astype(np.float32)
    lab = segment(img, np.zeros((10, 12), bool), method_cfg(method))
    assert lab.dtype == np.int32 and np.all(lab == -1)


@pytest.mark.parametrize("method", METHODS)
def test_nan_and_inf_pixels_become_invalid(method):
    ch, truth = scene(7)
    rgb = ch[..., 3:].copy()
    rgb[5:9, 5:9, 0] = np.nan
    rgb[60, 60, 2] = np.inf
    rgb[61, 61, 1] = -np.inf
    lab = segment(rgb, None, method_cfg(method))
    # a pixel is invalid where a channel the method reads is not finite (watershed reads R only)
    bad = ~np.isfinite(rgb[..., :1] if method == "watershed" else rgb).all(axis=2)
    assert np.all(lab[bad] == -1)
    assert np.all(lab[~bad] >= 0)
    assert is_contiguous(lab)
    assert ari(lab[~bad], truth[~bad]) >= 0.85


@pytest.mark.parametrize("method", METHODS)
def test_masked_pixels_never_join_regions(method):
    ch, truth = scene(8)
    valid = np.ones(truth.shape, bool)
    valid[:, :20] = False
    lab = segment(ch[..., 3:], valid, method_cfg(method))
    assert np.all(lab[~valid] == -1)
    assert np.all(lab[valid] >= 0)
    assert is_contiguous(lab)


def test_kmeans_regions_are_connected():
    # two discs of the same colour are one cluster but two connected regions
    img = np.zeros((40, 80, 3), np.float32)
    ii, jj = np.mgrid[0:40, 0:80]
    img[(ii - 20) ** 2 + (jj - 20) ** 2 < 100] = 200
    img[(ii - 20) ** 2 + (jj - 60) ** 2 < 100] = 200
    lab = segment(img, None, method_cfg("kmeans", kmeans_clusters=2))
    assert len(np.unique(lab)) == 3
    assert lab[20, 20] != lab[20, 60]


def test_watershed_uses_the_configured_channel():
    img = np.zeros((40, 60, 3), np.float32)
    img[:, 30:, 1] = 200  # only G has an edge
    lab_r = segment(img, None, method_cfg("watershed", watershed_channel="R"))
    lab_g = segment(img, None, method_cfg("watershed", watershed_channel="G"))
    assert np.all(lab_r == 0)
    assert len(np.unique(lab_g)) == 2


def test_olt_ncut_merges_pieces_of_one_region():
    # a thin dark line cuts a flat square in two: thresholding gives two pieces, N-cut merges them
    # (affinity 1 between equal means), the distinct background stays apart (affinity ~ 0)
    img = np.full((60, 60, 3), 30.0, np.float32)
    img[10:50, 10:50] = 200.0
    img[10:50, 29:31] = 120.0
    cfg = method_cfg("olt", olt_max_iterations=10)
    lab = segment(img, None, cfg)
    assert lab[20, 20] == lab[20, 40]
    assert lab[20, 20] != lab[2, 2]
    no_merge = segment(img, None, method_cfg("olt", olt_threshold=10.0))
    assert no_merge[20, 20] != no_merge[20, 40]


# ----------------------------------------------------------------------------------------------
# Zhang-Suen


def test_zhang_suen_thins_a_bar_to_a_line():
    m = np.zeros((20, 40), bool)
    m[5:12, 3:37] = True
    sk = zhang_suen_thinning(m)
    assert sk.any() and np.all(m[sk])  # a subset
    # one pixel wide: no 2x2 block of skeleton pixels, and each column at most 2 pixels
    blocks = sk[:-1, :-1] & sk[1:, :-1] & sk[:-1, 1:] & sk[1:, 1:]
    assert not blocks.any()
    assert sk.sum(axis=0).max() <= 2
    n, _ = cv2.connectedComponents(sk.astype(np.uint8), connectivity=8)
    assert n - 1 == 1  # still one piece
    # a one-pixel line is already thin (its end points have one neighbour: B = 1 < 2)
    line = np.zeros((5, 20), bool)
    line[2, 2:18] = True
    np.testing.assert_array_equal(zhang_suen_thinning(line), line)


def test_zhang_suen_keeps_topology_and_agrees_with_skimage():
    morph = pytest.importorskip("skimage.morphology")
    m = np.zeros((60, 80), bool)
    ii, jj = np.mgrid[0:60, 0:80]
    m[(ii - 30) ** 2 + (jj - 40) ** 2 < 25**2] = True
    m[(ii - 30) ** 2 + (jj - 40) ** 2 < 10**2] = False  # a ring: one hole
    sk = zhang_suen_thinning(m)
    n_fg, _ = cv2.connectedComponents(sk.astype(np.uint8), connectivity=8)
    n_bg, _ = cv2.connectedComponents((~sk).astype(np.uint8), connectivity=4)
    assert n_fg - 1 == 1 and n_bg - 1 == 2  # one curve around one hole
    ref = morph.skeletonize(m)
    # Zhang-Suen keeps some two-pixel staircases that skimage's variant removes
    assert abs(int(sk.sum()) - int(ref.sum())) <= 0.2 * ref.sum()


# ----------------------------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize(
    ("channels", "valid", "match"),
    [
        (np.zeros((10, 10), np.float32), None, "shape"),
        (np.zeros((10, 10, 2), np.float32), None, "channels"),
        (np.zeros((10, 10, 3), np.complex64), None, "dtype"),
        (np.array([[["a"] * 3] * 4] * 4), None, "dtype"),
        (np.zeros((0, 10, 3), np.float32), None, "non-empty"),
        (np.zeros((10, 10, 3), np.float32), np.ones((10, 9), bool), "valid"),
        (np.zeros((10, 10, 3), np.float32), np.ones((10, 10), np.uint8), "valid"),
        (None, None, "None"),
    ],
)
def test_bad_input_raises(channels, valid, match):
    with pytest.raises(InputError, match=match):
        segment(channels, valid, method_cfg("graph"))


def test_bad_config_and_names_raise():
    img = np.zeros((8, 8, 3), np.float32)
    with pytest.raises(InputError, match="SegmentationConfig"):
        segment(img, None, {"method": "graph"})
    with pytest.raises(InputError, match="not in the stack"):
        segment(img, None, method_cfg("graph"), channel_names=["X", "Y", "Z"])
    with pytest.raises(InputError, match="unique"):
        segment(img, None, method_cfg("graph"), channel_names=["R", "R", "B"])
    with pytest.raises(InputError, match="weights"):
        segment(img, None, method_cfg("graph", weights=[1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="connectivity"):
        SegmentationConfig(connectivity=6)


def test_too_many_pixels_raise_before_any_allocation():
    big = np.broadcast_to(np.float32(0.0), (30000, 30000, 3))  # a view, no memory
    with pytest.raises(InputError, match="at most"):
        segment(big, None, method_cfg("graph"))


def test_integer_and_huge_inputs_do_not_crash():
    ch, truth = scene(9)
    rgb8 = np.clip(ch[..., 3:], 0, 255).astype(np.uint8)
    lab = segment(rgb8, None, method_cfg("graph"))
    assert ari(lab, truth) >= 0.9
    huge = np.full((10, 10, 3), 3e38, np.float32)
    huge[:, 5:] = -3e38
    for m in METHODS:
        lab = segment(huge, None, method_cfg(m))
        assert lab.dtype == np.int32 and np.all(lab >= 0) and is_contiguous(lab)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("shape", [(1, 1), (1, 6), (6, 1), (2, 2), (3, 7)])
def test_tiny_images(method, shape):
    img = np.random.default_rng(0).random(shape + (3,)).astype(np.float32) * 100
    lab = segment(img, None, method_cfg(method, min_size=1))
    assert lab.shape == shape and lab.dtype == np.int32
    assert lab.min() >= 0 and is_contiguous(lab)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    method=st.sampled_from(METHODS),
    invalid_fraction=st.floats(0.0, 1.0),
)
def test_any_input_gives_a_consistent_label_map(seed, method, invalid_fraction):
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 24)), int(rng.integers(1, 24))
    img = (rng.random((h, w, 3)) * rng.choice([1.0, 255.0, 1e6])).astype(np.float32)
    img[rng.random((h, w, 3)) < 0.05] = np.nan
    valid = rng.random((h, w)) >= invalid_fraction
    lab = segment(img, valid, method_cfg(method, min_size=int(rng.integers(1, 10))))
    usable = valid & np.isfinite(img[..., :1] if method == "watershed" else img).all(axis=2)
    assert lab.dtype == np.int32 and lab.shape == (h, w)
    assert np.all((lab >= 0) == usable)
    assert is_contiguous(lab)


def test_benchmark_helper_runs_on_tum(shared_data: Path):
    from cans.agents.bench.segmentation import bench_graph_segmentation, load_tum_xyzrgb

    frames = load_tum_xyzrgb(shared_data / "tum_fr1_rpy", 1)
    stack, valid, rgb = frames[0]
    assert stack.shape == (480, 640, 6) and stack.dtype == np.float32
    # X Y Z from the pinhole model: Z is depth / 5000, X = (u - cx) Z / fx
    raw = cv2.imread(str(sorted((shared_data / "tum_fr1_rpy" / "depth").glob("*.png"))[0]), -1)
    np.testing.assert_allclose(stack[..., 2], raw / 5000.0, rtol=1e-6)
    np.testing.assert_allclose(stack[100, 400, 0], (400 - 318.6) * stack[100, 400, 2] / 517.3)
    np.testing.assert_array_equal(valid, raw > 0)
    r = bench_graph_segmentation(frames)
    assert r["frames"] == 1 and r["shape"] == [480, 640]
    assert r["cans_ms"] > 0 and r["skimage_ms"] > 0 and r["ratio"] > 0
    assert r["cans_labels"] > 1 and r["skimage_labels"] > 1
