"""The database operations of thesis Figures IV.2-IV.4, as functions over a :class:`Store`.

Figure IV.2 (SLAM & database interface): :func:`define_search_range`, :func:`search`,
:func:`trim` (together: :func:`associate`) and :meth:`Buffer.add` ("add to buffer").
Figure IV.3 (path planning interface): :func:`define_search_range` and :func:`search`.
Figure IV.4 (database utility): :func:`collapse_buffer`, :func:`update_database` and
:func:`add_to_database`, :func:`resort` and :func:`rebuild`; :func:`dbutil_cycle` runs them in
that order and commits.

Search range
    For an observed metric value ``x_j`` with uncertainty ``s_j`` (one standard deviation),
    the database uncertainty ``S_j`` of that metric (``config.uncertainty``, Table V.1) and
    the metric weight ``w_j`` (``config.weights``, default 1), the range is
    ``x_j +- h_j`` with ``h_j = k * sqrt(s_j**2 + S_j**2) / w_j`` and ``k =
    config.search_sigma``: the combined uncertainty of the two estimates, tightened for
    important metrics (large weight) and widened for unimportant ones; ``w_j = 0`` or a
    missing value (NaN) leaves the metric unbounded.

Trim distance
    ``d^2 = sum_j (w_j (x_j - y_j) / sqrt(s_j**2 + S_j**2))**2``: the same weights and
    uncertainties as the search range, so the candidate kept is the one closest in units of
    the range's half widths.

Collapse
    Buffer entries carrying the id of a stored feature are merged per id by the inverse
    variance weighted mean (per metric: ``x = sum(x_i / s_i^2) / sum(1 / s_i^2)``,
    ``s = sum(1 / s_i^2) ** -0.5``), observation counts summed and the last-seen time the
    latest. New entries (id -1) stay separate unless they match each other: in buffer order,
    a new entry joins the first earlier new group of the same kind (and, for areas, the same
    ``area_class``) whose merged estimate lies inside the entry's search range on every
    bounded metric; otherwise it starts a group.

Areas of interest
    An area (kind ``area``) is the part of a surface seen so far. Areas group and fuse only
    with areas of their own ``area_class`` that are parts of the same surface
    (:func:`cans.kvdb.geometry.planes_overlap`: normals within ``config.area_max_angle_deg``,
    planes within ``config.area_max_offset_m``, rectangles overlapping), and the fused area
    spans the union of the parts in its plane (:func:`cans.kvdb.geometry.union_in_plane`);
    its thickness, normal offset, class and channel means fuse as above.

Shapes
    When the metrics hold ``a b c`` and ``qx qy qz qw``, those seven are not fused one by
    one (quaternion elements of one rotation differ in sign and by the box's symmetries, and
    axis ``a`` of one view may be axis ``b`` of the next): in the collapse and in the update
    they come from :func:`cans.kvdb.geometry.fuse_shapes`, every estimate first turned into
    its group's reference frame, rotations averaged on the manifold (chordal L2 mean, unit
    quaternions), extents by inverse variance along the same axis, then sorted again.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cans.config.errors import InputError
from cans.config.kvdb import KvdbConfig
from cans.config.metrics import AREA_CLASS
from cans.config.validation import check_array
from cans.kvdb.geometry import fuse_shapes, planes_overlap, union_in_plane
from cans.kvdb.store import KINDS, Store

__all__ = [
    "Buffer",
    "Collapsed",
    "add_to_database",
    "associate",
    "collapse_buffer",
    "dbutil_cycle",
    "define_search_range",
    "rebuild",
    "resort",
    "search",
    "trim",
    "update_database",
]

_EPS_VAR = 1e-24


def _db_sigma(metrics: Sequence[str], config: KvdbConfig) -> np.ndarray:
    return np.array([config.uncertainty.get(n, config.gis_uncertainty) for n in metrics])


def _weights(metrics: Sequence[str], config: KvdbConfig, weights) -> np.ndarray:
    m = len(metrics)
    if weights is None:
        w = np.array([config.weights.get(n, 1.0) for n in metrics], dtype=float)
    elif isinstance(weights, dict):
        unknown = sorted(set(weights) - set(metrics))
        if unknown:
            raise InputError(f"weights: unknown metrics {unknown} (metrics: {list(metrics)})")
        w = np.array([weights.get(n, 1.0) for n in metrics], dtype=float)
    else:
        w = check_array(weights, "weights", shape=(m,), finite=True)
    if not np.isfinite(w).all() or (w < 0).any():
        raise InputError(f"weights: expected finite weights >= 0, got {w.tolist()}")
    return w


def define_search_range(
    values,
    sigmas,
    metrics: Sequence[str],
    config: KvdbConfig | None = None,
    weights=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Search boxes around observed features (thesis Fig. IV.2 step 2, Fig. IV.3 step 1).

    Parameters
    ----------
    values : array_like, shape (m,) or (n, m)
        Observed metric values (world frame); NaN marks a metric the feature lacks.
    sigmas : array_like, same shape, or None
        Their uncertainties (one standard deviation, >= 0); None counts as 0.
    metrics : sequence of str
        The metric names of the columns.
    config : KvdbConfig, optional
        Database uncertainties, weights and ``search_sigma``.
    weights : dict or array_like (m,), optional
        Metric weights overriding ``config.weights``.

    Returns
    -------
    lo, hi : numpy.ndarray
        Bounds of the same shape as ``values``, NaN where unbounded; the half width is
        ``search_sigma * sqrt(sigma**2 + S**2) / w`` (see the module notes).
    """
    config = config or KvdbConfig()
    m = len(metrics)
    v = check_array(values, "values")
    if v.shape[-1:] != (m,) or v.ndim not in (1, 2):
        raise InputError(f"values: expected shape ({m},) or (n, {m}), got {v.shape}")
    if np.isinf(v).any():
        raise InputError("values: expected finite values or NaN, got infinity")
    s = np.zeros_like(v) if sigmas is None else check_array(sigmas, "sigmas", shape=v.shape)
    if not np.isfinite(s).all() or (s < 0).any():
        raise InputError("sigmas: expected finite uncertainties >= 0")
    w = _weights(metrics, config, weights)
    half = config.search_sigma * np.sqrt(s**2 + _db_sigma(metrics, config) ** 2)
    with np.errstate(divide="ignore"):
        half = np.where(w > 0, half / np.where(w > 0, w, 1.0), np.nan)
    return v - half, v + half


