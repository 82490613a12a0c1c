"""Place recognition with ellipsoids through a k-vector of pair invariants (issue 14, item 3).

The k-vector was born for star identification (Mortari & Neta 2000): the angular distances of
catalogue star pairs are indexed so that the pairs matching an observed pair's distance come
out of a range search in constant time, and a few consistent pairs identify the stars. Here
the "stars" are map ellipsoids and the invariant is the distance between two centroids, which a
rigid motion keeps; each end also carries its sorted semi-axes and its colour, which a match
must agree with.

Steps (:func:`recognise_place`):

1. :class:`PlaceIndex` lists every pair of map features whose centroids are between
   ``min_pair_m`` and ``max_pair_m`` apart and indexes their distances in a
   :class:`~cans.kvdb.kvector.KVector`.
2. Every pair of query features (a frame's or a submap's, in their own frame) searches the
   range ``d ± (dist_tol_m + dist_tol_rel · d)``; a map pair is a candidate in either
   orientation when both ends agree in axes and colour.
3. Each candidate pair votes for its two correspondences (query → map). Hypotheses: for the
   pair matches in vote order, a third correspondence whose distances to both ends agree
   (a triangle; a near-degenerate one is skipped), and the rigid transform of the three
   (Kabsch / Umeyama without scale).
4. Verification (RANSAC-style scoring over all query features): a query feature is an inlier
   when, moved by the hypothesis, it lies within ``inlier_m`` of a map feature that agrees in
   axes and colour (one-to-one). The best hypothesis is refined on its inliers and accepted
   only if it has at least ``min_inliers`` inliers, an inlier RMS under ``max_rms_m``, and no
   other hypothesis that shares fewer than half of its correspondences scores as well (an
   ambiguous place is no place).

Everything is deterministic (hypotheses in a fixed order, no random draws). No ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from cans.config.errors import InputError
from cans.config.validation import check_array
from cans.kvdb.kvector import KVector

__all__ = [
    "PLACE_METRICS",
    "PlaceIndex",
    "PlaceMatch",
    "PlaceParams",
    "place_arrays",
    "recognise_place",
    "rigid_fit",
]

#: Store metrics a place is recognised by: centroid, semi-axes, CIE L u v colour means.
PLACE_METRICS = ("x", "y", "z", "a", "b", "c", "L", "u", "v")


def place_arrays(kinds, values: np.ndarray, metrics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ellipsoids of metric rows as ``(centroids, axes, colours)`` for :class:`PlaceIndex`
    or :func:`recognise_place`.

    Parameters
    ----------
    kinds : sequence of str
        ``"ellipsoid"`` / ``"prism"`` per row (prisms are left out: not unique, thesis III.A.4).
    values : numpy.ndarray
        (n, m) metric values in the order of ``metrics`` (a store's rows, or a frame's features).
    metrics : sequence of str
        Must contain :data:`PLACE_METRICS`.

    Returns
    -------
    tuple of numpy.ndarray
        (k, 3) each, the ellipsoid rows whose nine place metrics are finite.
    """
    names = list(metrics)
    missing = [n for n in PLACE_METRICS if n not in names]
    if missing:
        raise InputError(f"metrics: place recognition needs {missing}, not in {names}")
    V = check_array(values, "values", shape=(len(kinds), len(names)))
    cols = [names.index(n) for n in PLACE_METRICS]
    sel = np.array([k == "ellipsoid" for k in kinds], bool) & np.all(
        np.isfinite(V[:, cols]), axis=1
    )
    X = V[sel][:, cols]
    return X[:, 0:3].copy(), X[:, 3:6].copy(), X[:, 6:9].copy()


