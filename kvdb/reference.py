"""Building blocks and the brute-force reference of the store, public for benchmarks and tests.

The k-vector store's own code calls its compiled kernels directly; these wrappers validate their
input first, so that a benchmark or a test outside :mod:`cans.kvdb` can time the thesis's
operations one by one (sort of one metric, eq. 4.9's k-vector build) and check answers against a
full scan without importing a private module.
"""

from __future__ import annotations

import numpy as np

from cans.config.validation import check_array
from cans.kvdb import _kernels as K

__all__ = ["build_kvector", "scan_boxes", "sort_metric"]


def sort_metric(values: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sort one metric's ``values`` (n,) float64 carrying ``rows`` (n,) int32 along.

    The store's own sort (a k-vector bucket pass, then per-bucket sorts): ties keep their input
    order. Returns ``(sorted values, rows in that order)``.
    """
    y = check_array(values, "values", shape=(None,), finite=True)
    r = np.ascontiguousarray(rows)
    if r.dtype != np.int32 or r.shape != y.shape:
        raise ValueError(f"rows: expected int32 {y.shape}, got {r.dtype} {r.shape}")
    return K.bucket_sort_pairs(np.ascontiguousarray(y), r)


def build_kvector(sorted_values: np.ndarray, m: float, q: float) -> np.ndarray:
    """The k-vector (thesis eqs. 4.11–4.13) of ascending ``sorted_values`` on the line
    ``z = m i + q``: ``k[i-1] = #{y <= m i + q}``, int32 (n,)."""
    y = check_array(sorted_values, "sorted_values", shape=(None,), finite=True)
    if y.size > 1 and np.any(np.diff(y) < 0):
        raise ValueError("sorted_values: expected ascending values")
    return K.kvector_build(np.ascontiguousarray(y), float(m), float(q))


def scan_boxes(
    values: np.ndarray, lo: np.ndarray, hi: np.ndarray, alive: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Every live row inside each box ``[lo[i], hi[i]]``, by a full scan: the brute-force truth.

    Parameters
    ----------
    values : numpy.ndarray
        (n, m) float64 table.
    lo, hi : numpy.ndarray
        (q, m) float64 box bounds.
    alive : numpy.ndarray, optional
        (n,) bool, the rows that count (all by default).

    Returns
    -------
    flat : numpy.ndarray
        The row numbers inside each box, ascending within a box, boxes one after the other.
    counts : numpy.ndarray
        int64 (q,) rows per box.
    """
    v = check_array(values, "values", shape=(None, None))
    a = check_array(lo, "lo", shape=(None, v.shape[1]))
    b = check_array(hi, "hi", shape=(a.shape[0], v.shape[1]))
    live = np.ones(v.shape[0], np.bool_) if alive is None else np.asarray(alive, dtype=np.bool_)
    if live.shape != (v.shape[0],):
        raise ValueError(f"alive: expected ({v.shape[0]},), got {live.shape}")
    flat, counts = K.scan_many(
        np.ascontiguousarray(v), live, v.shape[0], np.ascontiguousarray(a),
        np.ascontiguousarray(b), np.arange(a.shape[0], dtype=np.int64),
    )  # fmt: skip
    return flat, counts
