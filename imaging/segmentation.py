"""Image segmentation of a channel stack into a label map (thesis sections III.B–III.D).

One entry point, :func:`segment`, dispatches on ``SegmentationConfig.method``:

``graph``
    Felzenszwalb & Huttenlocher's graph segmentation on the 4- (default) or 8-connected pixel
    grid (``SegmentationConfig.connectivity``) with the thesis's N-channel differences: the
    weighted absolute difference of eq. 3.17 or the sigmoid difference of eqs. 3.18–3.19
    (parameters from :func:`cans.imaging.sigmoid.solve_sigmoid`).
``kmeans``
    OpenCV's k-means over the normalised channels, then connected components per cluster
    (section III.B.3).
``watershed``
    OpenCV's (Meyer's) marker-controlled watershed on one channel (section III.B.1).
``olt``
    Overlaid thresholding: per-channel thresholds (eq. 3.11), Zhang–Suen thinning, the overlay
    of eq. 3.12, then N-cut region merging (eqs. 3.13–3.14) (section III.B.2).

Every method takes a float32-convertible ``(H, W, C)`` channel stack, an optional ``(H, W)``
boolean valid mask (usually "depth is valid") and the configuration, and returns an int32
``(H, W)`` label map with labels ``0..n-1`` numbered in raster order of first appearance.

Invalid pixels: a pixel is used only where ``valid`` is true **and** every channel the method
reads is finite there (NaN or inf in a channel make that pixel invalid, they never raise). Invalid
pixels are left out of the graph, the clustering, the flooding and the thresholds, get the label
**-1**, and never join a region; the Gaussian pre-smoothing is normalised by the smoothed mask so
that invalid values do not leak into valid pixels. With no valid pixel the result is all -1.
See docs/segmentation.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from cans.config.errors import InputError
from cans.config.imaging import SegmentationConfig
from cans.imaging import _felzenszwalb as _fh
from cans.imaging import _regions
from cans.imaging.sigmoid import SigmoidParams, solve_sigmoid

__all__ = [
    "adjusted_rand_index",
    "segment",
    "zhang_suen_thinning",
]


# ----------------------------------------------------------------------------------------------
# validation

#: Largest image: edge ids ``4 * pixel + direction`` must fit in int32.
_MAX_PIXELS = (2**31 - 1) // 4


def _check_inputs(
    channels: Any, valid: Any, config: Any, channel_names: Sequence[str] | None
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Return the (H, W, C) float32 stack, the (H, W) bool mask and the channel names."""
    if not isinstance(config, SegmentationConfig):
        raise InputError(f"config: expected a SegmentationConfig, got {type(config).__name__}")
    if channels is None:
        raise InputError("channels: expected an (H, W, C) array, got None")
    arr = np.asarray(channels)
    if arr.dtype == object or arr.dtype.kind not in "biuf":
        raise InputError(
            f"channels: expected a real numeric (H, W, C) array, got dtype {arr.dtype}"
        )
    if arr.ndim != 3:
        raise InputError(f"channels: expected shape (H, W, C), got {tuple(arr.shape)}")
    h, w, c = arr.shape
    if h < 1 or w < 1 or c < 1:
        raise InputError(f"channels: expected a non-empty (H, W, C) array, got {tuple(arr.shape)}")
    if h * w > _MAX_PIXELS:
        raise InputError(
            f"channels: expected at most {_MAX_PIXELS} pixels (edge ids are 32-bit), got "
            f"{h} x {w} = {h * w}"
        )
    if channel_names is None:
        names = list(config.channels)
        if c != len(names):
            raise InputError(
                f"channels: expected {len(names)} channels ({', '.join(names)}) as in "
                f"config.channels, got {c}; pass channel_names to select from a larger stack"
            )
    else:
        if isinstance(channel_names, str):
            raise InputError("channel_names: expected a sequence of names, got a string")
        names = [str(n) for n in channel_names]
        if len(names) != c:
            raise InputError(
                f"channel_names: expected {c} names (one per channel), got {len(names)}"
            )
        if len(set(names)) != len(names):
            raise InputError(f"channel_names: names must be unique, got {names}")
    if valid is None:
        mask = np.ones((h, w), dtype=bool)
    else:
        mask = np.asarray(valid)
        if mask.dtype != np.bool_:
            raise InputError(f"valid: expected a bool (H, W) mask, got dtype {mask.dtype}")
        if mask.shape != (h, w):
            raise InputError(f"valid: expected shape ({h}, {w}), got {tuple(mask.shape)}")
    weights = np.asarray(config.weights, dtype=np.float64)
    if not np.all(np.isfinite(weights)) or np.any(weights < 0):
        raise InputError(f"config.weights: expected finite weights >= 0, got {list(weights)}")
    if arr.dtype != np.float32:
        with np.errstate(over="ignore"):
            arr = arr.astype(np.float32)  # float64 beyond float32's range becomes +-inf
    return arr, np.ascontiguousarray(mask, dtype=bool), names


