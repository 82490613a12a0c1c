"""Private numba kernels of the synthetic scene generator (:mod:`cans.imaging.sources.synthetic`).

Two passes per frame:

1. :func:`cast` intersects one ray per pixel centre with the room (an axis-aligned box seen from
   inside) and with every primitive (oriented boxes and ellipsoids) whose bounding sphere reaches
   the image. A primitive is only tested inside the image rectangle of its bounding sphere and
   of the eight corners of its box (an ellipsoid's bounding box), and not where something nearer
   than its nearest corner was already hit, so small objects cost a few thousand ray tests each. The ray of pixel (u, v) in the
   camera optical frame is d = ((u - cx)/fx, (v - cy)/fy, 1), so the ray parameter t of a hit is
   its depth along the optical axis.
2. :func:`shade` turns the winning hit of every pixel into a colour (procedural texture of the
   surface times Lambertian shading from a fixed point light) and the cosine of the incidence
   angle (used by the noise model), and copies out the labels and the float32 depth.

Then :func:`depth_noise` and :func:`colour_quantise` apply the noise model in one pass each,
with exactly the float arithmetic of the numpy expressions of :mod:`cans.imaging.sources.synthetic` (so
the same values). Every kernel releases the GIL (``nogil``).

Ray-box intersection is the slab method (Kay & Kajiya 1986); a ray meets an ellipsoid where the
ray, mapped into the ellipsoid's frame and divided by its semi-axes, meets the unit sphere.
Everything here trusts its caller (shapes, dtypes, finiteness): the public module validates.
"""

from __future__ import annotations

import numpy as np
from numba import njit

KIND_BOX = 1
KIND_ELLIPSOID = 2

MAT_FLOOR = 0
MAT_WALL = 1
MAT_CEILING = 2
MAT_WOOD = 3
MAT_OBJECT = 4

_T_MIN = 1e-4  # nearest accepted hit along the ray (depth, metres)
_MASK32 = 0xFFFFFFFF


@njit(cache=True, nogil=True, inline="always")
def _hash01(ix, iy, iz, seed):
    """Integer lattice hash -> float in [0, 1); pure integer arithmetic, deterministic."""
    h = (ix * 374761393 + iy * 668265263 + iz * 1274126177 + seed * 1597334677) & _MASK32
    h = ((h ^ (h >> 13)) * 1103515245) & _MASK32
    h = ((h ^ (h >> 16)) * 747796405) & _MASK32
    h = h ^ (h >> 15)
    return h / 4294967296.0


@njit(cache=True, nogil=True, inline="always")
def _smooth(t):
    return t * t * (3.0 - 2.0 * t)


@njit(cache=True, nogil=True, inline="always")
def _noise2(x, y, seed):
    """Bilinear value noise on the unit lattice, values in [0, 1)."""
    fx = np.floor(x)
    fy = np.floor(y)
    ix = np.int64(fx)
    iy = np.int64(fy)
    sx = _smooth(x - fx)
    sy = _smooth(y - fy)
    a = _hash01(ix, iy, 0, seed)
    b = _hash01(ix + 1, iy, 0, seed)
    c = _hash01(ix, iy + 1, 0, seed)
    d = _hash01(ix + 1, iy + 1, 0, seed)
    return (a + (b - a) * sx) + ((c + (d - c) * sx) - (a + (b - a) * sx)) * sy


@njit(cache=True, nogil=True, inline="always")
def _noise3(x, y, z, seed):
    """Trilinear value noise on the unit lattice, values in [0, 1)."""
    fx = np.floor(x)
    fy = np.floor(y)
    fz = np.floor(z)
    ix = np.int64(fx)
    iy = np.int64(fy)
    iz = np.int64(fz)
    sx = _smooth(x - fx)
    sy = _smooth(y - fy)
    sz = _smooth(z - fz)
    out = 0.0
    for dz in range(2):
        wz = sz if dz else 1.0 - sz
        for dy in range(2):
            wy = sy if dy else 1.0 - sy
            for dx in range(2):
                wx = sx if dx else 1.0 - sx
                out += wx * wy * wz * _hash01(ix + dx, iy + dy, iz + dz, seed)
    return out


