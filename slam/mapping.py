"""Map upkeep beyond the buffer cycle: merging duplicate ellipsoids and areas of interest.

:func:`merge_areas` joins stored areas of interest that turned out to be parts of one surface.

A segmenter sometimes splits one object into two segments in some views (two faces of a box,
a highlight), and views from different sides move the observed centroid of the visible surface
by up to half the object's depth; both leave two map features for one object. The thesis saw
the result (60 ellipsoids for fewer than 30 objects, Fig. V.9). :func:`merge_duplicates`
finds, for every confirmed ellipsoid, the others whose centroid lies within ``reach`` times its
largest semi-axis (a box search on x y z through the store's index) and whose mean
chromaticity (CIE u and v, which shading leaves nearly unchanged) is within ``colour_tol``
levels, and merges each such pair into the feature
seen more often: centroid and channel means averaged by observation counts, counts summed, the
other feature removed. The shape is merged in a common frame: the other feature's frame is
turned into the equivalent frame (axes permuted and flipped, :func:`cans.kvdb.geometry.
align_shapes`) closest to the kept one's, each axis becomes the larger of the two along the
same direction, and the orientation is the observation-weighted rotation average (chordal
L2 mean), so the merged quaternion is unit and the extents of different views are not mixed
by rank.
"""

from __future__ import annotations

import numpy as np

from cans.config.errors import InputError
from cans.config.kvdb import KvdbConfig
from cans.config.metrics import AREA_CLASS, AXES, CENTROID, QUAT_XYZW
from cans.kvdb.geometry import (
    align_shapes,
    canonical_shapes,
    matrices_from_quats,
    planes_overlap,
    project_to_rotations,
    quats_from_matrices,
    union_in_plane,
)

__all__ = ["carve_visited", "merge_areas", "merge_duplicates"]

#: Chromaticity metrics compared (CIE u v do not change with shading, unlike R G B and L).
_COLOUR = ("u", "v")