@dataclass(frozen=True)
class PlaceParams:
    """Tolerances and gates of :func:`recognise_place` (lengths in metres).

    Attributes
    ----------
    min_pair_m, max_pair_m : float
        Pairs with centroids closer or farther than this are not indexed / searched.
    dist_tol_m, dist_tol_rel : float
        A pair distance matches within ``dist_tol_m + dist_tol_rel · d``.
    axis_tol_m, axis_tol_rel : float
        Sorted semi-axes agree when every one differs by at most
        ``axis_tol_m + axis_tol_rel · a`` (observed axes are noisy and partial views shrink them).
    colour_tol : float
        Largest Euclidean colour difference (in the units of the colours given).
    inlier_m : float
        A moved query centroid within this of a compatible map centroid is an inlier.
    min_inliers : int
        Fewest inliers of an accepted place.
    max_rms_m : float
        Largest inlier RMS of an accepted place.
    max_hypotheses : int
        Hypotheses tried at most (the vote order puts the likely ones first).
    min_triangle_m : float
        A hypothesis triangle whose shortest height is under this is skipped (degenerate).
    """

    min_pair_m: float = 0.05
    max_pair_m: float = 3.0
    dist_tol_m: float = 0.03
    dist_tol_rel: float = 0.02
    axis_tol_m: float = 0.03
    axis_tol_rel: float = 0.35
    colour_tol: float = 30.0
    inlier_m: float = 0.06
    min_inliers: int = 4
    max_rms_m: float = 0.04
    max_hypotheses: int = 400
    min_triangle_m: float = 0.05