@njit(cache=True, nogil=True)
def _ray_coords(width, height, fx, fy, cx, cy):
    """Normalised image coordinates (u - cx) / fx of every column and (v - cy) / fy of every row."""
    xs = np.empty(width)
    for u in range(width):
        xs[u] = (u - cx) / fx
    ys = np.empty(height)
    for v in range(height):
        ys[v] = (v - cy) / fy
    return xs, ys


@njit(cache=True, nogil=True, error_model="numpy")
def cast(
    width,
    height,
    fx,
    fy,
    cx,
    cy,
    R_wc,
    cam,
    room_lo,
    room_hi,
    kinds,
    centres,
    rots,
    halves,
    radii,
    depth,
    prim,
    face,
):
    """Fill ``depth`` (H, W) float64, ``prim`` (H, W) int32 and ``face`` (H, W) int8 in place.

    ``prim`` is the index of the primitive hit (-1 for the room), ``face`` the room face
    (2*axis + side) or the box face hit (same coding; 0 for ellipsoids).
    """
    xs, ys = _ray_coords(width, height, fx, fy, cx, cy)
    # The room: the exit point of the ray from an axis-aligned box holding the camera.
    for v in range(height):
        yc = ys[v]
        for u in range(width):
            xc = xs[u]
            best = np.inf
            fbest = 0
            for a in range(3):
                da = R_wc[a, 0] * xc + R_wc[a, 1] * yc + R_wc[a, 2]
                if da > 1e-12:
                    t = (room_hi[a] - cam[a]) / da
                    f = 2 * a + 1
                elif da < -1e-12:
                    t = (room_lo[a] - cam[a]) / da
                    f = 2 * a
                else:
                    continue
                if t < best:
                    best = t
                    fbest = f
            depth[v, u] = best
            prim[v, u] = -1
            face[v, u] = fbest

    n = kinds.shape[0]
    for i in range(n):
        # Bounding sphere in the camera frame: pc = R_wc^T (centre - cam).
        pc0 = 0.0
        pc1 = 0.0
        pc2 = 0.0
        for a in range(3):
            w = centres[i, a] - cam[a]
            pc0 += R_wc[a, 0] * w
            pc1 += R_wc[a, 1] * w
            pc2 += R_wc[a, 2] * w
        r = radii[i]
        if pc2 + r <= _T_MIN:
            continue  # entirely behind the camera
        if pc2 - r <= 1e-3:
            u0, u1, v0, v1 = 0, width - 1, 0, height - 1
        else:
            z_near = pc2 - r
            z_far = pc2 + r
            x_lo = min((pc0 - r) / z_near, (pc0 - r) / z_far)
            x_hi = max((pc0 + r) / z_near, (pc0 + r) / z_far)
            y_lo = min((pc1 - r) / z_near, (pc1 - r) / z_far)
            y_hi = max((pc1 + r) / z_near, (pc1 + r) / z_far)
            u0 = max(0, int(np.floor(fx * x_lo + cx)))
            u1 = min(width - 1, int(np.ceil(fx * x_hi + cx)))
            v0 = max(0, int(np.floor(fy * y_lo + cy)))
            v1 = min(height - 1, int(np.ceil(fy * y_hi + cy)))
            if u0 > u1 or v0 > v1:
                continue
        # Tighter: the image rectangle of the eight corners of the primitive's oriented box (its
        # projection is their convex hull when all are in front), widened by a pixel; and the
        # nearest depth any hit can have (a hit is inside that box, whose z is least at a corner).
        z_lo = -np.inf
        zc_min = np.inf
        xmin = np.inf
        xmax = -np.inf
        ymin = np.inf
        ymax = -np.inf
        for corner in range(8):
            q0 = pc0
            q1 = pc1
            q2 = pc2
            for k in range(3):
                sk = halves[i, k] if (corner >> k) & 1 else -halves[i, k]
                for a in range(3):
                    e = rots[i, a, k] * sk
                    q0 += R_wc[a, 0] * e
                    q1 += R_wc[a, 1] * e
                    q2 += R_wc[a, 2] * e
            zc_min = min(zc_min, q2)
            if q2 > 1e-3:
                xmin = min(xmin, q0 / q2)
                xmax = max(xmax, q0 / q2)
                ymin = min(ymin, q1 / q2)
                ymax = max(ymax, q1 / q2)
        if zc_min > 1e-3:
            z_lo = zc_min - 1e-6
            u0 = max(u0, int(np.floor(fx * xmin + cx)) - 1)
            u1 = min(u1, int(np.ceil(fx * xmax + cx)) + 1)
            v0 = max(v0, int(np.floor(fy * ymin + cy)) - 1)
            v1 = min(v1, int(np.ceil(fy * ymax + cy)) + 1)
            if u0 > u1 or v0 > v1:
                continue
        # Camera -> object-local rotation A = R_o^T R_wc and the camera centre in local frame.
        A = np.empty((3, 3))
        ol = np.empty(3)
        for r_ in range(3):
            s = 0.0
            for a in range(3):
                s += rots[i, a, r_] * (cam[a] - centres[i, a])
            ol[r_] = s
            for c_ in range(3):
                s = 0.0
                for a in range(3):
                    s += rots[i, a, r_] * R_wc[a, c_]
                A[r_, c_] = s
        if kinds[i] == KIND_ELLIPSOID:
            for r_ in range(3):
                inv = 1.0 / halves[i, r_]
                ol[r_] *= inv
                for c_ in range(3):
                    A[r_, c_] *= inv
            cc = ol[0] * ol[0] + ol[1] * ol[1] + ol[2] * ol[2] - 1.0
            if cc <= 0.0:
                continue  # camera inside: not rendered
            for v in range(v0, v1 + 1):
                yc = ys[v]
                for u in range(u0, u1 + 1):
                    if depth[v, u] < z_lo:
                        continue  # something nearer than the whole primitive
                    xc = xs[u]
                    d0 = A[0, 0] * xc + A[0, 1] * yc + A[0, 2]
                    d1 = A[1, 0] * xc + A[1, 1] * yc + A[1, 2]
                    d2 = A[2, 0] * xc + A[2, 1] * yc + A[2, 2]
                    qa = d0 * d0 + d1 * d1 + d2 * d2
                    qb = ol[0] * d0 + ol[1] * d1 + ol[2] * d2
                    disc = qb * qb - qa * cc
                    if disc < 0.0:
                        continue
                    t = (-qb - np.sqrt(disc)) / qa
                    if t > _T_MIN and t < depth[v, u]:
                        depth[v, u] = t
                        prim[v, u] = i
                        face[v, u] = 0
        else:
            h0 = halves[i, 0]
            h1 = halves[i, 1]
            h2 = halves[i, 2]
            if abs(ol[0]) < h0 and abs(ol[1]) < h1 and abs(ol[2]) < h2:
                continue
            for v in range(v0, v1 + 1):
                yc = ys[v]
                for u in range(u0, u1 + 1):
                    if depth[v, u] < z_lo:
                        continue  # something nearer than the whole primitive
                    xc = xs[u]
                    t_near = -np.inf
                    t_far = np.inf
                    f_near = 0
                    hit = True
                    for a in range(3):
                        da = A[a, 0] * xc + A[a, 1] * yc + A[a, 2]
                        h = halves[i, a]
                        if abs(da) < 1e-15:
                            if abs(ol[a]) > h:
                                hit = False
                                break
                            continue
                        t1 = (-h - ol[a]) / da
                        t2 = (h - ol[a]) / da
                        f1 = 2 * a
                        if t1 > t2:
                            t1, t2 = t2, t1
                            f1 = 2 * a + 1
                        if t1 > t_near:
                            t_near = t1
                            f_near = f1
                        if t2 < t_far:
                            t_far = t2
                        if t_near > t_far:
                            hit = False
                            break
                    if not hit:
                        continue
                    if t_near > _T_MIN and t_near < depth[v, u]:
                        depth[v, u] = t_near
                        prim[v, u] = i
                        face[v, u] = f_near