def merge_duplicates(
    store,
    *,
    reach: float = 1.0,
    colour_tol: float = 25.0,
    min_obs: int = 2,
    kind: str = "ellipsoid",
    log: list[tuple[int, int]] | None = None,
) -> int:
    """Merge duplicate features of ``kind`` in ``store`` (module docstring); returns merges.

    Parameters
    ----------
    store : cans.kvdb.store.Store
        Needs metrics ``x y z a b c``; colour metrics are compared when present.
    reach : float
        A feature within ``reach`` × the larger of the two largest semi-axes is a candidate.
    colour_tol : float
        Largest difference of the u and v means, levels (0..255 as OpenCV scales them).
    min_obs : int
        Only features observed at least this often take part.
    log : list, optional
        Receives one ``(removed id, kept id)`` pair per merge (an audit trail: a removed
        feature lives on in the kept one).
    """
    if reach <= 0 or colour_tol < 0 or min_obs < 1:
        raise InputError(
            f"reach > 0, colour_tol >= 0 and min_obs >= 1 expected, got {reach}, {colour_tol}, {min_obs}"
        )
    metrics = list(store.metrics)
    try:
        xyz = [metrics.index(c) for c in CENTROID]
        abc = [metrics.index(c) for c in AXES]
    except ValueError:
        raise InputError(f"store: expected metrics x y z a b c, got {metrics}") from None
    col = [metrics.index(c) for c in _COLOUR if c in metrics]
    if len(store) == 0:
        return 0
    rows = store.rows()
    sel = np.flatnonzero((np.array(rows.kinds) == kind) & (rows.n_obs >= min_obs))
    if len(sel) < 2:
        return 0
    ids = rows.ids[sel]
    vals = rows.values[sel].copy()
    sigs = rows.sigmas[sel]
    nobs = rows.n_obs[sel].astype(float)
    last = rows.last_seen[sel]
    m = len(metrics)
    lo = np.full((len(sel), m), np.nan)
    hi = np.full((len(sel), m), np.nan)
    r = reach * vals[:, abc].max(axis=1)
    lo[:, xyz] = vals[:, xyz] - r[:, None]
    hi[:, xyz] = vals[:, xyz] + r[:, None]
    flat, off = store.search_many_flat(lo, hi)
    # candidate pairs (k, j) of the selected features, and which of them pass the distance and
    # colour tests on the values as they are now; a feature changes only when it absorbs
    # another, so for two unchanged features this pre-test is the test (a margin keeps it
    # conservative against rounding: a pair it calls a pass is tested exactly below)
    owner = np.repeat(np.arange(len(sel)), np.diff(off))
    pos_of = np.searchsorted(ids, flat)  # ids ascending (store.rows order)
    member = (pos_of < len(ids)) & (ids[np.minimum(pos_of, len(ids) - 1)] == flat)
    pk, pj = owner[member], pos_of[member]
    other = pk != pj
    pk, pj = pk[other], pj[other]
    amax = vals[:, abc].max(axis=1)
    dist = np.sqrt(((vals[pj][:, xyz] - vals[pk][:, xyz]) ** 2).sum(axis=1))
    maybe = dist <= reach * np.maximum(amax[pk], amax[pj]) * (1 + 1e-9) + 1e-12
    if col:
        maybe &= np.all(np.abs(vals[pj][:, col] - vals[pk][:, col]) <= colour_tol + 1e-9, axis=1)
    maybe_any = np.zeros(len(sel), bool)
    maybe_any[pk[maybe]] = True
    cand_off = np.searchsorted(pk, np.arange(len(sel) + 1))
    q = [metrics.index(c) for c in QUAT_XYZW if c in metrics]
    rest = [c for c in range(m) if c not in abc]
    gone: set[int] = set()  # local positions removed
    changed: set[int] = set()  # local positions whose values changed (absorbers)
    new_sig: dict[int, np.ndarray] = {}
    into: dict[int, int] = {}  # removed local position -> the one it was merged into
    merges = 0
    # strongest features first: they absorb the others
    for k in np.lexsort((ids, -nobs)).tolist():
        if k in gone:
            continue
        js = pj[cand_off[k] : cand_off[k + 1]].tolist()
        if not maybe_any[k] and k not in changed and not changed.intersection(js):
            continue  # no pair of k can pass: both sides unchanged and the pre-test failed
        for j in js:
            if j in gone:
                continue
            d = np.linalg.norm(vals[j, xyz] - vals[k, xyz])
            if d > reach * max(vals[k, abc].max(), vals[j, abc].max()):
                continue
            if col and np.any(np.abs(vals[j, col] - vals[k, col]) > colour_tol):
                continue
            w = nobs[k] / (nobs[k] + nobs[j])
            merged = vals[k].copy()
            merged[rest] = w * vals[k, rest] + (1 - w) * vals[j, rest]
            if len(q) == 4:
                Rk, Rj = matrices_from_quats(np.stack([vals[k, q], vals[j, q]]))
                Rj, hj, _ = align_shapes(Rk[None], Rj[None], vals[j, abc][None])
                h = np.maximum(vals[k, abc], hj[0])[None]
                Rm = project_to_rotations((w * Rk + (1 - w) * Rj[0])[None])
                h, Rm, _ = canonical_shapes(h, Rm)
                merged[abc] = h[0]
                merged[q] = quats_from_matrices(Rm)[0]
            else:
                merged[abc] = np.maximum(vals[k, abc], vals[j, abc])
            vals[k] = merged
            nobs[k] += nobs[j]
            last[k] = max(last[k], last[j])
            new_sig[k] = np.minimum(sigs[k], sigs[j])
            changed.add(k)
            gone.add(j)
            into[j] = k
            merges += 1
            if log is not None:
                log.append((int(ids[j]), int(ids[k])))
    if merges:
        # the store in one update and one removal: the final state of the pairwise merges
        keep = sorted(changed - gone)
        with store.deferred():  # the indices take both in one step
            if keep:
                store.update(
                    ids[keep],
                    vals[keep],
                    np.array([new_sig[k] for k in keep]),
                    n_obs=nobs[keep].astype(np.int64),
                    last_seen=last[keep],
                )
            g = sorted(gone)  # journaled in the store file with the id each lives on in
            store.remove(ids[g], reason="merge", survivors=ids[[into[j] for j in g]])
    return merges