@dataclass(frozen=True)
class PlaceMatch:
    """An accepted place.

    Attributes
    ----------
    T_map_query : numpy.ndarray
        (4, 4) maps query-frame points into the map frame.
    pairs : numpy.ndarray
        int64 (k, 2) inlier correspondences ``(query index, map index)``.
    rms_m : float
        RMS of the inlier centroid residuals after the refinement, metres.
    hypotheses : int
        Hypotheses scored.
    runner_up : int
        Inliers of the best distinct competing hypothesis (0 if none).
    """

    T_map_query: np.ndarray
    pairs: np.ndarray
    rms_m: float
    hypotheses: int
    runner_up: int

    @property
    def inliers(self) -> int:
        """Number of inlier correspondences."""
        return len(self.pairs)


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform ``T`` minimising ``Σ |T src_i − dst_i|²`` (Kabsch 1976 with the
    reflection guard of Umeyama 1991); ``src``, ``dst`` (n, 3), n >= 3."""
    a = check_array(src, "src", shape=(None, 3), finite=True)
    b = check_array(dst, "dst", shape=(len(a), 3), finite=True)
    if len(a) < 3:
        raise InputError(f"rigid_fit: expected at least 3 point pairs, got {len(a)}")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ca).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


def _check_features(centroids, axes, colours, name):
    c = check_array(centroids, f"{name} centroids", shape=(None, 3), finite=True)
    a = check_array(axes, f"{name} axes", shape=(len(c), 3), finite=True)
    k = check_array(colours, f"{name} colours", shape=(len(c), None), finite=True)
    return c, -np.sort(-np.abs(a), axis=1), k


class PlaceIndex:
    """The map side of :func:`recognise_place`: map features and the k-vector of their pairs.

    Parameters
    ----------
    centroids : numpy.ndarray
        (n, 3) map feature centroids, map frame, metres.
    axes : numpy.ndarray
        (n, 3) semi-axis lengths (any order; sorted here), metres.
    colours : numpy.ndarray
        (n, c) colour means (e.g. CIE L u v), compared by Euclidean distance.
    params : PlaceParams, optional
    """

    def __init__(self, centroids, axes, colours, params: PlaceParams | None = None) -> None:
        self.params = p = params or PlaceParams()
        self.centroids, self.axes, self.colours = _check_features(centroids, axes, colours, "map")
        n = len(self.centroids)
        tree = cKDTree(self.centroids) if n else None
        pairs = (
            tree.query_pairs(p.max_pair_m, output_type="ndarray")
            if n > 1
            else np.zeros((0, 2), np.int64)
        )
        pairs = np.sort(pairs, axis=1)
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]  # a fixed order
        d = np.linalg.norm(self.centroids[pairs[:, 0]] - self.centroids[pairs[:, 1]], axis=1)
        keep = d >= p.min_pair_m
        self.pairs = pairs[keep].astype(np.int64)
        self.distances = d[keep]
        self.kvector = KVector(self.distances) if len(self.distances) else None
        self._tree = tree

    def __len__(self) -> int:
        return len(self.centroids)

    def search(self, d: float, tol: float) -> np.ndarray:
        """Indices (into :attr:`pairs`) of map pairs whose distance is within ``d ± tol``."""
        if self.kvector is None:
            return np.zeros(0, np.int64)
        return np.sort(self.kvector.search(d - tol, d + tol)).astype(np.int64)


def _compatible(p: PlaceParams, axq, colq, axm, colm) -> np.ndarray:
    """(len(axq), len(axm)) or broadcast: do the features agree in axes and colour?"""
    tol = p.axis_tol_m + p.axis_tol_rel * np.maximum(axq, axm)
    ok = np.all(np.abs(axq - axm) <= tol, axis=-1)
    return ok & (np.linalg.norm(colq - colm, axis=-1) <= p.colour_tol)


def recognise_place(
    index: PlaceIndex, centroids, axes, colours, params: PlaceParams | None = None
) -> PlaceMatch | None:
    """Find where the query features lie in the map (module docstring), or None.

    Parameters
    ----------
    index : PlaceIndex
        The map.
    centroids, axes, colours : numpy.ndarray
        (m, 3), (m, 3), (m, c) the query features in their own frame (a camera frame or a
        submap's).
    params : PlaceParams, optional
        Default: the index's.

    Returns
    -------
    PlaceMatch or None
        None when no hypothesis passes the gates or the best one is ambiguous.
    """
    p = params or index.params
    qc, qa, qk = _check_features(centroids, axes, colours, "query")
    m = len(qc)
    if m < 3 or len(index) < 3:
        return None
    mc, ma, mk = index.centroids, index.axes, index.colours
    compat = _compatible(p, qa[:, None, :], qk[:, None, :], ma[None, :, :], mk[None, :, :])
    # 2. candidate pair matches, 3. votes
    votes = np.zeros((m, len(mc)), np.int64)
    matches: list[tuple[int, int, int, int]] = []  # (qi, qj, ma, mb): qi -> ma, qj -> mb
    for i in range(m):
        for j in range(i + 1, m):
            d = float(np.linalg.norm(qc[i] - qc[j]))
            if not p.min_pair_m <= d <= p.max_pair_m:
                continue
            cand = index.pairs[index.search(d, p.dist_tol_m + p.dist_tol_rel * d)]
            for a, b in cand:
                if compat[i, a] and compat[j, b]:
                    matches.append((i, j, int(a), int(b)))
                if compat[i, b] and compat[j, a]:
                    matches.append((i, j, int(b), int(a)))
    if not matches:
        return None
    M = np.array(matches, np.int64)
    np.add.at(votes, (M[:, 0], M[:, 2]), 1)
    np.add.at(votes, (M[:, 1], M[:, 3]), 1)
    strength = votes[M[:, 0], M[:, 2]] + votes[M[:, 1], M[:, 3]]
    order = np.lexsort((np.arange(len(M)), -strength))
    corr = np.argwhere(votes > 0)  # (query, map), row-major: a fixed order
    corr = corr[np.lexsort((corr[:, 1], corr[:, 0], -votes[corr[:, 0], corr[:, 1]]))]
    tree = index._tree
    hyps: list[tuple[int, float, np.ndarray, np.ndarray]] = []
    tried = 0
    for t in order:
        if tried >= p.max_hypotheses:
            break
        i, j, a, b = M[t]
        dq_i = np.linalg.norm(qc[corr[:, 0]] - qc[i], axis=1)
        dq_j = np.linalg.norm(qc[corr[:, 0]] - qc[j], axis=1)
        dm_a = np.linalg.norm(mc[corr[:, 1]] - mc[a], axis=1)
        dm_b = np.linalg.norm(mc[corr[:, 1]] - mc[b], axis=1)
        tol_i = p.dist_tol_m + p.dist_tol_rel * dq_i
        tol_j = p.dist_tol_m + p.dist_tol_rel * dq_j
        ok = (
            (corr[:, 0] != i)
            & (corr[:, 0] != j)
            & (corr[:, 1] != a)
            & (corr[:, 1] != b)
            & (np.abs(dq_i - dm_a) <= tol_i)
            & (np.abs(dq_j - dm_b) <= tol_j)
        )
        for k, c in corr[ok][:3]:  # the three best-voted thirds
            tri = qc[[i, j, k]]
            base = np.linalg.norm(tri[1] - tri[0])
            area2 = np.linalg.norm(np.cross(tri[1] - tri[0], tri[2] - tri[0]))
            longest = max(base, np.linalg.norm(tri[2] - tri[0]), np.linalg.norm(tri[2] - tri[1]))
            if area2 / max(longest, 1e-9) < p.min_triangle_m:
                continue
            T = rigid_fit(tri, mc[[a, b, c]])
            tried += 1
            pairs, res = _score(T, qc, tree, compat, p)
            hyps.append((len(pairs), -float(np.sqrt(np.mean(res**2))) if len(res) else 0.0, T,
                         pairs))  # fmt: skip
            if tried >= p.max_hypotheses:
                break
    if not hyps:
        return None
    best = max(range(len(hyps)), key=lambda h: (hyps[h][0], hyps[h][1], -h))
    n_best, _, T_best, pairs = hyps[best]
    if n_best < max(p.min_inliers, 3):
        return None
    # refine on the inliers, re-score once
    T_ref = rigid_fit(qc[pairs[:, 0]], mc[pairs[:, 1]])
    pairs2, res2 = _score(T_ref, qc, tree, compat, p)
    if len(pairs2) >= len(pairs):
        T_best, pairs, res = T_ref, pairs2, res2
    else:
        res = np.linalg.norm(
            qc[pairs[:, 0]] @ T_best[:3, :3].T + T_best[:3, 3] - mc[pairs[:, 1]], axis=1
        )
    rms = float(np.sqrt(np.mean(res**2)))
    if len(pairs) < p.min_inliers or rms > p.max_rms_m:
        return None
    runner = 0
    best_set = {(int(q), int(mi)) for q, mi in pairs}
    for n_h, _, _, pairs_h in hyps:
        # a competitor is another explanation: mostly other correspondences
        shared = sum((int(q), int(mi)) in best_set for q, mi in pairs_h)
        if shared < 0.5 * n_h:
            runner = max(runner, n_h)
    if runner >= len(pairs):
        return None  # ambiguous: another place explains the features as well
    return PlaceMatch(T_best, pairs.astype(np.int64), rms, len(hyps), runner)


def _score(T, qc, tree, compat, p: PlaceParams) -> tuple[np.ndarray, np.ndarray]:
    """Inlier correspondences (one-to-one, nearest first) of hypothesis ``T`` and residuals."""
    moved = qc @ T[:3, :3].T + T[:3, 3]
    cand = tree.query_ball_point(moved, p.inlier_m)
    rows = []
    for q, near in enumerate(cand):
        for mi in near:
            if compat[q, mi]:
                rows.append((float(np.linalg.norm(moved[q] - tree.data[mi])), q, mi))
    rows.sort()
    used_q, used_m, pairs, res = set(), set(), [], []
    for r, q, mi in rows:
        if q in used_q or mi in used_m:
            continue
        used_q.add(q)
        used_m.add(mi)
        pairs.append((q, mi))
        res.append(r)
    return np.array(pairs, np.int64).reshape(-1, 2), np.array(res)