def search(store: Store, lo, hi) -> np.ndarray | list[np.ndarray]:
    """Ids inside one box (``lo, hi`` of shape (m,)) or a list for a batch (q, m)."""
    if np.ndim(lo) == 2:
        return store.search_many(lo, hi)
    return store.search(lo, hi)


def trim(store: Store, values, candidates, sigmas=None, weights=None) -> int | None:
    """The candidate closest to ``values`` (thesis "trim"), or None when there is none.

    The distance is the module's trim distance: weights over the combined uncertainty.
    """
    c = np.asarray(candidates)
    if c.size == 0:
        return None
    m = len(store.metrics)
    v = check_array(values, "values", shape=(m,))
    s = np.zeros(m) if sigmas is None else check_array(sigmas, "sigmas", shape=(m,), finite=True)
    w = _weights(store.metrics, store.config, weights)
    scale = np.sqrt(s**2 + _db_sigma(store.metrics, store.config) ** 2)
    scale = np.where(scale > 0, scale, 1.0)
    return store.nearest(v, w / scale, c)


def associate(store: Store, values, sigmas=None, weights=None) -> np.ndarray:
    """Match observed features to the store: define search range, search, trim.

    Parameters
    ----------
    values, sigmas : array_like, shape (n, m)
        Globalised observed features and their uncertainties.

    Returns
    -------
    numpy.ndarray
        (n,) int64: the matched id per observation, or -1 for a new feature.
    """
    lo, hi = define_search_range(values, sigmas, store.metrics, store.config, weights)
    lo2 = np.atleast_2d(lo)
    hi2 = np.atleast_2d(hi)
    v2 = np.atleast_2d(np.asarray(values, dtype=float))
    s2 = None if sigmas is None else np.atleast_2d(np.asarray(sigmas, dtype=float))
    flat, off = store.search_many_flat(lo2, hi2)
    n = lo2.shape[0]
    s2 = np.zeros_like(v2) if s2 is None else s2
    w = _weights(store.metrics, store.config, weights)
    scale = np.sqrt(s2**2 + _db_sigma(store.metrics, store.config) ** 2)
    scale = np.where(scale > 0, scale, 1.0)
    return store.nearest_many(v2, w / scale, flat, off) if n else np.empty(0, np.int64)