def merge_areas(
    store, config: KvdbConfig | None = None, *, log: list[tuple[int, int]] | None = None
) -> int:
    """Merge stored areas of interest that are parts of one surface; returns merges.

    Two areas of the same ``area_class`` whose planes agree and whose rectangles overlap
    (:func:`cans.kvdb.geometry.planes_overlap` with ``config.area_max_angle_deg`` and
    ``area_max_offset_m``; rectangles up to ``area_merge_gap_m`` apart) are one surface seen in
    parts that were not yet connected (a floor split by a table in the first views): the one seen more often absorbs the other, its
    rectangle grown to the union of both (:func:`cans.kvdb.geometry.union_in_plane`, in its
    own orientation), the other metrics averaged by observation counts, counts summed; the
    other is removed (journaled as a ``merge``). Repeated until no pair is left, since a grown
    area may reach another.

    Parameters
    ----------
    store : cans.kvdb.store.Store
        Needs metrics ``x y z a b c qx qy qz qw`` and ``area_class``; without them, or
        without two areas, nothing is done.
    config : KvdbConfig, optional
        Default: ``store.config``.
    log : list, optional
        Receives one ``(removed id, kept id)`` pair per merge.
    """
    cfg = config if config is not None else store.config
    if not isinstance(cfg, KvdbConfig):
        raise InputError(f"config: expected KvdbConfig, got {type(cfg).__name__}")
    metrics = list(store.metrics)
    need = [*CENTROID, *AXES, *QUAT_XYZW, AREA_CLASS]
    if any(n not in metrics for n in need) or len(store) == 0:
        return 0
    c, h, q = ([metrics.index(n) for n in names] for names in (CENTROID, AXES, QUAT_XYZW))
    jc = metrics.index(AREA_CLASS)
    rows = store.rows()
    sel = np.flatnonzero(np.array(rows.kinds) == "area")
    if len(sel) < 2:
        return 0
    ids = rows.ids[sel]
    vals = rows.values[sel].copy()
    sigs = rows.sigmas[sel].copy()
    nobs = rows.n_obs[sel].astype(np.int64)
    last = rows.last_seen[sel].copy()
    rest = [j for j in range(len(metrics)) if j not in c + h[:2] + q]
    alive = np.ones(len(sel), bool)
    changed = np.zeros(len(sel), bool)
    into: dict[int, int] = {}
    merges = 0
    while True:
        a, b = np.triu_indices(int(len(sel)), 1)
        pair = alive[a] & alive[b] & (vals[a, jc] == vals[b, jc])
        a, b = a[pair], b[pair]
        if len(a):
            ok = planes_overlap(
                vals[a][:, c], vals[a][:, h], vals[a][:, q], vals[b][:, c], vals[b][:, h],
                vals[b][:, q], cfg.area_max_angle_deg, cfg.area_max_offset_m,
                cfg.area_merge_gap_m,
            )  # fmt: skip
            a, b = a[ok], b[ok]
        if not len(a):
            break
        # the pair with the most observations first; its stronger member absorbs the other
        t = int(np.argmax(nobs[a] + nobs[b]))
        k, j = (
            (a[t], b[t]) if (nobs[a[t]], -ids[a[t]]) >= (nobs[b[t]], -ids[b[t]]) else (b[t], a[t])
        )
        w = nobs[k] / (nobs[k] + nobs[j])
        merged = vals[k].copy()
        merged[rest] = w * vals[k, rest] + (1 - w) * vals[j, rest]
        cen, ext, quat = union_in_plane(
            np.array([0]), vals[[k, j]][:, c], vals[[k, j]][:, h], vals[[k, j]][:, q],
            merged[c][None], vals[k, q][None],
        )  # fmt: skip
        merged[c], merged[h[:2]], merged[q] = cen[0], ext[0], quat[0]
        merged[jc] = vals[k, jc]
        vals[k] = merged
        sigs[k] = np.minimum(sigs[k], sigs[j])
        nobs[k] += nobs[j]
        last[k] = max(last[k], last[j])
        alive[j] = False
        changed[k] = True
        into[j] = k
        merges += 1
        if log is not None:
            log.append((int(ids[j]), int(ids[k])))
    if merges:
        keep = np.flatnonzero(changed & alive)
        gone = np.flatnonzero(~alive)
        root = {}
        for j in gone.tolist():  # the id each removed area lives on in (through chains)
            r = into[j]
            while r in into:
                r = into[r]
            root[j] = r
        with store.deferred():
            if len(keep):
                store.update(ids[keep], vals[keep], sigs[keep], n_obs=nobs[keep],
                             last_seen=last[keep])  # fmt: skip
            store.remove(ids[gone], reason="merge", survivors=ids[[root[j] for j in gone]])
    return merges