_POSTER_BINS = 64  # buckets along a wall's horizontal coordinate s, per wall


@njit(cache=True, nogil=True)
def _poster_bins(posters):
    """Bucket the posters of every wall by their horizontal extent [s0, s1].

    Returns ``(s_lo, inv_w, first, items)``: the point (wall, s) falls in bucket
    ``b = floor((s - s_lo) * inv_w)`` (valid when 0 <= b < _POSTER_BINS), whose candidate
    posters are ``items[first[k]:first[k + 1]]`` with ``k = wall * _POSTER_BINS + b``, in index
    order. A poster is listed in every bucket its s-range meets (widened by a small margin), so
    the candidates of a point include every poster that can hold it and the first that holds it
    is the same as in a scan over all posters.
    """
    n = posters.shape[0]
    nb = _POSTER_BINS
    s_lo = 0.0
    s_hi = 1.0
    if n > 0:
        s_lo = posters[0, 1]
        s_hi = posters[0, 2]
        for j in range(n):
            s_lo = min(s_lo, posters[j, 1])
            s_hi = max(s_hi, posters[j, 2])
    s_lo -= 1e-6
    s_hi += 1e-6
    inv_w = nb / (s_hi - s_lo)
    width = (s_hi - s_lo) / nb
    margin = 1e-3 * width
    counts = np.zeros(4 * nb + 1, dtype=np.int64)
    for rnd in range(2):
        if rnd == 1:
            total = 0
            for k in range(4 * nb):
                c = counts[k]
                counts[k] = total
                total += c
            counts[4 * nb] = total
            items = np.empty(total, dtype=np.int64)
            fill = counts.copy()
        for j in range(n):
            wall = int(posters[j, 0])
            if wall < 0 or wall > 3:
                continue
            b0 = max(0, int(np.floor((posters[j, 1] - margin - s_lo) / width)))
            b1 = min(nb - 1, int(np.floor((posters[j, 2] + margin - s_lo) / width)))
            for b in range(b0, b1 + 1):
                k = wall * nb + b
                if rnd == 0:
                    counts[k] += 1
                else:
                    items[fill[k]] = j
                    fill[k] += 1
    return s_lo, inv_w, counts, items


