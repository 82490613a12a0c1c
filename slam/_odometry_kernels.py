"""Compiled kernels of the visual odometry (private; inputs are validated by the caller).

``refine_pose`` is iteratively reweighted Gauss–Newton on SE(3) (left perturbation
``T ← Exp(δ) T``) over a joint cost of reprojection and depth residuals with Huber weights
(Huber 1964; the IRLS form as in Zhang 1997, "Parameter estimation techniques: a tutorial with
application to conic fitting", Image and Vision Computing 15).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _rodrigues(w0: float, w1: float, w2: float) -> np.ndarray:
    R = np.eye(3)
    th = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if th < 1e-12:
        R[0, 1] = -w2
        R[0, 2] = w1
        R[1, 0] = w2
        R[1, 2] = -w0
        R[2, 0] = -w1
        R[2, 1] = w0
        return R
    k0, k1, k2 = w0 / th, w1 / th, w2 / th
    c, s = np.cos(th), np.sin(th)
    v = 1.0 - c
    R[0, 0] = c + k0 * k0 * v
    R[0, 1] = k0 * k1 * v - k2 * s
    R[0, 2] = k0 * k2 * v + k1 * s
    R[1, 0] = k1 * k0 * v + k2 * s
    R[1, 1] = c + k1 * k1 * v
    R[1, 2] = k1 * k2 * v - k0 * s
    R[2, 0] = k2 * k0 * v - k1 * s
    R[2, 1] = k2 * k1 * v + k0 * s
    R[2, 2] = c + k2 * k2 * v
    return R


@njit(cache=True, nogil=True)
def refine_pose(
    T_cw: np.ndarray,
    X: np.ndarray,
    uv: np.ndarray,
    zm: np.ndarray,
    wz: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    pixel_sigma: float,
    huber: float,
    iters: int,
    T_prior: np.ndarray,
    w_prior_r: float,
    w_prior_t: float,
    info: np.ndarray,
) -> np.ndarray:
    """Refine the world-to-camera pose ``T_cw`` (4, 4).

    ``X`` (n, 3) world points, ``uv`` (n, 2) observed pixels, ``zm`` (n,) measured depths
    (ignored where ``wz`` is 0), ``wz`` (n,) depth-residual weights (1/σ_z, times the square
    root of the relative weight). Residuals: ((u, v) − π(T X)) / pixel_sigma and
    (z(T X) − zm) · wz; Huber weight per point on the norm of its residual triple. A motion
    prior adds the rotation vector and the translation of ``T · T_prior`` (``T_prior`` is the
    inverse of the predicted pose, so this is the deviation from it, current camera frame) times ``w_prior_r`` and ``w_prior_t``.

    ``info`` (6, 6) receives the Gauss–Newton information ``Jᵀ W J`` of the point residuals
    alone (no prior) at the last linearisation, in the left perturbation ``(ω, v)`` of
    ``T_cw``: the inverse is the pose covariance when the residuals are unit-variance.
    """
    T = T_cw.copy()
    n = X.shape[0]
    sp = 1.0 / pixel_sigma
    Ju = np.empty(6)
    Jv = np.empty(6)
    Jz = np.empty(6)
    for _ in range(iters):
        A = np.zeros((6, 6))
        g = np.zeros(6)
        bad = False
        for i in range(n):
            x = T[0, 0] * X[i, 0] + T[0, 1] * X[i, 1] + T[0, 2] * X[i, 2] + T[0, 3]
            y = T[1, 0] * X[i, 0] + T[1, 1] * X[i, 1] + T[1, 2] * X[i, 2] + T[1, 3]
            z = T[2, 0] * X[i, 0] + T[2, 1] * X[i, 1] + T[2, 2] * X[i, 2] + T[2, 3]
            if z <= 1e-6:
                bad = True
                break
            iz = 1.0 / z
            ru = (fx * x * iz + cx - uv[i, 0]) * sp
            rv = (fy * y * iz + cy - uv[i, 1]) * sp
            rz = (z - zm[i]) * wz[i]
            e = np.sqrt(ru * ru + rv * rv + rz * rz)
            w = 1.0 if e <= huber else huber / e
            a = fx * iz * sp
            b = fy * iz * sp
            # d r / d Xc rows, then times d Xc / d xi = [-[Xc]x, I] (row g -> [Xc x g, g])
            gu0, gu1, gu2 = a, 0.0, -a * x * iz
            gv0, gv1, gv2 = 0.0, b, -b * y * iz
            gz0, gz1, gz2 = 0.0, 0.0, wz[i]
            # rows of the (3, 6) Jacobian in arrays allocated once per call (same arithmetic)
            Ju[0], Ju[1], Ju[2] = y * gu2 - z * gu1, z * gu0 - x * gu2, x * gu1 - y * gu0
            Ju[3], Ju[4], Ju[5] = gu0, gu1, gu2
            Jv[0], Jv[1], Jv[2] = y * gv2 - z * gv1, z * gv0 - x * gv2, x * gv1 - y * gv0
            Jv[3], Jv[4], Jv[5] = gv0, gv1, gv2
            Jz[0], Jz[1], Jz[2] = y * gz2 - z * gz1, z * gz0 - x * gz2, x * gz1 - y * gz0
            Jz[3], Jz[4], Jz[5] = gz0, gz1, gz2
            for r in range(6):
                g[r] += w * (Ju[r] * ru + Jv[r] * rv + Jz[r] * rz)
                for c in range(r, 6):
                    A[r, c] += w * (Ju[r] * Ju[c] + Jv[r] * Jv[c] + Jz[r] * Jz[c])
        if bad:
            break
        for r in range(6):
            for c in range(6):
                info[r, c] = A[r, c] if c >= r else A[c, r]
        if w_prior_r > 0 or w_prior_t > 0:
            D = T @ T_prior
            # rotation part: small-angle vector of D's rotation, Jacobian ~ identity
            er0 = 0.5 * (D[2, 1] - D[1, 2])
            er1 = 0.5 * (D[0, 2] - D[2, 0])
            er2 = 0.5 * (D[1, 0] - D[0, 1])
            er = np.array([er0, er1, er2])
            t0, t1, t2 = D[0, 3], D[1, 3], D[2, 3]
            wr2 = w_prior_r * w_prior_r
            wt2 = w_prior_t * w_prior_t
            for k in range(3):
                A[k, k] += wr2
                g[k] += wr2 * er[k]
            # translation part: d t / d xi = [-[t]x, I]
            Jt = np.zeros((3, 6))
            Jt[0, 1] = t2
            Jt[0, 2] = -t1
            Jt[1, 0] = -t2
            Jt[1, 2] = t0
            Jt[2, 0] = t1
            Jt[2, 1] = -t0
            Jt[0, 3] = 1.0
            Jt[1, 4] = 1.0
            Jt[2, 5] = 1.0
            tv = np.array([t0, t1, t2])
            for r in range(6):
                for k in range(3):
                    g[r] += wt2 * Jt[k, r] * tv[k]
                for c in range(r, 6):
                    acc = 0.0
                    for k in range(3):
                        acc += Jt[k, r] * Jt[k, c]
                    A[r, c] += wt2 * acc
        for r in range(6):
            A[r, r] += 1e-9
            for c in range(r):
                A[r, c] = A[c, r]
        dx = -np.linalg.solve(A, g)
        if not np.all(np.isfinite(dx)):
            break
        R = _rodrigues(dx[0], dx[1], dx[2])
        E = np.eye(4)
        E[:3, :3] = R
        E[0, 3] = dx[3]
        E[1, 3] = dx[4]
        E[2, 3] = dx[5]
        T = E @ T
        if np.sqrt(np.sum(dx * dx)) < 1e-8:
            break
    return T


@njit(cache=True, nogil=True)
def depth_at(
    depth: np.ndarray, uv: np.ndarray, max_depth: float, check_edges: bool, edge: float
) -> np.ndarray:
    """Depth (m, float64) at the pixels nearest to ``uv`` (n, 2), NaN where outside the image,
    invalid (not finite, <= 0 or beyond ``max_depth``) or, with ``check_edges``, on a depth
    edge: fewer than 20 valid depths in the 5 × 5 neighbourhood (clamped at the border) or a
    spread of them larger than ``edge`` times the depth."""
    h, w = depth.shape
    n = uv.shape[0]
    z = np.full(n, np.nan)
    for i in range(n):
        c = int(np.rint(uv[i, 0]))
        r = int(np.rint(uv[i, 1]))
        if c < 0 or c >= w or r < 0 or r >= h:
            continue
        zi = np.float64(depth[r, c])
        if not (np.isfinite(zi) and zi > 0 and zi <= max_depth):
            continue
        if check_edges:
            cnt = 0
            lo = np.inf
            hi = -np.inf
            for dr in range(-2, 3):
                rr = min(max(r + dr, 0), h - 1)
                for dc in range(-2, 3):
                    cc = min(max(c + dc, 0), w - 1)
                    v = np.float64(depth[rr, cc])
                    if np.isfinite(v) and v > 0:
                        cnt += 1
                        lo = min(lo, v)
                        hi = max(hi, v)
            if cnt < 20 or not (hi - lo <= edge * max(zi, 1e-6)):
                continue
        z[i] = zi
    return z
