"""Fusing the shape of a feature (orientation and extents) over several estimates.

A feature's shape is its semi-axes or half extents ``a >= b >= c`` and the rotation whose
columns are those axes (``quat_xyzw``). The store keeps them as metrics, but they cannot be
fused one metric at a time, as the centroid and the colour means are:

* the quaternion elements of two estimates of one rotation are not close numbers: ``q`` and
  ``-q`` are the same rotation, and a box (or an ellipsoid) is the same body in 24 frames,
  its axes permuted and their signs flipped (the signed permutation matrices of determinant
  1). Element-wise averages of such quaternions are not unit (norms of 0.2-0.9 were seen in
  demo maps) and describe a rotation that no estimate had: a wall patch came out turned
  across the room;
* axis ``a`` of one view need not be axis ``a`` of the next (a square patch's two in-plane
  axes swap as the view changes), so extents averaged by rank mix the thickness of one view
  with the width of another.

:func:`fuse_shapes` therefore first expresses every estimate in the frame of its group's
reference estimate (the one of largest weight): it picks, of the 24 equivalent frames of
the estimate, the one closest to the reference (largest ``trace(R_ref^T R P)``) and permutes
the extents and their uncertainties with it. The rotations are then averaged on the
manifold by the weighted chordal L2 mean (the rotation nearest to ``sum w_i R_i`` in the
Frobenius norm, by SVD; Hartley, Trumpf, Dai & Li 2013, "Rotation averaging", IJCV 103), and
each extent by inverse variance along its own axis. The result is put back in canonical form
(extents descending, right-handed frame, ``qw >= 0``). :func:`quat_average` is Markley's
average (Markley, Cheng, Crassidis & Oshman 2007, "Averaging quaternions", JGCD 30), the
principal eigenvector of ``sum w_i q_i q_i^T``, indifferent to the sign of each ``q_i``.
"""

from __future__ import annotations

import itertools

import numpy as np

from cans.config.errors import InputError
from cans.config.validation import check_array

__all__ = [
    "SIGNED_PERMUTATIONS",
    "align_shapes",
    "canonical_shapes",
    "planes_overlap",
    "union_in_plane",
    "fuse_shapes",
    "matrices_from_quats",
    "project_to_rotations",
    "quat_average",
    "quats_from_matrices",
]


def _signed_permutations() -> np.ndarray:
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            P = np.zeros((3, 3))
            for col, (row, sg) in enumerate(zip(perm, signs, strict=True)):
                P[row, col] = sg
            if np.linalg.det(P) > 0:
                out.append(P)
    return np.array(out)


#: (24, 3, 3) the signed permutation matrices of determinant 1: ``R @ P`` is the same box
#: (or ellipsoid) as ``R`` with the extents ``|P|.T @ h``.
SIGNED_PERMUTATIONS = _signed_permutations()
_ABS_PERM = np.abs(SIGNED_PERMUTATIONS)