# ============================================================================ buffer


@dataclass(frozen=True)
class Collapsed:
    """A collapsed buffer: one row per distinct feature (id -1: new feature)."""

    ids: np.ndarray
    kinds: tuple[str, ...]
    values: np.ndarray
    sigmas: np.ndarray
    n_obs: np.ndarray
    last_seen: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])


class Buffer:
    """Features waiting for the next database utility cycle (thesis Fig. IV.2 step 4).

    Parameters
    ----------
    metrics : sequence of str
        Metric names of the columns (the store's).
    """

    def __init__(self, metrics: Sequence[str]) -> None:
        self.metrics = tuple(metrics)
        if not self.metrics:
            raise InputError("metrics: expected at least one metric name")
        self.clear()

    def clear(self) -> None:
        """Drop every entry."""
        self._chunks: list[tuple[np.ndarray, ...]] = []
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def add(self, values, sigmas, kinds, ids=None, *, stamp_s=0.0) -> None:
        """Add observed or refined features ("add to buffer").

        Parameters
        ----------
        values, sigmas : array_like, shape (n, m)
            Finite metric values and uncertainties (>= 0).
        kinds : sequence of str or str
        ids : array_like of int, shape (n,), optional
            The matched store id per row, -1 for a new feature (default all new).
        stamp_s : float or array_like (n,)
            Observation time, seconds.
        """
        m = len(self.metrics)
        v = np.asarray(values, dtype=float) if values is not None else None
        if v is not None and v.ndim == 1:
            v = v.reshape(1, -1)
        v = check_array(v, "values", shape=(None, m), finite=True)
        n = v.shape[0]
        s = check_array(sigmas, "sigmas", shape=(n, m), finite=True)
        if (s < 0).any():
            raise InputError("sigmas: expected uncertainties >= 0")
        kl = [kinds] * n if isinstance(kinds, str) else list(kinds)
        if len(kl) != n or any(k not in KINDS for k in kl):
            raise InputError(f"kinds: expected {n} of {KINDS}, got {kl!r}")
        i = np.full(n, -1, dtype=np.int64) if ids is None else np.asarray(ids)
        if i.shape != (n,) or (n and i.dtype.kind not in "iu"):
            raise InputError(f"ids: expected integers of shape ({n},), got {i.dtype} {i.shape}")
        i = i.astype(np.int64)
        if n and i.min() < -1:
            raise InputError(f"ids: expected ids >= 0 or -1 (new), got {int(i.min())}")
        t = np.broadcast_to(np.asarray(stamp_s, dtype=float), (n,)).copy()
        if not np.isfinite(t).all():
            raise InputError("stamp_s: expected finite times")
        k = np.array([KINDS.index(x) for x in kl], dtype=np.int8)
        self._chunks.append((i, k, v, s, t))
        self._n += n

    def add_features(self, features, ids=None, *, stamp_s=0.0) -> None:
        """Add :class:`~cans.imaging.features.Feature` records (already in the world frame).

        Metrics a feature lacks are not allowed here (the store needs every value); the
        uncertainty of a metric missing from ``Feature.sigmas`` is 0 (the database
        uncertainty still applies in ranges and trims).
        """
        feats = list(features)
        v = np.array([f.metric_values(self.metrics) for f in feats]).reshape(len(feats), -1)
        s = np.array(
            [[f.sigmas.get(n, 0.0) for n in self.metrics] for f in feats], dtype=float
        ).reshape(len(feats), -1)
        self.add(v, s, [f.kind for f in feats], ids, stamp_s=stamp_s)

    def arrays(self) -> tuple[np.ndarray, ...]:
        """``(ids, kinds, values, sigmas, stamp_s)`` of every entry, in insertion order."""
        m = len(self.metrics)
        if not self._chunks:
            return (
                np.empty(0, np.int64),
                np.empty(0, np.int8),
                np.empty((0, m)),
                np.empty((0, m)),
                np.empty(0),
            )
        return tuple(np.concatenate([c[j] for c in self._chunks]) for j in range(5))