@njit(cache=True, nogil=True, error_model="numpy")
def shade(
    width,
    height,
    fx,
    fy,
    cx,
    cy,
    R_wc,
    cam,
    depth,
    prim,
    face,
    kinds,
    centres,
    rots,
    halves,
    materials,
    colours,
    posters,
    light,
    seed,
    rgb,
    cos_inc,
    label_of_prim,
    labels,
    depth32,
):
    """Fill ``rgb`` (H, W, 3) float32 levels 0..255, ``cos_inc`` (H, W) float32, ``labels``
    (H, W) int32 (``label_of_prim[prim]``, -1 for the room) and ``depth32`` (H, W) float32 (the
    depth rounded to float32) in place."""
    xs, ys = _ray_coords(width, height, fx, fy, cx, cy)
    s_lo, inv_w, first, items = _poster_bins(posters)
    for v in range(height):
        yc = ys[v]
        for u in range(width):
            xc = xs[u]
            t = depth[v, u]
            dw0 = R_wc[0, 0] * xc + R_wc[0, 1] * yc + R_wc[0, 2]
            dw1 = R_wc[1, 0] * xc + R_wc[1, 1] * yc + R_wc[1, 2]
            dw2 = R_wc[2, 0] * xc + R_wc[2, 1] * yc + R_wc[2, 2]
            p0 = cam[0] + t * dw0
            p1 = cam[1] + t * dw1
            p2 = cam[2] + t * dw2
            i = prim[v, u]
            labels[v, u] = label_of_prim[i] if i >= 0 else -1
            depth32[v, u] = t
            f = face[v, u]
            n0 = 0.0
            n1 = 0.0
            n2 = 0.0
            if i < 0:
                axis = f // 2
                sign = -1.0 if f % 2 == 1 else 1.0  # inward normal
                if axis == 0:
                    n0 = sign
                elif axis == 1:
                    n1 = sign
                else:
                    n2 = sign
                if f == 4:  # floor: 0.4 m tiles of varying tone, dark grout, fine grain
                    tx = p0 / 0.4
                    ty = p1 / 0.4
                    ix = np.int64(np.floor(tx))
                    iy = np.int64(np.floor(ty))
                    tone = 0.55 + 0.35 * _hash01(ix, iy, 7, seed)
                    grain = _noise2(p0 * 30.0, p1 * 30.0, seed + 3)
                    k = tone * (0.9 + 0.2 * grain)
                    fx_ = tx - np.floor(tx)
                    fy_ = ty - np.floor(ty)
                    if fx_ < 0.03 or fy_ < 0.03:
                        k = 0.18
                    b0 = 0.78 * k
                    b1 = 0.66 * k
                    b2 = 0.52 * k
                elif f == 5:  # ceiling: 0.6 m panels
                    gx = p0 / 0.6 - np.floor(p0 / 0.6)
                    gy = p1 / 0.6 - np.floor(p1 / 0.6)
                    k = 0.85 + 0.1 * _noise2(p0 * 4.0, p1 * 4.0, seed + 9)
                    if gx < 0.04 or gy < 0.04:
                        k = 0.45
                    b0 = 0.9 * k
                    b1 = 0.9 * k
                    b2 = 0.92 * k
                else:
                    s = p1 if axis == 0 else p0
                    # Wallpaper: warm light tone, faint vertical stripes, low-frequency blotches.
                    stripe = 0.5 + 0.5 * np.sin(s * 2.0 * np.pi / 0.12)
                    blot = _noise2(s * 1.7, p2 * 1.7, seed + 11 * f)
                    grain = _noise2(s * 23.0, p2 * 23.0, seed + 5 + 11 * f)
                    k = 0.80 + 0.06 * stripe + 0.12 * blot + 0.05 * grain
                    b0 = (0.93 - 0.03 * f) * k
                    b1 = 0.88 * k
                    b2 = (0.76 + 0.04 * f) * k
                    # Posters: the first (in index order) holding (s, z) paints it; only those
                    # of the point's bucket along the wall can (see _poster_bins). Written out
                    # here rather than as a helper taking arrays: such calls cost reference
                    # counting per pixel.
                    bk = int(np.floor((s - s_lo) * inv_w))
                    j0 = 0
                    j1 = 0
                    if 0 <= bk < _POSTER_BINS:
                        j0 = first[f * _POSTER_BINS + bk]
                        j1 = first[f * _POSTER_BINS + bk + 1]
                    for jj in range(j0, j1):
                        j = items[jj]
                        if (
                            s < posters[j, 1]
                            or s > posters[j, 2]
                            or p2 < posters[j, 3]
                            or p2 > posters[j, 4]
                        ):
                            continue
                        cell = posters[j, 9]
                        pattern = int(posters[j, 8])
                        ls = s - posters[j, 1]
                        lz = p2 - posters[j, 3]
                        if pattern == 1:
                            m = (int(np.floor(ls / cell)) + int(np.floor(lz / cell))) % 2
                            pf = 0.35 + 0.65 * m
                        elif pattern == 2:
                            pf = 0.35 + 0.65 * (int(np.floor((ls + lz) / cell)) % 2)
                        else:
                            pf = 0.45 + 0.55 * _hash01(
                                np.int64(np.floor(ls / cell)),
                                np.int64(np.floor(lz / cell)),
                                j,
                                seed + 101,
                            )
                        # A dark frame 1.5 cm wide gives every poster four strong corners.
                        if (
                            ls < 0.015
                            or lz < 0.015
                            or posters[j, 2] - s < 0.015
                            or posters[j, 4] - p2 < 0.015
                        ):
                            pf = 0.12
                        b0 = posters[j, 5] * pf
                        b1 = posters[j, 6] * pf
                        b2 = posters[j, 7] * pf
                        break
            else:
                l0 = 0.0
                l1 = 0.0
                l2 = 0.0
                for a in range(3):
                    w = (p0 - centres[i, 0]) * rots[i, 0, a]
                    w += (p1 - centres[i, 1]) * rots[i, 1, a]
                    w += (p2 - centres[i, 2]) * rots[i, 2, a]
                    if a == 0:
                        l0 = w
                    elif a == 1:
                        l1 = w
                    else:
                        l2 = w
                if kinds[i] == KIND_ELLIPSOID:
                    m0 = l0 / (halves[i, 0] * halves[i, 0])
                    m1 = l1 / (halves[i, 1] * halves[i, 1])
                    m2 = l2 / (halves[i, 2] * halves[i, 2])
                else:
                    m0 = 0.0
                    m1 = 0.0
                    m2 = 0.0
                    # Face 2a is the -h side of axis a, face 2a + 1 the +h side.
                    ax = f // 2
                    sgn = -1.0 if f % 2 == 0 else 1.0
                    if ax == 0:
                        m0 = sgn
                    elif ax == 1:
                        m1 = sgn
                    else:
                        m2 = sgn
                n0 = rots[i, 0, 0] * m0 + rots[i, 0, 1] * m1 + rots[i, 0, 2] * m2
                n1 = rots[i, 1, 0] * m0 + rots[i, 1, 1] * m1 + rots[i, 1, 2] * m2
                n2 = rots[i, 2, 0] * m0 + rots[i, 2, 1] * m1 + rots[i, 2, 2] * m2
                nn = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
                n0 /= nn
                n1 /= nn
                n2 /= nn
                if materials[i] == MAT_WOOD:
                    ring = 0.5 + 0.5 * np.sin(
                        (p0 + p1) * 31.0 + 6.0 * _noise2(p0 * 3.0, p1 * 3.0, seed + 21)
                    )
                    k = 0.75 + 0.2 * ring + 0.1 * _noise2(p0 * 40.0, p1 * 40.0, seed + 22)
                    b0 = 0.55 * k
                    b1 = 0.36 * k
                    b2 = 0.20 * k
                else:
                    g = _noise3(l0 * 14.0, l1 * 14.0, l2 * 14.0, seed + 1000 + i)
                    k = 0.9 + 0.2 * g
                    b0 = colours[i, 0] * k
                    b1 = colours[i, 1] * k
                    b2 = colours[i, 2] * k
            # Lambertian shading from a point light, plus ambient.
            q0 = light[0] - p0
            q1 = light[1] - p1
            q2 = light[2] - p2
            dist = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
            lam = (n0 * q0 + n1 * q1 + n2 * q2) / dist
            if lam < 0.0:
                lam = 0.0
            intensity = 0.32 + 0.78 * lam / (1.0 + 0.04 * dist * dist)
            rgb[v, u, 0] = min(255.0 * b0 * intensity, 255.0)
            rgb[v, u, 1] = min(255.0 * b1 * intensity, 255.0)
            rgb[v, u, 2] = min(255.0 * b2 * intensity, 255.0)
            dn = np.sqrt(dw0 * dw0 + dw1 * dw1 + dw2 * dw2)
            cos_inc[v, u] = abs(n0 * dw0 + n1 * dw1 + n2 * dw2) / dn


