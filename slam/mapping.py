"""Map upkeep beyond the buffer cycle: merging duplicate ellipsoids.

A segmenter sometimes splits one object into two segments in some views (two faces of a box,
a highlight), and views from different sides move the observed centroid of the visible surface
by up to half the object's depth; both leave two map features for one object. The thesis saw
the result (60 ellipsoids for fewer than 30 objects, Fig. V.9). :func:`merge_duplicates`
finds, for every confirmed ellipsoid, the others whose centroid lies within ``reach`` times its
largest semi-axis (a box search on x y z through the store's index) and whose mean
chromaticity (CIE u and v, which shading leaves nearly unchanged) is within ``colour_tol``
levels, and merges each such pair into the feature
seen more often: centroid and channel means averaged by observation counts, axes the larger of
the two per axis, counts summed, the other feature removed.
"""

from __future__ import annotations

import numpy as np

from cans.config.errors import InputError

__all__ = ["merge_duplicates"]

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
        xyz = [metrics.index(c) for c in ("x", "y", "z")]
        abc = [metrics.index(c) for c in ("a", "b", "c")]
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
    q = [metrics.index(c) for c in ("qx", "qy", "qz", "qw") if c in metrics]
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
            merged[abc] = np.maximum(vals[k, abc], vals[j, abc])
            if len(q) == 4:
                merged[q] = vals[k, q] if nobs[k] >= nobs[j] else vals[j, q]
                merged[q] /= np.linalg.norm(merged[q])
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
