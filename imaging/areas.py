"""Areas of interest: surface regions of a frame, classified from the GIS channels by rules.

Issue 16 item 2; settings ``[imaging.areas]`` (:class:`cans.config.imaging.AreaConfig`);
docs/gis.md "Areas of interest".

:func:`extract_areas` (camera frame, every frame, in :class:`~cans.imaging.pipeline.ImagingPipeline`):

1. the depth is reduced to a grid of ``cell_px`` × ``cell_px`` blocks: each block with at least
   ``min_valid_fraction`` valid pixels becomes the mean of its valid points (and of each colour channel over them, each GIS channel over its own valid
   pixels);
2. a block's normal is the cross product of the central differences to its four neighbours
   (spanning 2 blocks: 16 px at the default, so Kinect noise averages out);
3. 4-neighbouring blocks join when their normals agree within ``max_normal_angle_deg`` and each
   lies within ``max_plane_step_m + plane_step_rel · depth`` of the other's plane (so that a table
   top and the floor beside it in the image stay apart, though both are horizontal); the
   connected regions (union-find) of at least
   ``min_cells`` blocks are the areas, the ``max_areas`` largest kept;
4. each area is a :class:`~cans.imaging.features.Feature` of kind ``area``: centroid (mean of its
   block points), principal axes (``a ≥ b`` in-plane half extents, half the span of the block
   centres plus half a block; ``c`` the RMS distance of the points from their plane, at least
   2 mm), orientation (columns: primary, secondary, normal towards the camera) and the mean and
   spread of every other channel (colour and GIS). Its ``area_class`` is not set: the class
   needs the world's up.

:func:`classify_areas` (world frame, in the match and SLAM agents after globalisation): the first
rule of ``imaging.areas.rules`` whose every range holds gives the class code (the index of the
class in ``imaging.areas.classes``), written to the ``area_class`` metric; no rule → NaN (the
area is not stored). The variables are ``tilt_deg`` (normal against the world's +z), ``a b c``,
``thinness = c / b`` and the GIS means.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cans.config.errors import InputError
from cans.config.imaging import CHANNEL_NAMES, AreaConfig, ImagingConfig
from cans.config.metrics import AREA_CLASS
from cans.config.validation import check_array
from cans.imaging._area_kernels import block_mean_masked, block_means, join_blocks
from cans.imaging.channels import Channels
from cans.imaging.features import Feature

__all__ = ["area_variables", "classify_areas", "extract_areas"]

_MIN_HALF_M = 0.002  # smallest half thickness of an area


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method)."""
    t = np.trace(R)
    i = int(np.argmax([R[0, 0], R[1, 1], R[2, 2], t]))
    if i == 3:
        q = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], 1.0 + t])
    else:
        j, k = (i + 1) % 3, (i + 2) % 3
        q = np.empty(4)
        q[i] = 1.0 + R[i, i] - R[j, j] - R[k, k]
        q[j] = R[j, i] + R[i, j]
        q[k] = R[k, i] + R[i, k]
        q[3] = R[k, j] - R[j, k]
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


_ANGLES = np.radians(np.arange(90.0))