def matrices_from_quats(quat_xyzw: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotation matrices of (n, 4) quaternions (scalar last; normalised first)."""
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 0, q / np.where(norm > 0, norm, 1.0), [0.0, 0.0, 0.0, 1.0])
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def quats_from_matrices(R: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions (scalar last, ``qw >= 0``) of (n, 3, 3) rotation matrices.

    Shepperd's method, vectorised: per matrix the largest of ``1 + tr``, ``1 + 2 R_ii - tr``
    picks the well-conditioned formula (S. W. Shepperd, "Quaternion from rotation matrix",
    JGCD 1, 1978); about 10 times faster than scipy's ``Rotation.from_matrix`` for the few
    dozen matrices of a database cycle.
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    cand = np.stack([1 + tr, 1 + 2 * R[:, 0, 0] - tr, 1 + 2 * R[:, 1, 1] - tr,
                     1 + 2 * R[:, 2, 2] - tr], axis=1)  # fmt: skip
    k = np.argmax(cand, axis=1)
    r = np.sqrt(np.maximum(cand[np.arange(len(R)), k], 1e-300))
    q = np.empty((len(R), 4))
    d21 = R[:, 2, 1] - R[:, 1, 2]
    d02 = R[:, 0, 2] - R[:, 2, 0]
    d10 = R[:, 1, 0] - R[:, 0, 1]
    s01 = R[:, 0, 1] + R[:, 1, 0]
    s02 = R[:, 0, 2] + R[:, 2, 0]
    s12 = R[:, 1, 2] + R[:, 2, 1]
    for kk, (x, y, z, w) in enumerate(
        (
            (d21, d02, d10, r * r),
            (r * r, s01, s02, d21),
            (s01, r * r, s12, d02),
            (s02, s12, r * r, d10),
        )
    ):
        m = k == kk
        q[m] = np.stack([x[m], y[m], z[m], w[m]], axis=1) / (2 * r[m, None])
    q[q[:, 3] < 0] *= -1.0
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _det(R: np.ndarray) -> np.ndarray:
    """Determinants of (n, 3, 3) matrices (the rule of Sarrus, without numpy's LU per matrix)."""
    return (
        R[:, 0, 0] * (R[:, 1, 1] * R[:, 2, 2] - R[:, 1, 2] * R[:, 2, 1])
        - R[:, 0, 1] * (R[:, 1, 0] * R[:, 2, 2] - R[:, 1, 2] * R[:, 2, 0])
        + R[:, 0, 2] * (R[:, 1, 0] * R[:, 2, 1] - R[:, 1, 1] * R[:, 2, 0])
    )


def quat_average(quat_xyzw, weights=None) -> np.ndarray:
    """Markley's weighted quaternion average: the unit ``q`` maximising ``sum w_i (q . q_i)^2``.

    Parameters
    ----------
    quat_xyzw : array_like, shape (n, 4)
        Quaternions, scalar last (normalised here; the sign of each does not matter).
    weights : array_like, shape (n,), optional
        Non-negative weights (default 1).

    Returns
    -------
    numpy.ndarray
        (4,) unit quaternion with ``qw >= 0``.
    """
    q = check_array(quat_xyzw, "quat_xyzw", shape=(None, 4), finite=True)
    if len(q) == 0:
        raise InputError("quat_xyzw: expected at least one quaternion, got 0")
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if (norm <= 0).any():
        raise InputError("quat_xyzw: expected non-zero quaternions")
    q = q / norm
    w = np.ones(len(q)) if weights is None else check_array(weights, "weights", shape=(len(q),))
    if not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise InputError("weights: expected finite non-negative weights with a positive sum")
    M = (q * w[:, None]).T @ q
    _, vecs = np.linalg.eigh(M)
    out = vecs[:, -1]
    return -out if out[3] < 0 else out


def canonical_shapes(
    half: np.ndarray, R: np.ndarray, sig_half: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Extents descending, frames permuted alike and made right-handed (batched, (n, 3))."""
    order = np.argsort(-half, axis=1, kind="stable")
    half = np.take_along_axis(half, order, axis=1)
    R = np.take_along_axis(R, order[:, None, :], axis=2).copy()
    flip = _det(R) < 0
    R[flip, :, 2] *= -1.0
    if sig_half is not None:
        sig_half = np.take_along_axis(sig_half, order, axis=1)
    return half, R, sig_half


def align_shapes(
    R_ref: np.ndarray, R: np.ndarray, half: np.ndarray, sig_half: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Each shape ``(R[i], half[i])`` in its equivalent frame closest to ``R_ref[i]``.

    Of the 24 frames ``R P`` (``P`` in :data:`SIGNED_PERMUTATIONS`) that describe the same box
    or ellipsoid, the one with the largest ``trace(R_ref^T R P)`` (the smallest chordal
    distance to ``R_ref``) is taken, and the extents (and their uncertainties) are permuted
    with it: the result is the same body, its axis ``j`` the one nearest to axis ``j`` of
    the reference. All arrays batched: (n, 3, 3) and (n, 3).
    """
    M = np.einsum("nji,njk->nik", R_ref, R)  # R_ref^T R
    tr = np.einsum("njk,pkj->np", M, SIGNED_PERMUTATIONS)  # trace(M P) for the 24 P
    best = np.argmax(tr, axis=1)
    A = _ABS_PERM[best]  # aligned axis j is the estimate's axis k where A[k, j] = 1
    ha = np.einsum("nkj,nk->nj", A, half)
    sa = None if sig_half is None else np.einsum("nkj,nk->nj", A, sig_half)
    return R @ SIGNED_PERMUTATIONS[best], ha, sa


def project_to_rotations(S: np.ndarray) -> np.ndarray:
    """The rotation nearest to each (G, 3, 3) matrix in the Frobenius norm (SVD)."""
    U, _, Vt = np.linalg.svd(S)
    d = np.sign(_det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.ones((len(S), 3))
    D[:, 2] = d
    return (U * D[:, None, :]) @ Vt


def fuse_shapes(
    starts: np.ndarray,
    half: np.ndarray,
    sig_half: np.ndarray,
    quat_xyzw: np.ndarray,
    weights: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fuse groups of shape estimates (module docstring).

    Parameters
    ----------
    starts : numpy.ndarray
        (G,) int, first entry of each group; the entries are sorted by group and group ``g``
        ends where ``g + 1`` starts (the last at the end).
    half : numpy.ndarray
        (n, 3) extents (semi-axes or half extents) of every estimate, metres, >= 0.
    sig_half : numpy.ndarray
        (n, 3) their uncertainties (1 sigma, metres, > 0 or they are floored at 1e-12).
    quat_xyzw : numpy.ndarray
        (n, 4) orientations (columns of the matrix: the axes of ``half``), any norm > 0.
    weights : numpy.ndarray
        (n,) rotation weights (> 0), e.g. inverse variances of the orientations.

    Returns
    -------
    half, sig_half : numpy.ndarray
        (G, 3) fused extents (descending) and their uncertainties.
    quat_xyzw : numpy.ndarray
        (G, 4) fused unit orientations, ``qw >= 0``.
    """
    n = len(half)
    starts = np.asarray(starts, dtype=np.int64)
    G = len(starts)
    if n == 0 or G == 0:
        return np.empty((0, 3)), np.empty((0, 3)), np.empty((0, 4))
    group = np.repeat(np.arange(G), np.diff(np.r_[starts, n]))
    w = np.maximum(np.asarray(weights, dtype=np.float64), 1e-300)
    R = matrices_from_quats(quat_xyzw)
    # the reference of each group: its entry of largest weight (the first of equals)
    order = np.lexsort((np.arange(n), -w, group))
    ref = order[starts]
    Ra, ha, sa = align_shapes(R[ref][group], R, half, np.maximum(sig_half, 1e-12))
    S = np.add.reduceat(Ra * w[:, None, None], starts, axis=0)
    Rm = project_to_rotations(S)
    inv = 1.0 / sa**2
    tot = np.add.reduceat(inv, starts, axis=0)
    hm = np.add.reduceat(ha * inv, starts, axis=0) / tot
    sm = 1.0 / np.sqrt(tot)
    hm, Rm, sm = canonical_shapes(hm, Rm, sm)
    return hm, sm, quats_from_matrices(Rm)


def planes_overlap(
    c_a: np.ndarray,
    h_a: np.ndarray,
    q_a: np.ndarray,
    c_b: np.ndarray,
    h_b: np.ndarray,
    q_b: np.ndarray,
    max_angle_deg: float,
    max_offset_m: float,
    gap_m: float = 0.0,
) -> np.ndarray:
    """Whether pairs of planar areas are parts of one surface: normals within
    ``max_angle_deg`` (either sign), each centroid within ``max_offset_m`` of the other's plane,
    and the two rectangles overlapping (or less than ``gap_m`` apart) in the plane.

    An area is a centroid ``c`` (3,), half extents ``h = (a, b, c)`` (its third axis, the
    normal, the thinnest) and an orientation ``q`` (x y z w): the columns of its matrix are the
    two in-plane axes and the normal. Each argument is (k, 3) or (k, 4), one row per pair;
    returns a bool (k,) array. Used by the association and the collapse of areas of interest
    (:mod:`cans.imaging.areas`).
    """
    Ra = matrices_from_quats(q_a)
    Rb = matrices_from_quats(q_b)
    na, nb = Ra[:, :, 2], Rb[:, :, 2]
    cos = np.abs(np.einsum("ij,ij->i", na, nb))
    d = np.asarray(c_a, dtype=np.float64) - np.asarray(c_b, dtype=np.float64)
    off = np.maximum(np.abs(np.einsum("ij,ij->i", d, nb)), np.abs(np.einsum("ij,ij->i", d, na)))
    ok = (cos >= np.cos(np.radians(max_angle_deg))) & (off <= max_offset_m)
    ha = np.asarray(h_a, dtype=np.float64)
    hb = np.asarray(h_b, dtype=np.float64)
    for j in range(2):  # the separating axes of two rectangles: b's in-plane axes, then a's
        for R_ax in (Rb, Ra):
            e = R_ax[:, :, j]
            reach_a = ha[:, 0] * np.abs(np.einsum("ij,ij->i", Ra[:, :, 0], e)) + ha[:, 1] * np.abs(
                np.einsum("ij,ij->i", Ra[:, :, 1], e)
            )
            reach_b = hb[:, 0] * np.abs(np.einsum("ij,ij->i", Rb[:, :, 0], e)) + hb[:, 1] * np.abs(
                np.einsum("ij,ij->i", Rb[:, :, 1], e)
            )
            ok &= np.abs(np.einsum("ij,ij->i", d, e)) <= reach_a + reach_b + gap_m
    return ok


def union_in_plane(
    starts: np.ndarray,
    centroid: np.ndarray,
    half: np.ndarray,
    quat_xyzw: np.ndarray,
    fused_centroid: np.ndarray,
    fused_quat_xyzw: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The in-plane union of groups of planar areas (the parts of one surface seen so far).

    Along a direction ``e`` of the plane a member reaches ``c·e ± s(e)`` with ``s(e) =
    sqrt((a e1·e)² + (b e2·e)²)``, the support of the ellipse inscribed in its rectangle: exact
    along the member's own axes, and short of the rectangle's corners in between (a part's
    rectangle is the box of the part seen, turned with its shape: its corners overhang the
    surface, and a union of corners grows with every view). The union's axes are those of the
    smallest rectangle holding the members' rectangles, over the in-plane axes of the fused
    orientation turned in 1° steps over 90° (the ellipses would favour turned axes); along them
    the ellipse supports give the in-plane centre and half extents. Along the normal the fused
    centroid is kept.

    Parameters
    ----------
    starts : numpy.ndarray
        (G,) first member of each group (members sorted by group).
    centroid, half, quat_xyzw : numpy.ndarray
        (n, 3), (n, 3), (n, 4) the members (half extents ``a b`` in plane, ``c`` thickness).
    fused_centroid, fused_quat_xyzw : numpy.ndarray
        (G, 3), (G, 4) the groups' fused centroids and orientations (normal third).

    Returns
    -------
    centroid, half, quat_xyzw : numpy.ndarray
        (G, 3) centroids, (G, 2) in-plane half extents ``a >= b`` and (G, 4) orientations (the
        in-plane axes swapped, keeping a right-handed frame, where the union is longer along
        the second).
    """
    n = len(centroid)
    starts = np.asarray(starts, dtype=np.int64)
    group = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, n]))
    R = matrices_from_quats(quat_xyzw)
    Rf = matrices_from_quats(fused_quat_xyzw)
    cf = np.asarray(fused_centroid, dtype=np.float64)
    h = np.asarray(half, dtype=np.float64)
    G = len(starts)
    ang = np.radians(np.arange(90.0))
    ca, sa = np.cos(ang), np.sin(ang)
    # each member's centre and own axes in the plane basis of its group
    Rg = Rf[group][:, :, :2]
    cen = np.einsum("ij,ijk->ik", np.asarray(centroid, dtype=np.float64) - cf[group], Rg)
    ax1 = np.einsum("ij,ijk->ik", R[:, :, 0], Rg) * h[:, :1]  # a e1, in the plane basis
    ax2 = np.einsum("ij,ijk->ik", R[:, :, 1], Rg) * h[:, 1:2]
    mid = np.empty((G, 2))
    ext = np.empty((G, 2))
    Rt = Rf.copy()
    for g in range(G):
        m = group == g
        box, ell = [], []
        for du, dv in ((ca, sa), (-sa, ca)):  # the turned axes u and v, (90,) each
            proj = cen[m, None, 0] * du + cen[m, None, 1] * dv  # (k, 90)
            p1 = ax1[m, None, 0] * du + ax1[m, None, 1] * dv
            p2 = ax2[m, None, 0] * du + ax2[m, None, 1] * dv
            s_box = np.abs(p1) + np.abs(p2)  # the rectangles' own supports: the turn
            s_ell = np.hypot(p1, p2)  # the inscribed ellipses': the extents
            box.append((proj + s_box).max(0) - (proj - s_box).min(0))
            ell.append(((proj - s_ell).min(0), (proj + s_ell).max(0)))
        t = int(np.argmin(box[0] * box[1]))
        (lo_u, hi_u), (lo_v, hi_v) = ell
        e1 = ca[t] * Rf[g, :, 0] + sa[t] * Rf[g, :, 1]
        e2 = -sa[t] * Rf[g, :, 0] + ca[t] * Rf[g, :, 1]
        Rt[g, :, 0], Rt[g, :, 1] = e1, e2
        mu, mv = 0.5 * (lo_u[t] + hi_u[t]), 0.5 * (lo_v[t] + hi_v[t])
        mid[g] = (mu, mv)
        ext[g] = (0.5 * (hi_u[t] - lo_u[t]), 0.5 * (hi_v[t] - lo_v[t]))
    Rf = Rt
    c_out = cf + Rf[:, :, 0] * mid[:, :1] + Rf[:, :, 1] * mid[:, 1:2]
    swap = ext[:, 1] > ext[:, 0]
    Rs = Rf.copy()
    Rs[swap, :, 0] = Rf[swap, :, 1]
    Rs[swap, :, 1] = -Rf[swap, :, 0]
    ext[swap] = ext[swap][:, ::-1]
    return c_out, ext, quats_from_matrices(Rs)