_AXES = ("a", "b", "c")
_QUAT = ("qx", "qy", "qz", "qw")


def _shape_columns(metrics: Sequence[str]) -> tuple[list[int], list[int]] | None:
    """Columns of ``a b c`` and ``qx qy qz qw`` when the metrics have all seven, else None."""
    names = list(metrics)
    if not all(n in names for n in (*_AXES, *_QUAT)):
        return None
    return [names.index(n) for n in _AXES], [names.index(n) for n in _QUAT]


def _fuse_shape_columns(
    metrics: Sequence[str],
    values: np.ndarray,
    sigmas: np.ndarray,
    starts: np.ndarray,
    out_values: np.ndarray,
    out_sigmas: np.ndarray,
) -> None:
    """Overwrite the shape columns of the fused groups (``out_*``, one row per group) by
    :func:`cans.kvdb.geometry.fuse_shapes` of the entries (``values``, sorted by group, group
    ``g`` from ``starts[g]``): rotations averaged on the manifold, extents in a common frame.

    The per-metric inverse-variance mean of the module notes is kept for every other metric
    (and for the uncertainty of the quaternion elements); the orientation weight of an entry
    is the inverse mean variance of its quaternion elements."""
    cols = _shape_columns(metrics)
    if cols is None or len(starts) == 0:
        return
    ac, qc = cols
    sizes = np.diff(np.r_[starts, len(values)])
    multi = np.flatnonzero(sizes > 1)  # a group of one keeps its shape (already canonical)
    if len(multi) == 0:
        return
    take = np.concatenate([np.arange(starts[g], starts[g] + sizes[g]) for g in multi])
    sub_starts = np.r_[0, np.cumsum(sizes[multi])[:-1]]
    v, s = values[take], sigmas[take]
    wq = 1.0 / np.maximum((s[:, qc] ** 2).mean(axis=1), _EPS_VAR)
    h, sh, q = fuse_shapes(sub_starts, v[:, ac], s[:, ac], v[:, qc], wq)
    out_values[np.ix_(multi, ac)] = h
    out_sigmas[np.ix_(multi, ac)] = sh
    out_values[np.ix_(multi, qc)] = q


_AREA = KINDS.index("area")


def _area_columns(metrics: Sequence[str]) -> tuple[list[int], list[int], list[int]] | None:
    """Columns of ``x y z``, ``a b c`` and ``qx qy qz qw`` (None without all ten)."""
    names = list(metrics)
    need = ("x", "y", "z", *_AXES, *_QUAT)
    if not all(n in names for n in need):
        return None
    col = [names.index(n) for n in need]
    return col[:3], col[3:6], col[6:]