def _min_area_rect(uv: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The smallest rectangle (in-plane axes turned in 1° steps) holding the in-plane points
    ``uv`` (k, 2) of the frame ``R`` (columns e1, e2, normal): ``(R turned, lo (2,), hi (2,))``,
    the bounds in the turned axes."""
    ca, sa = np.cos(_ANGLES), np.sin(_ANGLES)
    u = uv[None, :, 0] * ca[:, None] + uv[None, :, 1] * sa[:, None]
    v = -uv[None, :, 0] * sa[:, None] + uv[None, :, 1] * ca[:, None]
    t = int(np.argmin((u.max(1) - u.min(1)) * (v.max(1) - v.min(1))))
    e1 = ca[t] * R[:, 0] + sa[t] * R[:, 1]
    e2 = -sa[t] * R[:, 0] + ca[t] * R[:, 1]
    lo = np.array([u[t].min(), v[t].min()])
    hi = np.array([u[t].max(), v[t].max()])
    return np.column_stack([e1, e2, R[:, 2]]), lo, hi


def _planar_part(pf: np.ndarray, sel: np.ndarray, cfg: AreaConfig) -> np.ndarray | None:
    """The blocks of a region near its plane, when most are (a plane that region growing
    carried over a gentle bend or a mixed edge block keeps its plane): blocks within twice
    the join tolerance of the fitted plane, refitted once; a region with fewer than
    ``planar_fraction`` of its blocks there is not planar and is kept whole. None: fewer than
    ``min_cells`` blocks are left."""
    for _ in range(2):
        q = pf[sel]
        c = q.mean(axis=0)
        d = q - c
        _, evecs = np.linalg.eigh(d.T @ d / len(q))
        res = np.abs(d @ evecs[:, 0])
        tol = 2.0 * (cfg.max_plane_step_m + cfg.plane_step_rel * np.abs(q[:, 2]))
        near = res <= tol
        if near.mean() < cfg.planar_fraction or near.all():
            break
        sel = sel[near]
    return sel if len(sel) >= cfg.min_cells else None


def _block_normals(p: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (h, w, 3) of a block-point grid by central differences, pointing towards
    the camera, and their validity (the block and its 4 neighbours valid)."""
    h, w, _ = p.shape
    n = np.zeros_like(p)
    good = np.zeros((h, w), bool)
    if h < 3 or w < 3:
        return n, good
    dx = p[1:-1, 2:] - p[1:-1, :-2]
    dy = p[2:, 1:-1] - p[:-2, 1:-1]
    c = np.cross(dx, dy)
    norm = np.linalg.norm(c, axis=2)
    inner = ok[1:-1, 1:-1] & ok[1:-1, 2:] & ok[1:-1, :-2] & ok[2:, 1:-1] & ok[:-2, 1:-1]
    inner &= norm > 0
    c = c / np.maximum(norm, 1e-12)[:, :, None]
    flip = (c * p[1:-1, 1:-1]).sum(axis=2) > 0  # towards the camera (the origin): n . p < 0
    c[flip] *= -1.0
    n[1:-1, 1:-1] = c
    good[1:-1, 1:-1] = inner
    return n, good


def extract_areas(
    channels: Channels,
    channel_names: Sequence[str] = (),
    config: AreaConfig | ImagingConfig | None = None,
    *,
    focal_px: float,
) -> list[Feature]:
    """The areas of one frame (see the module notes), camera optical frame.

    Parameters
    ----------
    channels : Channels
        The frame's channels (:func:`cans.imaging.channels.compute_channels`) with ``X Y Z``
        and every name of ``channel_names``; the points' validity is ``channels.mask("Z")``.
    channel_names : sequence of str
        Channels averaged over each area's valid pixels (the keys of its ``means`` and
        ``spreads``): the colour channels and the GIS metrics the store keeps.
    config : AreaConfig or ImagingConfig, optional
    focal_px : float
        Focal length, pixels (> 0): the metric size of a block at its depth.

    Returns
    -------
    list of Feature
        Kind ``area``, largest first; ``means``/``spreads`` hold the GIS channels, ``sigmas``
        the uncertainty of every store metric they set; ``n_pixels`` the valid pixels.
    """
    cfg = _area_config(config)
    if not isinstance(channels, Channels):
        raise InputError(f"channels: expected Channels, got {type(channels).__name__}")
    names = list(channel_names)
    missing = [n for n in ("X", "Y", "Z", *names) if n not in channels.names]
    if missing:
        raise InputError(f"channels: lack {missing} (have {list(channels.names)})")
    if isinstance(focal_px, bool) or not (
        isinstance(focal_px, (int, float)) and np.isfinite(focal_px) and focal_px > 0
    ):
        raise InputError(f"focal_px: expected a finite number > 0, got {focal_px!r}")
    data = channels.data
    H, W = data.shape[:2]
    cell = cfg.cell_px
    if not cfg.enabled or cfg.max_areas == 0 or H < 3 * cell or W < 3 * cell:
        return []
    G = len(names)
    valid = channels.mask("Z")
    # colour is valid wherever the point is; a GIS metric has its own stencil validity
    own = [n for n in names if n in CHANNEL_NAMES[9:]]
    rest = [n for n in names if n not in own]
    xyz = np.array([channels.index(n) for n in ("X", "Y", "Z")], np.int64)
    p, frac, cm = block_means(
        data, xyz, np.array([channels.index(n) for n in rest], np.int64), valid, cell
    )
    gm = np.empty(frac.shape + (G,))
    gw = np.empty(frac.shape + (G,))
    for j, name in enumerate(names):
        if name in own:
            gm[:, :, j], gw[:, :, j] = block_mean_masked(
                data, channels.index(name), channels.mask(name), cell
            )
        else:
            gm[:, :, j], gw[:, :, j] = cm[:, :, rest.index(name)], frac
    n, good = _block_normals(p, frac >= cfg.min_valid_fraction)
    cos_max = float(np.cos(np.radians(cfg.max_normal_angle_deg)))
    lab, k = join_blocks(p, n, good, cos_max, cfg.max_plane_step_m, cfg.plane_step_rel)
    if k == 0:
        return []
    flat = lab.ravel()
    counts = np.bincount(flat[flat >= 0], minlength=k)
    big = np.flatnonzero(counts >= cfg.min_cells)
    big = big[np.argsort(-counts[big], kind="stable")][: cfg.max_areas]
    if not len(big):
        return []
    order = np.argsort(flat, kind="stable")
    first = np.searchsorted(flat[order], np.arange(k + 1) + 0)
    pix = (frac * cell * cell).ravel()
    pf = p.reshape(-1, 3)
    gmf = gm.reshape(-1, G)
    gwf = gw.reshape(-1, G)
    out = []
    for r in big.tolist():
        sel = _planar_part(pf, order[first[r] : first[r + 1]], cfg)
        if sel is None:
            continue
        q = pf[sel]
        c = q.mean(axis=0)
        d = q - c
        evals, evecs = np.linalg.eigh(d.T @ d / len(q))
        normal = evecs[:, 0] if evecs[:, 0] @ c < 0 else -evecs[:, 0]
        e1 = evecs[:, 2]
        R = np.column_stack([e1, np.cross(normal, e1), normal])
        R, lo, hi = _min_area_rect(d @ R[:, :2], R)
        half_block = 0.5 * cell * float(c[2]) / float(focal_px)
        c = c + R[:, :2] @ (0.5 * (lo + hi))
        span = 0.5 * (hi - lo) + half_block
        if span[1] > span[0]:  # keep a >= b, right-handed
            R = np.column_stack([R[:, 1], -R[:, 0], normal])
            span = span[::-1]
        axes = np.array([span[0], span[1], max(float(np.sqrt(max(evals[0], 0.0))), _MIN_HALF_M)])
        means: dict[str, float] = {}
        spreads: dict[str, float] = {}
        for j, name in enumerate(names):
            wt = gwf[sel, j]
            tot = float(wt.sum())
            if tot <= 0:
                continue
            mu = float((gmf[sel, j] * wt).sum() / tot)
            means[name] = mu
            spreads[name] = float(
                np.sqrt(max(float((wt * (gmf[sel, j] - mu) ** 2).sum()) / tot, 0.0))
            )
        out.append(
            Feature(
                kind="area",
                centroid_m=c,
                axes_m=axes,
                quat_xyzw=_quat_from_matrix(R),
                means=means,
                spreads=spreads,
                sigmas=_sigmas(c, axes, len(sel), spreads, cfg),
                n_pixels=int(round(float(pix[sel].sum()))),
                n_invalid=0,
                label=-1,
            )
        )
    return out


def _sigmas(
    c: np.ndarray, axes: np.ndarray, n_cells: int, spreads: dict[str, float], cfg: AreaConfig
) -> dict[str, float]:
    """Uncertainty of an area's store metrics: the centroid and the extents move with the
    visible part of the surface (``centroid_view_sigma`` × the larger half extent, plus
    ``search_reach_m``, so that the search range reaches the centre of a larger area it is a
    part of); the thickness and the normal are well defined; the class code is exact (0)."""
    z = float(c[2])
    noise = 0.0012 + 0.0019 * (max(z, 0.4) - 0.4) ** 2
    amax = float(axes[0])
    wide = cfg.centroid_view_sigma * amax + cfg.search_reach_m
    base = noise + amax / np.sqrt(max(n_cells, 1)) + wide
    out = {"x": base, "y": base, "z": base}
    out["a"] = 0.1 * float(axes[0]) + wide + 0.005
    out["b"] = 0.1 * float(axes[1]) + wide + 0.005
    out["c"] = 0.1 * float(axes[2]) + 0.002
    for name in ("qx", "qy", "qz", "qw"):
        out[name] = 0.5
    for name, s in spreads.items():
        out[name] = float(s) / np.sqrt(max(n_cells, 1)) + 2.0
    out[AREA_CLASS] = 0.0
    return out


def _area_config(config: AreaConfig | ImagingConfig | None) -> AreaConfig:
    if config is None:
        return AreaConfig()
    if isinstance(config, ImagingConfig):
        return config.areas
    if isinstance(config, AreaConfig):
        return config
    raise InputError(f"config: expected AreaConfig or ImagingConfig, got {type(config).__name__}")


def area_variables(values: np.ndarray, metrics: Sequence[str]) -> dict[str, np.ndarray]:
    """The rule variables of world-frame area rows: ``tilt_deg``, ``a b c``, ``thinness`` and
    every other metric of ``metrics`` (the GIS means), each (n,).

    Parameters
    ----------
    values : numpy.ndarray
        (n, m) float64 metric rows (``x y z a b c qx qy qz qw`` required), world frame.
    metrics : sequence of str
        The m column names.
    """
    names = list(metrics)
    need = ["a", "b", "c", "qx", "qy", "qz", "qw"]
    missing = [x for x in need if x not in names]
    if missing:
        raise InputError(f"metrics: expected {need} among them, missing {missing}")
    v = check_array(values, "values", dtype=np.float64, shape=(None, len(names)))
    q = v[:, [names.index(x) for x in ("qx", "qy", "qz", "qw")]]
    nq = np.linalg.norm(q, axis=1, keepdims=True)
    q = q / np.where(nq > 0, nq, 1.0)
    x, y, z, w = q.T
    # the third column of the rotation matrix: the area's normal in the world
    nz = 1.0 - 2.0 * (x * x + y * y)
    tilt = np.degrees(np.arccos(np.clip(np.abs(nz), 0.0, 1.0)))
    out = {name: v[:, j] for j, name in enumerate(names)}
    b = v[:, names.index("b")]
    out["tilt_deg"] = tilt
    out["thinness"] = v[:, names.index("c")] / np.where(b > 0, b, np.inf)
    return out


def classify_areas(
    values: np.ndarray,
    kinds: Sequence[str],
    metrics: Sequence[str],
    config: AreaConfig | ImagingConfig | None = None,
) -> np.ndarray:
    """The rows with the ``area_class`` column of every ``area`` row set by the rules.

    Parameters
    ----------
    values : numpy.ndarray
        (n, m) float64 world-frame metric rows, columns ``metrics`` (``area_class`` among them).
    kinds : sequence of str
        (n,) kind per row; only ``"area"`` rows are classified, the others kept.
    metrics : sequence of str
    config : AreaConfig or ImagingConfig, optional

    Returns
    -------
    numpy.ndarray
        A new (n, m) array; an area no rule holds for gets NaN (:class:`Buffer` rows with a NaN
        are not stored). A rule naming a metric the rows lack never holds.
    """
    cfg = _area_config(config)
    names = list(metrics)
    if AREA_CLASS not in names:
        raise InputError(f"metrics: expected {AREA_CLASS!r} among them, got {names}")
    v = check_array(values, "values", dtype=np.float64, shape=(None, len(names))).copy()
    kl = list(kinds)
    if len(kl) != len(v):
        raise InputError(f"kinds: expected {len(v)} kinds, got {len(kl)}")
    rows = np.flatnonzero(np.array([k == "area" for k in kl], dtype=bool))
    if not len(rows):
        return v
    var = area_variables(v[rows], names)
    code = np.full(len(rows), np.nan)
    todo = np.ones(len(rows), bool)
    for rule in cfg.rules:
        hold = todo.copy()
        for name, (lo, hi) in rule.ranges.items():
            x = var.get(name)
            if x is None:
                hold[:] = False
                break
            hold &= (x >= lo) & (x <= hi)  # NaN: False
        code[hold] = cfg.classes.index(rule.area_class)
        todo &= ~hold
    v[rows, names.index(AREA_CLASS)] = code
    return v