def _select_index(names: list[str], wanted: Sequence[str]) -> np.ndarray:
    idx = []
    for n in wanted:
        if n not in names:
            raise InputError(f"channel {n!r} is not in the stack (channel_names = {names})")
        idx.append(names.index(n))
    return np.asarray(idx, dtype=np.int64)


#: Channel magnitudes are clipped to this so differences, sums and squares stay finite.
_BIG = np.float32(1e18)


def _usable(arr: np.ndarray, idx: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C', H, W) stack of channels ``idx`` with unusable pixels 0, and the usable mask.

    Usable: valid and finite in every selected channel; values are clipped to +-1e18.
    """
    return _regions.prepare_stack(arr, idx, valid, _BIG)


def _smooth(stack: np.ndarray, use: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing of each channel, normalised by the smoothed mask (invalid = 0 input).

    The kernel is scipy's ``gaussian_filter`` kernel (radius ``int(4 sigma + 0.5)``) with
    reflected borders, so on an all-valid image this equals ``gaussian_filter(..., mode="reflect")``.
    """
    if sigma <= 0:
        return stack
    radius = int(4.0 * sigma + 0.5)
    ksize = 2 * radius + 1
    kern = cv2.getGaussianKernel(ksize, sigma, cv2.CV_32F)
    out = np.empty_like(stack)
    for k in range(stack.shape[0]):
        out[k] = cv2.sepFilter2D(stack[k], cv2.CV_32F, kern, kern, borderType=cv2.BORDER_REFLECT)
    if not use.all():
        den = cv2.sepFilter2D(
            use.astype(np.float32), cv2.CV_32F, kern, kern, borderType=cv2.BORDER_REFLECT
        )
        _regions.normalise_smoothed(out, den, use)
    return out


def _empty(shape: tuple[int, int]) -> np.ndarray:
    return np.full(shape, -1, dtype=np.int32)


# ----------------------------------------------------------------------------------------------
# graph (Felzenszwalb-Huttenlocher)


def _sigmoid_arrays(params: Sequence[SigmoidParams | None]) -> tuple[np.ndarray, ...]:
    n = len(params)
    is_sig = np.zeros(n, dtype=np.bool_)
    ln_a = np.zeros(n, dtype=np.float32)
    neg_om = np.zeros(n, dtype=np.float32)
    cs = np.zeros(n, dtype=np.float32)
    czs = np.zeros(n, dtype=np.float32)
    lcs = np.zeros(n, dtype=np.float32)
    for k, p in enumerate(params):
        if p is None:
            continue
        is_sig[k] = True
        # S(d) = C / (1 + P exp(-Omega (d - L/2))) - C Z = C / (1 + exp(ln_a - Omega d)) - C Z
        ln_a[k] = np.log(p.P) + p.Omega * p.L / 2.0
        neg_om[k] = -p.Omega
        cs[k] = p.C
        czs[k] = p.C * p.Z
        lcs[k] = p.L
    return is_sig, ln_a, neg_om, cs, czs, lcs


def _gaussian_taps(sigma: float) -> np.ndarray:
    """scipy's ``gaussian_filter`` kernel (radius ``int(4 sigma + 0.5)``), float32; [1] for 0."""
    if sigma <= 0:
        return np.ones(1, dtype=np.float32)
    radius = int(4.0 * sigma + 0.5)
    return cv2.getGaussianKernel(2 * radius + 1, sigma, cv2.CV_32F).ravel()


def _segment_graph(
    arr: np.ndarray,
    idx: np.ndarray,
    valid: np.ndarray,
    *,
    weights: Sequence[float],
    k: float,
    sigma: float,
    min_size: int,
    sigmoids: Sequence[SigmoidParams | None] | None = None,
    edge_order: str = "quantised",
    connectivity: int = 8,
) -> np.ndarray:
    """Felzenszwalb–Huttenlocher segmentation of a checked stack (for :func:`segment`).

    Parameters
    ----------
    arr : (H, W, C') float32
        Channel stack; channels ``idx`` are used.
    idx : (C,) int64
        The channels used, in the order of ``weights`` and ``sigmoids``.
    valid : (H, W) bool
        Pixels that may take part; those where a used channel is not finite are dropped too.
        The others get label -1 and have no edges.
    weights : sequence of C floats
        ``W_k`` of eqs. 3.17/3.18.
    k : float
        Constant of the threshold function ``tau(C) = k / |C|``, in the units of the edge weight.
    sigma : float
        Gaussian pre-smoothing, pixels (0: none).
    min_size : int
        Components smaller than this are merged along the lightest edges afterwards.
    sigmoids : sequence of SigmoidParams or None, optional
        Per channel: eq. 3.19 applied to ``min(|dM|, L)`` (eq. 3.18), or ``None`` for the
        absolute difference ``|dM|`` (eq. 3.17). Default: all absolute.
    edge_order : {"quantised", "exact"}
        Edges sorted by a 17-bit logarithmic key of the weight (equal keys within 2**-13 of the
        weight keep their generation order) or exactly by the float32 weight.
    connectivity : {8, 4}
        Grid: edges to the right, lower, lower-right and lower-left neighbours (8-connected) or to
        the right and lower ones only (4-connected).

    Returns
    -------
    (H, W) int32
        Labels 0..n-1 in raster order, -1 where a pixel is not usable.

    References
    ----------
    P. F. Felzenszwalb and D. P. Huttenlocher, "Efficient graph-based image segmentation",
    International Journal of Computer Vision 59(2), 167-181, 2004.
    """
    h, w, _ = arr.shape
    c = idx.shape[0]
    params = list(sigmoids) if sigmoids is not None else [None] * c
    is_sig, ln_a, neg_om, cs, czs, lcs = _sigmoid_arrays(params)
    wts = np.asarray(weights, dtype=np.float32)
    work = np.empty((4, h, w), dtype=np.float32)  # also the union-find's work space (16 H W B)
    out = work[: 4 if connectivity == 8 else 2]
    use, _, wmax = _fh.graph_weights(
        np.ascontiguousarray(arr), idx, valid, _BIG, _gaussian_taps(sigma), wts,
        is_sig, ln_a, neg_om, cs, czs, lcs, out,
    )  # fmt: skip
    if edge_order == "exact":
        edges = _fh.sorted_edges(out)
    else:
        if not np.isfinite(wmax):  # a weight overflowed (huge W): scale by the finite ones
            fin = out[np.isfinite(out)]
            wmax = float(fin.max()) if fin.size else 0.0
        edges = _fh.sorted_edges_quantised(out, _fh.quantised_keys_scale(np.float32(wmax)))
    return _fh.fh_segment_work(edges, use, float(k), int(min_size), work)  # out is spent


# ----------------------------------------------------------------------------------------------
# k-means


def _segment_kmeans(
    stack: np.ndarray,
    use: np.ndarray,
    *,
    weights: Sequence[float],
    clusters: int,
    attempts: int,
    max_iterations: int = 20,
    epsilon: float = 1e-3,
    seed: int = 0,
) -> np.ndarray:
    """k-means clustering of the pixels (cv2.kmeans), then 8-connected components per cluster.

    Each channel is normalised over the used pixels to zero mean and unit standard deviation
    (a constant channel is only centred) and scaled by ``sqrt(W_k)``, so the clustering distance
    is ``sum_k W_k (dM_k / sigma_k)^2``. Seeds are random (``cv2.KMEANS_RANDOM_CENTERS``, as in the
    thesis) from OpenCV's RNG seeded with ``seed``; the attempt with the lowest compactness
    (eq. 3.15) wins. Every cluster is then split into its 8-connected components with
    ``cv2.connectedComponents`` so that regions are spatially connected (section III.B.3).

    References
    ----------
    S. Lloyd, "Least squares quantization in PCM", IEEE Trans. Information Theory 28(2), 1982;
    OpenCV ``cv2.kmeans`` and ``cv2.connectedComponents``.
    """
    c, h, w = stack.shape
    n = int(use.sum())
    if n == 0:
        return _empty((h, w))
    data = stack[:, use].T.astype(np.float64)  # (n, C)
    mean = data.mean(axis=0)
    std = data.std(axis=0)
    std[std <= 0] = 1.0
    data = (data - mean) / std * np.sqrt(np.asarray(weights, dtype=np.float64))
    data = np.ascontiguousarray(data, dtype=np.float32)
    kk = max(1, min(int(clusters), n))
    if kk == 1 or not np.any(data.max(axis=0) > data.min(axis=0)):
        cluster = np.zeros(n, dtype=np.int32)
    else:
        cv2.setRNGSeed(int(seed))
        criteria = (
            cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER,
            int(max_iterations),
            float(epsilon),
        )
        _, lab, _ = cv2.kmeans(data, kk, None, criteria, int(attempts), cv2.KMEANS_RANDOM_CENTERS)
        cluster = lab.ravel().astype(np.int32)
    cmap = np.full((h, w), -1, dtype=np.int32)
    cmap[use] = cluster
    out = np.full((h, w), -1, dtype=np.int32)
    offset = 0
    for cl in np.unique(cluster):
        m = (cmap == cl).astype(np.uint8)
        ncomp, comp = cv2.connectedComponents(m, connectivity=8, ltype=cv2.CV_32S)
        sel = comp > 0
        out[sel] = comp[sel] - 1 + offset
        offset += ncomp - 1
    return _regions.relabel_raster(out)


# ----------------------------------------------------------------------------------------------
# watershed


def _to_uint8(img: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Scale the used pixels' range linearly to 0..255 (invalid pixels 0)."""
    vals = img[use].astype(np.float64)
    lo = float(vals.min())
    hi = float(vals.max())
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    out = np.zeros(img.shape, dtype=np.float64)
    out[use] = (vals - lo) * scale
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _segment_watershed(
    stack1: np.ndarray, use: np.ndarray, *, sigma: float, marker_level: float = 0.05
) -> np.ndarray:
    """Marker-controlled watershed (``cv2.watershed``) of one channel.

    The channel is smoothed (``sigma``, mask-normalised), scaled linearly over its valid range to
    8 bits and replicated into the three channels ``cv2.watershed`` needs. Markers are the
    8-connected components of the valid pixels where the gradient magnitude (3x3 Sobel of the
    8-bit image) is at most ``marker_level`` times its largest value (the flat areas); with
    ``marker_level = 0``, or where that finds none, the pixels where the 8-bit gradient equals
    its 3x3 minimum (the local minima and plateaus of the gradient, Meyer's classical markers,
    which over-segment noisy images as the thesis's Figure III.7 shows). OpenCV floods from them; the watershed lines it leaves (-1) and the
    image frame are given the label of the nearest region (breadth-first over 4-neighbours).

    References
    ----------
    F. Meyer, "Topographic distance and watershed lines", Signal Processing 38(1), 113-125, 1994;
    OpenCV ``cv2.watershed``.
    """
    _, h, w = stack1.shape
    if not use.any():
        return _empty((h, w))
    sm = _smooth(stack1, use, sigma)[0]
    img8 = _to_uint8(sm, use)
    gx = cv2.Sobel(img8, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT)
    gy = cv2.Sobel(img8, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT)
    grad = np.sqrt(gx * gx + gy * gy)
    gmax = float(grad.max())
    g8 = (
        np.clip(np.rint(grad * (255.0 / gmax)), 0, 255).astype(np.uint8)
        if gmax > 0
        else np.zeros((h, w), dtype=np.uint8)
    )
    g8[~use] = 255
    seeds = use & (grad <= marker_level * gmax) if marker_level > 0 and gmax > 0 else None
    if seeds is None or not seeds.any():
        seeds = (g8 == cv2.erode(g8, np.ones((3, 3), np.uint8))) & use
    _, markers = cv2.connectedComponents(seeds.astype(np.uint8), connectivity=8)
    markers = markers.astype(np.int32)
    if markers.max() == 0:
        markers[np.argwhere(use)[0][0], np.argwhere(use)[0][1]] = 1
    flooded = cv2.watershed(cv2.merge([img8, img8, img8]), markers.copy())
    lab = np.where(flooded > 0, flooded - 1, -1).astype(np.int32)
    lab[~use] = -1
    lab = _regions.fill_from_neighbours(lab, use)
    return _finish(lab, use)


def _finish(lab: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Give used pixels that are still unlabelled their own connected labels; renumber."""
    left = use & (lab < 0)
    if left.any():
        n, comp = cv2.connectedComponents(left.astype(np.uint8), connectivity=8, ltype=cv2.CV_32S)
        base = int(lab.max()) + 1
        lab = np.where(left, comp - 1 + base, lab).astype(np.int32)
    lab[~use] = -1
    return _regions.relabel_raster(lab)


# ----------------------------------------------------------------------------------------------
# overlaid thresholding (OLT) + N-cut


def zhang_suen_thinning(mask: np.ndarray) -> np.ndarray:
    """Thin a binary (H, W) image to one-pixel-wide 8-connected lines (Zhang & Suen 1984).

    Parameters
    ----------
    mask : (H, W) bool
        Foreground.

    Returns
    -------
    (H, W) bool
        The skeleton (a subset of ``mask``).

    References
    ----------
    T. Y. Zhang and C. Y. Suen, "A fast parallel algorithm for thinning digital patterns",
    Communications of the ACM 27(3), 236-239, 1984.
    """
    m = np.asarray(mask)
    if m.dtype != np.bool_ or m.ndim != 2:
        raise InputError(f"mask: expected a 2-D bool array, got {m.dtype} {tuple(m.shape)}")
    return _regions.zhang_suen(np.ascontiguousarray(m))


def _edge_strength(ch: np.ndarray, use: np.ndarray, mode: str) -> np.ndarray:
    if mode == "magnitude":
        return np.abs(ch)
    gx = cv2.Sobel(ch, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT) / 8.0
    gy = cv2.Sobel(ch, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT) / 8.0
    g = np.hypot(gx, gy)
    # a gradient that reaches across an invalid pixel is not an edge of this channel
    near_invalid = cv2.erode(use.astype(np.uint8), np.ones((3, 3), np.uint8)) == 0
    g[near_invalid] = 0.0
    return g


def _ncut_merge(
    lab: np.ndarray,
    core: np.ndarray,
    stack: np.ndarray,
    weights: np.ndarray,
    threshold: float,
    max_iterations: int,
) -> np.ndarray:
    """Region merging by eqs. 3.13–3.14; returns the label of each initial region after merging."""
    n = int(lab.max()) + 1
    sums, counts = _regions.region_means(lab, core, stack.astype(np.float64), n)
    pairs = _regions.adjacent_pairs(lab)
    parent = np.arange(n)
    cnt = counts.astype(np.float64)
    sm = sums.copy()
    alive_pairs = pairs.copy()
    for _ in range(max_iterations):
        if alive_pairs.shape[0] == 0:
            break
        means = sm / np.maximum(cnt, 1.0)[:, None]
        a = alive_pairs[:, 0]
        b = alive_pairs[:, 1]
        dm = means[a] - means[b]
        e = np.exp(-np.einsum("ij,j,ij->i", dm, weights, dm))  # eq. 3.13, W diagonal
        deg = np.bincount(a, weights=e, minlength=n) + np.bincount(b, weights=e, minlength=n)
        with np.errstate(divide="ignore", invalid="ignore"):
            ncut = np.where(deg[a] > 0, e / deg[a], 0.0) + np.where(deg[b] > 0, e / deg[b], 0.0)
        emax = np.zeros(n)
        np.maximum.at(emax, a, e)
        np.maximum.at(emax, b, e)
        cand = (ncut > threshold) & (e > 0) & (e >= emax[a]) & (e >= emax[b])
        if not cand.any():
            break
        # merge the mutual-best pairs, strongest affinity first, each region once per round
        order = np.lexsort((b[cand], a[cand], -e[cand]))
        ca, cb = a[cand][order], b[cand][order]
        taken = np.zeros(n, dtype=bool)
        merged = False
        for i, j in zip(ca.tolist(), cb.tolist(), strict=True):
            if taken[i] or taken[j]:
                continue
            taken[i] = taken[j] = True
            parent[j] = i
            sm[i] += sm[j]
            cnt[i] += cnt[j]
            sm[j] = 0.0
            cnt[j] = 0.0
            merged = True
        if not merged:
            break
        # flatten (each round only links roots to roots) and rebuild the adjacency
        while True:
            nxt = parent[parent]
            if np.array_equal(nxt, parent):
                break
            parent = nxt
        na = parent[alive_pairs[:, 0]]
        nb = parent[alive_pairs[:, 1]]
        keep = na != nb
        lo = np.minimum(na[keep], nb[keep])
        hi = np.maximum(na[keep], nb[keep])
        alive_pairs = np.unique(np.stack([lo, hi], axis=1), axis=0) if lo.size else lo.reshape(0, 2)
    return parent


def _segment_olt(
    stack: np.ndarray,
    use: np.ndarray,
    *,
    weights: Sequence[float],
    alpha: float,
    threshold: float,
    max_iterations: int,
    sigma: float,
    strength: str = "gradient",
) -> np.ndarray:
    """Overlaid thresholding with N-cut region merging (thesis section III.B.2).

    1. For each channel ``M_k``, an edge strength ``E_k`` (its gradient magnitude, or ``|M_k|``
       for channels that are curvatures already) is thresholded at ``theta = mean + alpha std``
       over the valid pixels (eq. 3.11); pixels above (and above zero) are edge pixels.
    2. Each edge image is thinned to one-pixel lines by Zhang–Suen (the skeleton ``M_s(k)``).
    3. The overlay ``B = prod_k (1 - M_s(k))`` (eq. 3.12, 0 on any skeleton) is the primary
       segmentation: its 4-connected regions of ones; skeleton pixels then join the nearest
       region.
    4. N-cut merging: adjacent regions i, j get the affinity
       ``e(i, j) = exp(-(m_i - m_j) W (m_i - m_j)^T)`` of their channel means (eq. 3.13, W the
       diagonal of ``weights``, means over the non-skeleton pixels) and
       ``Ncut(i, j) = e / sum_j' e(i, j') + e / sum_i' e(i', j)`` (eq. 3.14). A pair merges when
       ``Ncut > threshold``, ``e`` is the largest affinity of i and of j (the thesis's three
       criteria) and ``e > 0``; all such pairs merge at once, the means and affinities are
       updated, and this repeats until nothing merges or ``max_iterations``.

    References
    ----------
    Thesis section III.B.2 (eqs. 3.11–3.14, Table III.1); T. Y. Zhang and C. Y. Suen, CACM 27(3),
    1984; J. Shi and J. Malik, "Normalized cuts and image segmentation", IEEE TPAMI 22(8), 2000.
    """
    c, h, w = stack.shape
    if not use.any():
        return _empty((h, w))
    sm = _smooth(stack, use, sigma)
    skel = np.zeros((h, w), dtype=bool)
    for k in range(c):
        e = _edge_strength(sm[k], use, strength)
        vals = e[use].astype(np.float64)
        theta = vals.mean() + alpha * vals.std()
        floor = 1e-6 * float(vals.max()) if vals.size else 0.0
        edges = use & (e > max(theta, floor)) & (e > 0)
        if edges.any():
            skel |= _regions.zhang_suen(np.ascontiguousarray(edges))
    b = use & ~skel
    if not b.any():
        return _finish(_empty((h, w)), use)
    _, comp = cv2.connectedComponents(b.astype(np.uint8), connectivity=4, ltype=cv2.CV_32S)
    lab = np.where(b, comp - 1, -1).astype(np.int32)
    lab = _regions.fill_from_neighbours(lab, use)
    parent = _ncut_merge(
        lab, b, sm, np.asarray(weights, dtype=np.float64), float(threshold), int(max_iterations)
    )
    merged = np.where(lab >= 0, parent[np.maximum(lab, 0)], -1).astype(np.int32)
    return _finish(merged, use)


# ----------------------------------------------------------------------------------------------
# public entry point


def segment(
    channels: np.ndarray,
    valid: np.ndarray | None,
    config: SegmentationConfig,
    *,
    channel_names: Sequence[str] | None = None,
) -> np.ndarray:
    """Segment a channel stack into regions with the method of ``config.method``.

    Parameters
    ----------
    channels : (H, W, C) array_like, real
        Channel stack (converted to float32): X, Y, Z in metres (camera optical frame), R, G, B
        and L, u, v in 0..255 levels, GIS metrics in their units. Without ``channel_names`` it
        must hold exactly ``config.channels`` in that order.
    valid : (H, W) bool or None
        Pixels to segment (e.g. valid depth); ``None`` means all. Pixels where a used channel is
        NaN or infinite are treated as invalid as well.
    config : SegmentationConfig
        Method and parameters (thesis Table V.1 defaults: graph, sigmoid difference on X Y Z R G
        B, W = 1, k = 1, sigma = 0.5).
    channel_names : sequence of str, optional
        Names of the C channels of ``channels``; the method then picks ``config.channels`` (and
        ``config.watershed_channel``) by name, so a larger stack can be passed.

    Returns
    -------
    (H, W) int32
        Labels ``0..n-1`` (contiguous, numbered in raster order of first appearance) for used
        pixels; **-1** for invalid pixels, which never belong to a region. All -1 when no pixel
        is valid.

    Raises
    ------
    InputError
        Wrong dtype, shape or number of channels; a channel name that is not in the stack;
        negative or non-finite weights; sigmoid levels that admit no solution.

    Notes
    -----
    ``graph`` with ``difference="sigmoid"`` applies eq. 3.19 to ``min(|dM_k|, L_k)`` so that each
    channel contributes ``W_k S_k`` in [0, W_k] (the "ranges from 0 to 1" property the thesis
    asks for; eq. 3.19 itself rises slightly above 1 past L). ``k`` is then in the same units
    (sum of W); with ``difference="absolute"`` it is in channel units (eq. 3.17).

    Examples
    --------
    >>> import numpy as np
    >>> from cans.config.imaging import SegmentationConfig
    >>> img = np.zeros((20, 40, 1), np.float32); img[:, 20:] = 100.0
    >>> cfg = SegmentationConfig(channels=["R"], weights=[1.0], difference="absolute",
    ...                          k=10.0, sigma=0.0, min_size=5)
    >>> labels = segment(img, None, cfg)
    >>> np.unique(labels).tolist(), labels[0, 0], labels[0, 39]
    ([0, 1], np.int32(0), np.int32(1))
    """
    stack, mask, names = _check_inputs(channels, valid, config, channel_names)
    h, w = mask.shape
    method = config.method
    if method == "watershed":
        idx = _select_index(names, [config.watershed_channel])
    else:
        idx = _select_index(names, list(config.channels))
    weights = list(config.weights)
    if method == "graph":
        sigmoids: list[SigmoidParams | None]
        if config.difference == "sigmoid":
            sigmoids = []
            for name in config.channels:
                lv = config.sigmoid[name]
                sigmoids.append(solve_sigmoid(lv.noise, lv.saturation, lv.range_L))
        else:
            sigmoids = [None] * len(config.channels)
        return _segment_graph(
            stack,
            idx,
            mask,
            weights=weights,
            k=config.k,
            sigma=config.sigma,
            min_size=config.min_size,
            sigmoids=sigmoids,
            edge_order=config.edge_order,
            connectivity=config.connectivity,
        )
    sel, use = _usable(stack, idx, mask)
    if not use.any():
        return _empty((h, w))
    if method == "kmeans":
        return _segment_kmeans(
            sel,
            use,
            weights=weights,
            clusters=config.kmeans_clusters,
            attempts=config.kmeans_attempts,
            max_iterations=config.kmeans_max_iterations,
            epsilon=config.kmeans_epsilon,
            seed=config.kmeans_seed,
        )
    if method == "watershed":
        return _segment_watershed(
            sel, use, sigma=config.sigma, marker_level=config.watershed_marker_level
        )
    if method == "olt":
        return _segment_olt(
            sel,
            use,
            weights=weights,
            alpha=config.olt_alpha,
            threshold=config.olt_threshold,
            max_iterations=config.olt_max_iterations,
            sigma=config.sigma,
            strength=config.olt_strength,
        )
    raise InputError(f"config.method: unknown method {method!r}")  # pragma: no cover


# ----------------------------------------------------------------------------------------------
# evaluation helper


def adjusted_rand_index(labels_a: np.ndarray, labels_b: np.ndarray) -> float:
    """Adjusted Rand index of two label maps of the same shape (Hubert & Arabie 1985).

    Computed from the contingency table: ``(sum_ij C(n_ij, 2) - E) / (0.5 (sum_i C(a_i, 2) +
    sum_j C(b_j, 2)) - E)`` with ``E = sum_i C(a_i, 2) sum_j C(b_j, 2) / C(n, 2)``. Every label
    value (including -1) is a cluster. Two single-cluster maps give 1.

    References
    ----------
    L. Hubert and P. Arabie, "Comparing partitions", Journal of Classification 2, 193-218, 1985.
    """
    a = np.asarray(labels_a).ravel()
    b = np.asarray(labels_b).ravel()
    if a.shape != b.shape:
        raise InputError(
            f"labels_b: expected the shape of labels_a {np.shape(labels_a)}, got "
            f"{np.shape(labels_b)}"
        )
    if a.size < 2:
        return 1.0
    _, ai = np.unique(a, return_inverse=True)
    _, bi = np.unique(b, return_inverse=True)
    pair = ai.astype(np.int64) * (int(bi.max()) + 1) + bi
    nij = np.unique(pair, return_counts=True)[1].astype(np.float64)
    ra = np.bincount(ai).astype(np.float64)
    cb = np.bincount(bi).astype(np.float64)

    def c2(x: np.ndarray | float) -> np.ndarray | float:
        return x * (x - 1) / 2.0

    s_ij = float(np.sum(c2(nij)))
    s_a = float(np.sum(c2(ra)))
    s_b = float(np.sum(c2(cb)))
    expected = s_a * s_b / c2(float(a.size))
    max_index = 0.5 * (s_a + s_b)
    if max_index == expected:
        return 1.0
    return (s_ij - expected) / (max_index - expected)