def _overlaps(metrics: Sequence[str], a: np.ndarray, b: np.ndarray, config: KvdbConfig):
    """:func:`cans.kvdb.geometry.planes_overlap` of metric rows ``a`` and ``b`` (k, m)."""
    cols = _area_columns(metrics)
    if cols is None:
        return np.ones(len(a), bool)
    c, h, q = cols
    return planes_overlap(
        a[:, c], a[:, h], a[:, q], b[:, c], b[:, h], b[:, q],
        config.area_max_angle_deg, config.area_max_offset_m,
    )  # fmt: skip


def _union_area_columns(
    metrics: Sequence[str],
    values: np.ndarray,
    starts: np.ndarray,
    group_kinds: np.ndarray,
    out_values: np.ndarray,
) -> None:
    """Areas of interest are the parts of a surface seen so far: the fused area of a group of
    area estimates (``values`` sorted by group) spans their union in its plane
    (:func:`cans.kvdb.geometry.union_in_plane`), not their mean extent. Overwrites the
    centroid, ``a``, ``b`` and the orientation of the area groups of ``out_values``."""
    cols = _area_columns(metrics)
    sel = np.flatnonzero(np.asarray(group_kinds) == _AREA)
    if cols is None or len(sel) == 0:
        return
    c, h, q = cols
    sizes = np.diff(np.r_[starts, len(values)])
    take = np.concatenate([np.arange(starts[g], starts[g] + sizes[g]) for g in sel])
    sub_starts = np.r_[0, np.cumsum(sizes[sel])[:-1]]
    v = values[take]
    cen, ext, quat = union_in_plane(
        sub_starts, v[:, c], v[:, h], v[:, q], out_values[np.ix_(sel, c)],
        out_values[np.ix_(sel, q)],
    )  # fmt: skip
    out_values[np.ix_(sel, c)] = cen
    out_values[np.ix_(sel, h[:2])] = ext
    out_values[np.ix_(sel, q)] = quat


def _exact_class(metrics: Sequence[str], values: np.ndarray) -> None:
    """Round the ``area_class`` column in place: the fused code of entries of one class is
    that code up to the last bit of the weighted mean, and codes are compared exactly."""
    if AREA_CLASS in metrics:
        j = list(metrics).index(AREA_CLASS)
        values[:, j] = np.round(values[:, j])


