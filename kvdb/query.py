"""Range queries that return whole rows: the store's search and gather in one call.

:func:`range_rows` is what a query server calls per request (the query agent's path): the
search of thesis equations 4.1-4.4 over the most selective bounded metric, the exact check of
the other bounds, the kind filter and the limit, with the matching rows' columns gathered
straight from their table positions. It checks only what is cheap to check; a caller with
untrusted bounds validates them first (the query message does) or uses
:meth:`cans.kvdb.store.Store.search_rows`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from cans.config.errors import InputError
from cans.kvdb.store import KINDS

__all__ = ["RangeRows", "range_rows"]


class RangeRows(NamedTuple):
    """The rows of a range query, in ascending id order (arrays new, owned by the caller).

    Attributes
    ----------
    ids : numpy.ndarray
        int64 (k,) feature ids.
    kinds : list of str
        ``"ellipsoid"``, ``"prism"`` or ``"area"`` per row.
    values : numpy.ndarray
        float64 (k, m) every metric of each row, in the store's order.
    n_obs : numpy.ndarray
        int64 (k,) observations per feature.
    n_match : int
        How many rows matched (more than k when the limit cut the answer).
    kind_codes : numpy.ndarray
        int8 (k,) the kinds as codes: the index in :data:`cans.kvdb.store.KINDS` (a columnar
        reply sends these, not the names).
    """

    ids: np.ndarray
    kinds: list[str]
    values: np.ndarray
    n_obs: np.ndarray
    n_match: int
    kind_codes: np.ndarray


def range_rows(
    store, lo: np.ndarray, hi: np.ndarray, bounded: np.ndarray, kind_code: int, limit: int
) -> RangeRows:
    """The rows of ``store`` inside the box ``[lo, hi]`` (all metrics), at most ``limit``.

    Parameters
    ----------
    store : Store
        The map.
    lo, hi : numpy.ndarray
        float64 (1, m), C-contiguous, one column per store metric; an open side is ``-inf`` /
        ``+inf`` (never NaN), and ``lo <= hi``.
    bounded : numpy.ndarray
        int64, ascending: the columns with a finite side.
    kind_code : int
        -1 for any kind, else the index of the kind in :data:`cans.kvdb.store.KINDS`.
    limit : int
        Most rows returned (>= 0).

    Raises
    ------
    InputError
        Arrays of the wrong shape or dtype, a negative limit or an unknown kind code.
    """
    m = len(store.metrics)
    for name, a in (("lo", lo), ("hi", hi)):
        if not isinstance(a, np.ndarray) or a.dtype != np.float64 or a.shape != (1, m):
            got = getattr(a, "shape", type(a).__name__), getattr(a, "dtype", None)
            raise InputError(f"{name}: expected float64 (1, {m}), got {got}")
    if not isinstance(bounded, np.ndarray) or bounded.dtype != np.int64 or bounded.ndim != 1:
        raise InputError(f"bounded: expected a 1-D int64 array, got {bounded!r}")
    if not -1 <= int(kind_code) < len(KINDS):
        raise InputError(f"kind_code: expected -1 .. {len(KINDS) - 1}, got {kind_code!r}")
    if int(limit) < 0:
        raise InputError(f"limit: expected >= 0, got {limit!r}")
    sel, ids, kinds, vals, n_obs, n_match = store._query_rows(
        np.ascontiguousarray(lo), np.ascontiguousarray(hi), bounded, int(kind_code), int(limit)
    )
    return RangeRows(ids, kinds, vals, n_obs, int(n_match), store._kinds[sel])
