"""GIS terrain metrics of an organised point cloud (thesis section III.A.2; docs/gis.md).

The thesis lists fourteen GIS indices but withholds their formulas; CANS uses the published ones.
The surface is a terrain ``h = f(x, y)``: ``x`` and ``y`` are the planimetric coordinates and ``h``
the elevation, all in metres, each an (H, W) field of an organised point cloud (one point per
pixel). For a camera, :func:`cans.imaging.channels.compute_channels` passes ``x = X``, ``y = Y``
and ``h = -Z`` (camera optical frame): the camera looks down on the scene as a satellite looks
down on a DEM, so what is nearer the camera is higher, and a ball facing the camera is a hill.

Partial derivatives ``p = ∂h/∂x``, ``q = ∂h/∂y``, ``r = ∂²h/∂x²``, ``s = ∂²h/∂x∂y`` and
``t = ∂²h/∂y²`` come from the chain rule: the Evans–Young 3×3 quadratic fit (Evans 1979; Florinsky
2016, section 4.1) gives the first and second derivatives of ``x``, ``y`` and ``h`` with respect to
the pixel column and row; with the Jacobian ``J = ∂(x, y)/∂(col, row)``,
``[p, q] = [h_col, h_row] J⁻¹`` and ``[[r, s], [s, t]] = J⁻ᵀ (H_h − p H_x − q H_y) J⁻¹``, where
``H_f`` is the pixel Hessian of ``f``. Nothing assumes a regular metric grid: the spacing of the
points varies with depth and the formulas stay exact for a locally quadratic parametrisation.

Curvatures (1/m) after Shary (1995) and Florinsky (2017), with ``w = 1 + p² + q²``:

- mean ``H = −((1 + q²) r − 2pqs + (1 + p²) t) / (2 w^{3/2})``; Gaussian ``K = (rt − s²) / w²``;
- unsphericity ``M = √(H² − K)``; minimal ``kmin = H − M``; maximal ``kmax = H + M``;
- tangential (horizontal) ``kh = −(q² r − 2pqs + p² t) / ((p² + q²) √w)``;
- profile (vertical) ``kv = −(p² r + 2pqs + q² t) / ((p² + q²) w^{3/2})``;
- planimetric (plan) ``kp = −(q² r − 2pqs + p² t) / (p² + q²)^{3/2}``;
- difference ``E = (kv − kh) / 2``; horizontal excess ``khe = kh − kmin``; vertical excess
  ``kve = kv − kmin``.

Sign convention (Florinsky's): convex is positive. A hill top has ``H, kmin, kmax > 0``; a sphere
of radius R seen from outside has ``kmin = kmax = H = 1/R``; ``kh, kp > 0`` on ridges (divergent
flow), ``< 0`` in valleys; ``kv > 0`` where the slope steepens downhill. ``kh kv kp E khe kve``
are undefined where the surface is flat (``p² + q² ≤ 1e-16``): those pixels are invalid.

Slope-azimuth indices (from the unit downslope vector ``u = −(p, q) / √(p² + q²)``):

- convergence (Köthe & Lehmeier 1996, as SAGA GIS ``ta_morphometry`` "Convergence Index" computes
  it): the mean over the 8 stencil neighbours of the angle between the neighbour's ``u`` and the
  direction from the neighbour to the centre, minus 90°, scaled by 100/90 to [−100, 100] (%);
  −100 is a pit (every neighbour drains to the centre), +100 a peak, 0 a plane. Flat neighbours
  are skipped (0 if all are flat). Directions use the metric offsets of the points.
- divergence: ``div u = ∂u_x/∂x + ∂u_y/∂y`` (1/m), the divergence of the unit downslope field.
  In the continuum it equals ``kp`` (the contour curvature); here it is a separate estimate from
  the Evans–Young derivatives of ``u`` over the stencil, bounded by the stencil size and robust
  where ``kp`` is ill-conditioned. Invalid if a stencil point is flat.
- homogeneity: the mean resultant length ``|Σ u_i| / 9`` of the 9 unit downslope vectors of the
  stencil (Mardia & Jupp 2000), in [0, 1]; 1 where the azimuth is uniform (a plane), near 0 on a
  peak or a pit. Flat points contribute a zero vector.

Surface roughness factor (Jenness 2004): the 3-D area of the 8 triangles joining the centre to
consecutive stencil neighbours divided by the area of their projection onto the (x, y) plane;
1 on a horizontal plane, ``1/cos(slope)`` on a plane of that slope.

References
----------
Evans, I.S. (1979). An integrated system of terrain analysis and slope mapping. Final report on
grant DA-ERO-591-73-G0040, University of Durham.
Florinsky, I.V. (2016). Digital Terrain Analysis in Soil Science and Geology, 2nd ed. Academic
Press.
Florinsky, I.V. (2017). An illustrated introduction to general geomorphometry. Progress in
Physical Geography 41(6), 723–752.
Jenness, J.S. (2004). Calculating landscape surface area from digital elevation models. Wildlife
Society Bulletin 32(3), 829–839.
Köthe, R., Lehmeier, F. (1996). SARA – System zur Automatischen Relief-Analyse. User manual,
Geographisches Institut, Universität Göttingen (as implemented in SAGA GIS).
Mardia, K.V., Jupp, P.E. (2000). Directional Statistics. Wiley.
Shary, P.A. (1995). Land surface in gravity points classification by a complete system of
curvatures. Mathematical Geology 27(3), 373–390.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cans.config.errors import InputError
from cans.config.imaging import CHANNEL_NAMES, CURVATURE_NAMES
from cans.imaging import _gis_kernels as _k

__all__ = [
    "AZIMUTH_METRICS",
    "CURVATURE_METRICS",
    "GIS_METRICS",
    "SurfaceDerivatives",
    "gis_metrics",
    "surface_derivatives",
]

#: The curvatures, in the order of the kernel codes.
CURVATURE_METRICS = CURVATURE_NAMES
#: The indices computed from the slope-azimuth field.
AZIMUTH_METRICS = (
    "slope_azimuth_divergence",
    "slope_azimuth_convergence",
    "slope_azimuth_homogeneity",
)
#: All fourteen GIS metric names, in the order of the imaging config's CHANNEL_NAMES.
GIS_METRICS = tuple(
    n
    for n in CHANNEL_NAMES
    if n in CURVATURE_METRICS or n in AZIMUTH_METRICS or n == "surface_roughness"
)


@dataclass(frozen=True)
class SurfaceDerivatives:
    """Partial derivatives of the terrain h = f(x, y) at every pixel.

    Attributes
    ----------
    p, q : numpy.ndarray
        float32 (H, W) first derivatives ∂h/∂x, ∂h/∂y (dimensionless).
    r, s, t : numpy.ndarray
        float32 (H, W) second derivatives ∂²h/∂x², ∂²h/∂x∂y, ∂²h/∂y² (1/m).
    valid : numpy.ndarray
        bool (H, W): the stencil around the pixel is complete; elsewhere every value is 0.
    """

    p: np.ndarray
    q: np.ndarray
    r: np.ndarray
    s: np.ndarray
    t: np.ndarray
    valid: np.ndarray


def _check_field(value: Any, name: str, shape: tuple[int, ...] | None) -> np.ndarray:
    arr = np.asarray(value) if value is not None else None
    if arr is None:
        raise InputError(f"{name}: expected a 2-D float array, got None")
    if arr.dtype.kind not in "fiu" or arr.dtype == np.bool_:
        raise InputError(f"{name}: expected a real numeric (H, W) array, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise InputError(f"{name}: expected shape (H, W), got {tuple(arr.shape)}")
    if shape is not None and arr.shape != shape:
        raise InputError(f"{name}: expected shape {shape} like x, got {tuple(arr.shape)}")
    return arr


def _prepare(
    x: Any,
    y: Any,
    h: Any,
    valid: Any,
    step: Any,
    max_step: Any,
    edge_field: Any,
) -> tuple[np.ndarray, ...]:
    xa = _check_field(x, "x", None)
    shape = xa.shape
    ya = _check_field(y, "y", shape)
    ha = _check_field(h, "h", shape)
    # float32 fields stay float32 (the kernels compute in float64 internally); others -> float64.
    ftype = np.float32 if all(a.dtype == np.float32 for a in (xa, ya, ha)) else np.float64
    xa, ya, ha = (np.ascontiguousarray(a, dtype=ftype) for a in (xa, ya, ha))
    if valid is None:
        ok = np.ones(shape, dtype=bool)
    else:
        va = np.asarray(valid)
        if va.dtype != np.bool_:
            raise InputError(f"valid: expected a bool (H, W) mask, got dtype {va.dtype}")
        if va.shape != shape:
            raise InputError(f"valid: expected shape {shape} like x, got {tuple(va.shape)}")
        ok = va.copy()
    ok &= np.isfinite(xa) & np.isfinite(ya) & np.isfinite(ha)
    if isinstance(step, bool) or not isinstance(step, int | np.integer) or step < 1:
        raise InputError(f"step: expected an integer >= 1 (pixels), got {step!r}")
    ej = (
        ha
        if edge_field is None
        else np.ascontiguousarray(_check_field(edge_field, "edge_field", shape), dtype=ftype)
    )
    if edge_field is not None:
        ok &= np.isfinite(ej)
    if max_step is None:
        tol = np.full(shape, np.inf, dtype=np.float32)
    elif np.ndim(max_step) == 0:
        v = float(max_step)
        if not v > 0:
            raise InputError(f"max_step: expected a number > 0 (metres per pixel), got {v!r}")
        tol = np.full(shape, v, dtype=np.float32)
    else:
        tol = np.ascontiguousarray(_check_field(max_step, "max_step", shape), dtype=np.float32)
        if np.any(tol[ok] <= 0) or np.any(np.isnan(tol[ok])):
            raise InputError("max_step: expected values > 0 (metres per pixel) at valid pixels")
    # Invalid pixels (including non-finite ones) never enter a valid result: every kernel
    # masks its output with the stencil validity, so their values need no cleaning.
    return xa, ya, ha, ok, int(step), tol, ej


def surface_derivatives(
    x: Any,
    y: Any,
    h: Any,
    valid: Any = None,
    *,
    step: int = 1,
    max_step: Any = None,
    edge_field: Any = None,
) -> SurfaceDerivatives:
    """Partial derivatives p, q, r, s, t of the terrain h = f(x, y) of an organised point cloud.

    Parameters
    ----------
    x, y, h : array_like
        (H, W) planimetric coordinates and elevation of each pixel's point, metres.
    valid : array_like of bool, optional
        (H, W) mask of usable points (default: all finite points).
    step : int, optional
        Spacing of the 3×3 stencil, pixels (neighbours at ±step rows and columns).
    max_step : float or array_like, optional
        Depth-edge limit, metres per pixel of offset: a neighbour whose ``edge_field`` value
        differs from the centre's by more than ``step * max_step`` breaks the stencil. A scalar
        or an (H, W) field (per centre pixel). None disables the test.
    edge_field : array_like, optional
        (H, W) field tested against ``max_step`` (default ``h``); e.g. the unsmoothed elevation.

    Returns
    -------
    SurfaceDerivatives
        Derivatives valid where the pixel and its 8 stencil neighbours are valid (and no edge).

    Raises
    ------
    InputError
        On a non-numeric or non-2-D field, mismatched shapes, a non-bool mask or a bad step.
    """
    xa, ya, ha, ok, k, tol, ej = _prepare(x, y, h, valid, step, max_step, edge_field)
    p, q, r, s, t, hok, _, _, _, _ = _k.terrain_derivatives(xa, ya, ha, ok, ej, tol, k, True, False)
    return SurfaceDerivatives(p=p, q=q, r=r, s=s, t=t, valid=hok)


def _check_names(names: Any) -> tuple[str, ...]:
    if isinstance(names, str) or not isinstance(names, Sequence):
        raise InputError(f"names: expected a sequence of GIS metric names, got {names!r}")
    out = tuple(names)
    unknown = [n for n in out if n not in GIS_METRICS]
    if unknown:
        raise InputError(f"names: unknown GIS metrics {unknown}; expected some of {GIS_METRICS}")
    if len(set(out)) != len(out):
        raise InputError(f"names: duplicate entries in {list(out)}")
    return out


def gis_metrics(
    x: Any,
    y: Any,
    h: Any,
    valid: Any = None,
    names: Sequence[str] = GIS_METRICS,
    *,
    step: int = 1,
    max_step: Any = None,
    edge_field: Any = None,
) -> Mapping[str, tuple[np.ndarray, np.ndarray]]:
    """The GIS metrics ``names`` of the terrain h = f(x, y) (definitions in the module docstring).

    Parameters
    ----------
    x, y, h : array_like
        (H, W) planimetric coordinates and elevation, metres.
    valid : array_like of bool, optional
        (H, W) mask of usable points (default: all finite points).
    names : sequence of str
        Some of :data:`GIS_METRICS`.
    step, max_step, edge_field
        As in :func:`surface_derivatives`.

    Returns
    -------
    dict of str to (values, valid)
        For each name, float32 (H, W) values (0 where invalid; never NaN or inf) and a bool
        (H, W) mask. The curvatures and the roughness need the pixel's 3×3 stencil, the
        azimuth indices the stencils of all 9 stencil points (a 5×5 stencil at ``step``).

    Raises
    ------
    InputError
        On bad fields, masks, step or names.
    """
    want = _check_names(names)
    xa, ya, ha, ok, k, tol, ej = _prepare(x, y, h, valid, step, max_step, edge_field)
    return _compute_metrics(xa, ya, ha, ok, ej, tol, k, want)


def _compute_metrics(
    x: np.ndarray,
    y: np.ndarray,
    h: np.ndarray,
    valid: np.ndarray,
    edge_field: np.ndarray,
    tol: np.ndarray,
    step: int,
    names: Sequence[str],
    out: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """:func:`gis_metrics` on prepared input, for callers that built it themselves.

    No validation: ``x, y, h, edge_field`` C-contiguous float32 or float64 (H, W) of one dtype,
    finite wherever ``valid`` (bool (H, W)) is True; ``tol`` float32 (H, W) > 0 at valid pixels
    (the depth-edge limit per pixel of offset); ``step`` >= 1; ``names`` known, distinct GIS
    metric names. Only the derivatives the named metrics need are computed. ``out``: zeroed
    C-contiguous float32 and bool (len(names), H, W) planes to write the metrics into, in the
    order of ``names`` (default: new ones).
    """
    curv = [n for n in names if n in CURVATURE_METRICS]
    azim = [n for n in names if n in AZIMUTH_METRICS]
    if out is None:
        out = (
            np.zeros((len(names),) + h.shape, dtype=np.float32),
            np.zeros((len(names),) + h.shape, dtype=np.bool_),
        )
    vals, oks = out
    at = {n: g for g, n in enumerate(names)}
    p, q, r, s, t, hok, ux, uy, sok, dok = _k.terrain_derivatives(
        x, y, h, valid, edge_field, tol, step, bool(curv), bool(azim)
    )
    if "surface_roughness" in at:
        g = at["surface_roughness"]
        _k.roughness(x, y, h, sok, step, vals[g], oks[g])
    if curv:
        codes = np.array([CURVATURE_METRICS.index(n) for n in curv], dtype=np.int64)
        cv, cok = _k.curvatures(p, q, r, s, t, hok, codes)
        for c, n in enumerate(curv):
            vals[at[n]] = cv[c]
            oks[at[n]] = cok[c]
    if azim:
        dummy_v = np.zeros((1, 1), dtype=np.float32)
        dummy_ok = np.zeros((1, 1), dtype=np.bool_)

        def plane(name: str) -> tuple[np.ndarray, np.ndarray]:
            return (vals[at[name]], oks[at[name]]) if name in at else (dummy_v, dummy_ok)

        div, div_ok = plane("slope_azimuth_divergence")
        conv, conv_ok = plane("slope_azimuth_convergence")
        hom, hom_ok = plane("slope_azimuth_homogeneity")
        _k.azimuth(
            x,
            y,
            ux,
            uy,
            dok,
            step,
            "slope_azimuth_divergence" in at,
            "slope_azimuth_convergence" in at,
            "slope_azimuth_homogeneity" in at,
            div,
            div_ok,
            conv,
            conv_ok,
            hom,
            hom_ok,
        )
    return {n: (vals[g], oks[g]) for g, n in enumerate(names)}