def _fuse(values: np.ndarray, sigmas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    inv = 1.0 / np.maximum(sigmas**2, _EPS_VAR)
    tot = inv.sum(axis=0)
    return (values * inv).sum(axis=0) / tot, 1.0 / np.sqrt(tot)


def collapse_buffer(buffer: Buffer, config: KvdbConfig | None = None, weights=None) -> Collapsed:
    """Merge the buffer's duplicate entries (thesis Fig. IV.4 step 1); see the module notes."""
    config = config or KvdbConfig()
    ids, kinds, values, sigmas, stamps = buffer.arrays()
    m = len(buffer.metrics)
    inv = 1.0 / np.maximum(sigmas**2, _EPS_VAR)
    # entries of stored features: one group per id (vectorised inverse-variance sums)
    known = np.flatnonzero(ids >= 0)
    order = known[np.argsort(ids[known], kind="stable")]
    kid = ids[order]
    starts = np.flatnonzero(np.r_[True, kid[1:] != kid[:-1]]) if kid.size else np.empty(0, int)
    if kid.size:
        tot = np.add.reduceat(inv[order], starts, axis=0)
        k_values = np.add.reduceat(values[order] * inv[order], starts, axis=0) / tot
        k_sigmas = 1.0 / np.sqrt(tot)
        k_n = np.diff(np.r_[starts, kid.size])
        k_t = np.maximum.reduceat(stamps[order], starts)
        k_kind = kinds[order][np.r_[starts[1:], kid.size] - 1]  # the latest entry's kind
        _fuse_shape_columns(
            buffer.metrics, values[order], sigmas[order], starts, k_values, k_sigmas
        )
        _union_area_columns(buffer.metrics, values[order], starts, k_kind, k_values)
        _exact_class(buffer.metrics, k_values)
    else:
        k_values = k_sigmas = np.empty((0, m))
        k_n = np.empty(0, np.int64)
        k_t = np.empty(0)
        k_kind = np.empty(0, np.int8)
    # new features: greedy grouping in buffer order
    new = np.flatnonzero(ids < 0)
    g_members: list[list[int]] = []
    g_val = np.empty((len(new), m))
    g_sig = np.empty((len(new), m))
    g_kind = np.empty(len(new), np.int8)
    if new.size:
        lo, hi = define_search_range(values[new], sigmas[new], buffer.metrics, config, weights)
        lo = np.where(np.isnan(lo), -np.inf, lo)
        hi = np.where(np.isnan(hi), np.inf, hi)
    # areas of different classes never group, whatever the search range (NaN: no class)
    jc = list(buffer.metrics).index(AREA_CLASS) if AREA_CLASS in buffer.metrics else -1
    for t, i in enumerate(new):
        ng = len(g_members)
        same = g_kind[:ng] == kinds[i]
        if jc >= 0:
            same &= g_val[:ng, jc] == values[i, jc]
        hit = np.flatnonzero(
            same & np.all(g_val[:ng] >= lo[t], axis=1) & np.all(g_val[:ng] <= hi[t], axis=1)
        )
        if kinds[i] == _AREA and hit.size:  # parts of one surface only
            rep = np.repeat(values[i : i + 1], hit.size, axis=0)
            hit = hit[_overlaps(buffer.metrics, rep, g_val[hit], config)]
        if hit.size:
            g = int(hit[0])
            g_members[g].append(int(i))
            g_val[g], g_sig[g] = _fuse(values[g_members[g]], sigmas[g_members[g]])
            _exact_class(buffer.metrics, g_val[g : g + 1])
        else:
            g_members.append([int(i)])
            g_val[ng] = values[i]
            g_sig[ng] = sigmas[i]
            g_kind[ng] = kinds[i]
    ng = len(g_members)
    if ng:
        # the grouping above compares per-metric means; the groups' shapes are fused properly
        members = np.concatenate([np.asarray(g, dtype=np.int64) for g in g_members])
        g_starts = np.cumsum([0] + [len(g) for g in g_members[:-1]])
        _fuse_shape_columns(
            buffer.metrics, values[members], sigmas[members], g_starts, g_val[:ng], g_sig[:ng]
        )
        _union_area_columns(buffer.metrics, values[members], g_starts, g_kind[:ng], g_val[:ng])
    return Collapsed(
        ids=np.concatenate([kid[starts] if kid.size else np.empty(0, np.int64),
                            np.full(ng, -1, np.int64)]).astype(np.int64),
        kinds=tuple(KINDS[k] for k in np.concatenate([k_kind, g_kind[:ng]])),
        values=np.vstack([k_values, g_val[:ng]]),
        sigmas=np.vstack([k_sigmas, g_sig[:ng]]),
        n_obs=np.concatenate([k_n, [len(g) for g in g_members]]).astype(np.int64),
        last_seen=np.concatenate([k_t, [float(stamps[g].max()) for g in g_members]]),
    )  # fmt: skip


def update_database(store: Store, collapsed: Collapsed, *, fuse: bool = True) -> np.ndarray:
    """Update the stored features the collapsed buffer matched (thesis Fig. IV.4 step 2).

    With ``fuse`` the stored estimate and the buffer's are merged by inverse variance
    (counts added, latest time kept); otherwise the buffer's estimate replaces the stored one.
    Returns the ids updated; ids no longer in the store are skipped (see
    :func:`dbutil_cycle`, which adds them back as new features).
    """
    sel = np.flatnonzero(collapsed.ids >= 0)
    if sel.size == 0:
        return np.empty(0, np.int64)
    present = np.isin(collapsed.ids[sel], store.ids())
    sel = sel[present]
    ids = collapsed.ids[sel]
    if ids.size == 0:
        return ids
    old = store.get(ids)
    v = collapsed.values[sel]
    s = collapsed.sigmas[sel]
    if fuse:
        inv_o = 1.0 / np.maximum(old.sigmas**2, _EPS_VAR)
        inv_n = 1.0 / np.maximum(s**2, _EPS_VAR)
        fused_v = (old.values * inv_o + v * inv_n) / (inv_o + inv_n)
        fused_s = 1.0 / np.sqrt(inv_o + inv_n)
        # shapes: the stored estimate and the buffer's as a group of two (stored first)
        pair_v = np.stack([old.values, v], axis=1).reshape(-1, v.shape[1])
        pair_s = np.stack([old.sigmas, s], axis=1).reshape(-1, s.shape[1])
        starts = np.arange(0, len(pair_v), 2)
        _fuse_shape_columns(store.metrics, pair_v, pair_s, starts, fused_v, fused_s)
        codes = np.array([KINDS.index(k) for k in old.kinds], dtype=np.int8)
        _union_area_columns(store.metrics, pair_v, starts, codes, fused_v)
        _exact_class(store.metrics, fused_v)
        v, s = fused_v, fused_s
    store.update(
        ids,
        v,
        s,
        n_obs=old.n_obs + collapsed.n_obs[sel],
        last_seen=np.maximum(old.last_seen, collapsed.last_seen[sel]),
    )
    return ids


def add_to_database(store: Store, collapsed: Collapsed, rows=None) -> np.ndarray:
    """Add the collapsed buffer's new features (id -1), or ``rows`` of it; returns new ids."""
    sel = np.flatnonzero(collapsed.ids < 0) if rows is None else np.asarray(rows, dtype=np.int64)
    if sel.size == 0:
        return np.empty(0, np.int64)
    return store.add(
        collapsed.values[sel],
        collapsed.sigmas[sel],
        [collapsed.kinds[i] for i in sel],
        n_obs=collapsed.n_obs[sel],
        last_seen=collapsed.last_seen[sel],
    )


def resort(store: Store) -> list[str]:
    """Fold the dynamic parts whose allowance passed the threshold (Fig. IV.4 step 3)."""
    return store.resort()


def rebuild(store: Store) -> None:
    """Static sort and build of every index (Fig. IV.4 step 4)."""
    store.rebuild()


def dbutil_cycle(store: Store, buffer: Buffer, *, fuse: bool = True, weights=None) -> dict:
    """One database utility cycle (Fig. IV.4): collapse, update, add, re-sort, commit.

    The indices take the cycle's updates and additions together (:meth:`Store.deferred`).

    The buffer is emptied. Matched ids that were removed meanwhile are added as new
    features. Returns ``{"collapsed", "updated", "added", "resorted", "committed"}``
    (counts, and the names of the indices re-sorted).
    """
    if tuple(buffer.metrics) != tuple(store.metrics):
        raise InputError(
            f"buffer metrics {list(buffer.metrics)} differ from store metrics {list(store.metrics)}"
        )
    col = collapse_buffer(buffer, store.config, weights)
    # the table takes the updates and the additions first, then every index the whole batch
    # in one step (Store.deferred): one static build or one dynamic insert per index
    with store.deferred():
        updated = update_database(store, col, fuse=fuse)
        new_rows = np.flatnonzero((col.ids < 0) | ((col.ids >= 0) & ~np.isin(col.ids, updated)))
        added = add_to_database(store, col, new_rows)
    buffer.clear()
    resorted = resort(store)
    committed = store.commit() if store.config.commit_every_cycle else 0
    return {
        "collapsed": len(col),
        "updated": int(updated.size),
        "added": int(added.size),
        "resorted": resorted,
        "committed": committed,
        "new_ids": added,
    }