@njit(cache=True, nogil=True, inline="always")
def _surface_depth(z_in, v, u):
    """Depth of pixel (v, u) as float64, 0 where there is no surface (non-finite or <= 0)."""
    z = np.float64(z_in[v, u])
    if np.isfinite(z) and z > 0.0:
        return z
    return 0.0


@njit(cache=True, nogil=True)
def depth_noise(
    z_in,
    normals,
    u_edge,
    u_drop,
    cos_inc,
    noisy,
    use_cos,
    sigma_a,
    sigma_b,
    sigma_z0,
    scale,
    depth_min,
    depth_max,
    cos_min,
    edge_jump,
    p_edge,
    p_drop,
    out,
):
    """Fill ``out`` (H, W) float32 with the Kinect-like depth of ``z_in`` (H, W) float.

    One pass, the same float64 arithmetic as the numpy expression it replaces (so the same
    values): axial noise ``z + (a + b (z - z0)^2) n`` with ``normals`` (H, W) float32,
    quantisation ``rint(z scale) / scale``, the valid range, the grazing test on ``cos_inc``
    (when ``use_cos``), dropping depth-edge pixels (a 4-neighbour's depth differs by more than
    ``edge_jump``) where ``u_edge < p_edge`` and any pixel where ``u_drop < p_drop`` (uniforms
    float32 (H, W), thresholds float32). Without ``noisy`` the normals and uniforms are not read
    (they may be (1, 1)).
    """
    H, W = z_in.shape
    for v in range(H):
        for u in range(W):
            z = np.float64(z_in[v, u])
            surface = np.isfinite(z) and z > 0.0
            if not surface:
                z = 0.0
            if noisy:
                dz = z - sigma_z0
                zn = z + (sigma_a + sigma_b * (dz * dz)) * np.float64(normals[v, u])
            else:
                zn = z
            q = np.rint(zn * scale) / scale
            valid = surface and q >= depth_min and q <= depth_max
            if valid and use_cos and not np.float64(cos_inc[v, u]) >= cos_min:
                valid = False
            if valid and noisy:
                # Evaluated without short cuts: the uniforms make those branches unpredictable.
                jump = False
                if v > 0:
                    jump |= abs(_surface_depth(z_in, v - 1, u) - z) > edge_jump
                if v + 1 < H:
                    jump |= abs(_surface_depth(z_in, v + 1, u) - z) > edge_jump
                if u > 0:
                    jump |= abs(_surface_depth(z_in, v, u - 1) - z) > edge_jump
                if u + 1 < W:
                    jump |= abs(_surface_depth(z_in, v, u + 1) - z) > edge_jump
                valid = not ((u_drop[v, u] < p_drop) | (jump & (u_edge[v, u] < p_edge)))
            out[v, u] = np.float32(q) if valid else np.float32(0.0)


@njit(cache=True, nogil=True)
def colour_quantise(rgb, normals, sigma, noisy, out):
    """Fill ``out`` uint8 with ``clip(rint(rgb + sigma * n), 0, 255)``, all in float32.

    ``rgb`` and ``normals`` are float32 of ``out``'s shape (``normals`` is not read without
    ``noisy``); ``sigma`` is a float32. The same values as the numpy sequence ``n *= sigma;
    rgb += n; rint; clip; astype(uint8)``.
    """
    src = rgb.reshape(-1)
    dst = out.reshape(-1)
    nz = normals.reshape(-1)
    lo = np.float32(0.0)
    hi = np.float32(255.0)
    for i in range(src.size):
        x = src[i]
        if noisy:
            x = x + nz[i] * sigma
        x = np.rint(x)
        if x < lo:
            x = lo
        elif x > hi:
            x = hi
        dst[i] = np.uint8(x)