def carve_visited(
    store,
    positions_m,
    *,
    radius_m: float = 0.1,
    min_half_m: float = 0.0025,
    log: list[tuple[int, str]] | None = None,
) -> tuple[int, int]:
    """Keep the space the camera has been through out of every feature.

    The camera was at each of ``positions_m``, so a ball of ``radius_m`` about each is free
    space (the camera's own body). A map feature that reaches into such a ball (an estimate
    fused from a wrong association, a patch fitted to stray points) is cut back, the rest of
    its geometry kept:

    * a prism is cut by the plane, perpendicular to one of its axes, that puts the ball just
      outside it: of the six cuts (each axis, either side of the ball) the one keeping the
      most of the box; a box left thinner than ``min_half_m`` along the cut is removed;
    * an ellipsoid is scaled about its centre by ``f = d - r / a_min`` (``d < 1`` the
      normalised radius of the position, ``a_min`` the smallest semi-axis), after which the
      ball lies outside it; below ``f = 0.25`` it is removed.

    Cuts repeat (at most 8 rounds) until no ball meets a feature. The store is changed in one
    update and one removal (:meth:`Store.deferred`); ``log`` receives ``(id, "cut" |
    "removed")`` per feature changed.

    Parameters
    ----------
    store : cans.kvdb.store.Store
        Needs metrics ``x y z a b c qx qy qz qw``.
    positions_m : array_like, shape (n, 3)
        Camera positions, world frame, metres.
    radius_m : float
        Radius of the free ball about each position, metres (>= 0).

    Returns
    -------
    (cut, removed) : tuple of int
    """
    from cans.config.validation import check_array

    pos = check_array(positions_m, "positions_m", shape=(None, 3), finite=True)
    if not (np.isfinite(radius_m) and radius_m >= 0 and min_half_m >= 0):
        raise InputError(f"radius_m and min_half_m: expected >= 0, got {radius_m}, {min_half_m}")
    metrics = list(store.metrics)
    try:
        xyz = [metrics.index(c) for c in ("x", "y", "z")]
        abc = [metrics.index(c) for c in ("a", "b", "c")]
        qc = [metrics.index(c) for c in ("qx", "qy", "qz", "qw")]
    except ValueError:
        raise InputError(f"store: expected metrics x y z a b c qx..qw, got {metrics}") from None
    if len(store) == 0 or len(pos) == 0:
        return 0, 0
    rows = store.rows()
    ids = rows.ids
    vals = rows.values.copy()
    prism = np.array(rows.kinds) == "prism"
    surface = np.array(rows.kinds) == "area"  # areas of interest are not obstacles: not cut
    R = matrices_from_quats(vals[:, qc])
    r = float(radius_m)
    alive = np.ones(len(ids), bool)
    changed = np.zeros(len(ids), bool)
    for _ in range(8):
        c = vals[:, xyz]
        h = vals[:, abc]
        # cheap prefilter: the ball meets the bounding sphere
        reach = np.where(prism, np.linalg.norm(h, axis=1), h.max(axis=1)) + r
        d2 = ((pos[:, None, :] - c[None]) ** 2).sum(axis=2)  # (P, K)
        near = (d2 < reach[None] ** 2) & (alive & ~surface)[None]
        if not near.any():
            break
        hit_any = False
        for k in np.flatnonzero(near.any(axis=0)):
            u = (pos[near[:, k]] - c[k]) @ R[k]  # body coordinates of the nearby positions
            hk = h[k]
            if prism[k]:
                inside = np.all(np.abs(u) < hk + r, axis=1)
            else:
                inside = ((u / np.maximum(hk + r, 1e-12)) ** 2).sum(axis=1) < 1.0
            if not inside.any():
                continue
            hit_any = True
            uk = u[inside][0]  # one position at a time: the loop repeats for the others
            if prism[k]:
                best = None
                for ax in range(3):
                    for side in (-1.0, 1.0):
                        # keep [lo, hi] along ax: the side of the ball away from which the
                        # box is kept
                        lo, hi = -hk[ax], hk[ax]
                        if side < 0:
                            hi = uk[ax] - r  # keep below the ball
                        else:
                            lo = uk[ax] + r  # keep above the ball
                        keep = (hi - lo) / (2 * hk[ax]) if hk[ax] > 0 else 0.0
                        if best is None or keep > best[0]:
                            best = (keep, ax, lo, hi)
                keep, ax, lo, hi = best
                if (hi - lo) / 2 < min_half_m:
                    alive[k] = False
                    continue
                shift = (lo + hi) / 2
                vals[k, xyz] = c[k] + R[k][:, ax] * shift
                half = hk.copy()
                half[ax] = (hi - lo) / 2
                vals[k, abc] = half
            else:
                amin = max(float(hk.min()), 1e-12)
                dn = float(np.sqrt(((uk / np.maximum(hk, 1e-12)) ** 2).sum()))
                f = dn - r / amin
                if f < 0.25:
                    alive[k] = False
                    continue
                vals[k, abc] = hk * f
            changed[k] = True
        if not hit_any:
            break
    # the cut boxes back in canonical form (axes descending, right-handed)
    cut = np.flatnonzero(changed & alive)
    gone = np.flatnonzero(~alive)
    if len(cut):
        h, Rc, _ = canonical_shapes(vals[cut][:, abc], R[cut])
        vals[np.ix_(cut, abc)] = h
        vals[np.ix_(cut, qc)] = quats_from_matrices(Rc)
    if len(cut) or len(gone):
        with store.deferred():
            if len(cut):
                store.update(ids[cut], vals[cut], rows.sigmas[cut])
            if len(gone):
                store.remove(ids[gone])
    if log is not None:
        log.extend((int(ids[k]), "cut") for k in cut)
        log.extend((int(ids[k]), "removed") for k in gone)
    return len(cut), len(gone)
