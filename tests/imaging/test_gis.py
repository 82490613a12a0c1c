"""GIS metrics against closed forms on analytic surfaces seen by a pinhole camera.

Each surface is rendered as an organised point cloud: for every pixel ray (xn, yn, 1) the depth Z
where it meets the surface is found in closed form, the point is (xn Z, yn Z, Z) and the terrain
is h = -Z over (X, Y). The truth for the curvatures comes from the first and second fundamental
forms of the exact surface (an independent derivation of the normal curvatures), from geometry
(a sphere's normal curvatures are all 1/R, a cone's contours are circles) or from a brute-force
evaluation of the index definitions with the exact slope azimuths.
"""

from __future__ import annotations

import numpy as np
import pytest

from cans.config.errors import InputError
from cans.imaging import _gis_kernels
from cans.imaging.gis import (
    AZIMUTH_METRICS,
    CURVATURE_METRICS,
    GIS_METRICS,
    gis_metrics,
    surface_derivatives,
)

H, W = 96, 128
F = 120.0
CX, CY = 64.0, 48.0


def rays(h: int = H, w: int = W) -> tuple[np.ndarray, np.ndarray]:
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    return (cc - CX) / F, (rr - CY) / F


def cloud(Z: np.ndarray, xn: np.ndarray, yn: np.ndarray):
    ok = np.isfinite(Z) & (Z > 0)
    Z = np.where(ok, Z, 0.0)
    return xn * Z, yn * Z, -Z, ok


def paraboloid(a: float, b: float, c: float, z0: float = 1.5):
    """h = -z0 + a X^2 + b Y^2 + c X Y  (Z = z0 - a X^2 - ...)."""
    xn, yn = rays()
    k = a * xn**2 + b * yn**2 + c * xn * yn
    with np.errstate(invalid="ignore", divide="ignore"):
        Z = np.where(np.abs(k) < 1e-14, z0, (-1 + np.sqrt(1 + 4 * k * z0)) / (2 * k))
    return cloud(Z, xn, yn)


def sphere(radius: float, zc: float):
    """A ball of radius R centred on the optical axis at depth zc: the cap facing the camera."""
    xn, yn = rays()
    d2 = xn**2 + yn**2 + 1
    disc = zc**2 - d2 * (zc**2 - radius**2)
    with np.errstate(invalid="ignore"):
        Z = np.where(disc > 0, (zc - np.sqrt(disc)) / d2, np.nan)
    return cloud(Z, xn, yn)


def cone(slope: float, z0: float, peak: bool = True):
    """Apex on the optical axis at depth z0; Z = z0 + slope*rho (a peak) or z0 - slope*rho (a pit)."""
    xn, yn = rays()
    rho_n = np.hypot(xn, yn)
    Z = z0 / (1 - slope * rho_n) if peak else z0 / (1 + slope * rho_n)
    return cloud(Z, xn, yn)


def fundamental_truth(p, q, r, s, t):
    """Florinsky-signed curvatures from the fundamental forms of z = f(x, y) (upward normal)."""
    w = 1 + p**2 + q**2
    E_, F_, G_ = 1 + p**2, p * q, 1 + q**2
    L, M_, N = r / np.sqrt(w), s / np.sqrt(w), t / np.sqrt(w)
    # Principal curvatures: eigenvalues of I^-1 II (2x2 per pixel), convex-positive sign.
    det_i = E_ * G_ - F_**2
    s11 = (G_ * L - F_ * M_) / det_i
    s12 = (G_ * M_ - F_ * N) / det_i
    s21 = (E_ * M_ - F_ * L) / det_i
    s22 = (E_ * N - F_ * M_) / det_i
    tr = s11 + s22
    dt = s11 * s22 - s12 * s21
    disc = np.sqrt(np.maximum(tr**2 / 4 - dt, 0))
    k1, k2 = -(tr / 2 + disc), -(tr / 2 - disc)

    def normal(a, b):
        num = L * a * a + 2 * M_ * a * b + N * b * b
        den = E_ * a * a + 2 * F_ * a * b + G_ * b * b
        return -np.divide(num, den, out=np.zeros_like(num), where=den > 0)

    kh = normal(-q, p)  # along the contour
    kv = normal(p, q)  # along the gradient
    kmin, kmax = np.minimum(k1, k2), np.maximum(k1, k2)
    H_ = (k1 + k2) / 2
    return {
        "tangential_curvature": kh,
        "profile_curvature": kv,
        "mean_curvature": H_,
        "minimal_curvature": kmin,
        "maximal_curvature": kmax,
        "unsphericity_curvature": (kmax - kmin) / 2,
        "difference_curvature": (kv - kh) / 2,
        "horizontal_excess_curvature": kh - kmin,
        "vertical_excess_curvature": kv - kmin,
    }


def well_seen(p, q, x, y, h):
    """Pixels where the ray meets the surface at least 70 degrees from grazing-incidence."""
    z = np.where(h != 0, -h, 1.0)
    xn, yn = x / z, y / z
    cos = np.abs(p * xn + q * yn + 1) / np.sqrt((1 + p**2 + q**2) * (1 + xn**2 + yn**2))
    return cos > 0.35


def assert_close(got, want, mask, rtol, atol, what):
    assert mask.sum() > 50, f"{what}: too few pixels to compare ({mask.sum()})"
    err = np.abs(got[mask] - want[mask])
    lim = atol + rtol * np.abs(want[mask])
    worst = int(np.argmax(err - lim))
    assert np.all(err <= lim), (
        f"{what}: max error {err.max():.3g} (at value {want[mask][worst]:.4g}, got "
        f"{got[mask][worst]:.4g})"
    )


def test_atan2_approximation_matches_numpy() -> None:
    rng = np.random.default_rng(1)
    y = np.abs(rng.normal(size=20000))
    x = rng.normal(size=20000)
    y[:3] = [0.0, 1.0, 0.0]
    x[:3] = [-1.0, 0.0, 2.0]
    got = _gis_kernels.atan2_pos(y, x)
    assert np.max(np.abs(got - np.arctan2(y, x))) < 2e-6


def test_names_cover_the_fourteen_thesis_metrics() -> None:
    assert len(GIS_METRICS) == 14
    assert set(GIS_METRICS) == set(CURVATURE_METRICS) | set(AZIMUTH_METRICS) | {"surface_roughness"}


@pytest.mark.parametrize("step", [1, 2])
def test_derivatives_of_paraboloid_match_exact(step: int) -> None:
    a, b, c = 0.8, -0.5, 0.3
    x, y, h, ok = paraboloid(a, b, c)
    d = surface_derivatives(x, y, h, ok, step=step)
    m = d.valid
    assert m.sum() > 0.8 * H * W
    assert_close(d.p, 2 * a * x + c * y, m, 0, 5e-4 * step**2, "p")
    assert_close(d.q, 2 * b * y + c * x, m, 0, 5e-4 * step**2, "q")
    assert_close(d.r, np.full_like(x, 2 * a), m, 0, 3e-3 * step**2, "r")
    assert_close(d.s, np.full_like(x, c), m, 0, 3e-3 * step**2, "s")
    assert_close(d.t, np.full_like(x, 2 * b), m, 0, 3e-3 * step**2, "t")
    # The border (no full stencil) is invalid and zero.
    assert not m[:step].any() and not m[:, -step:].any()
    assert np.all(d.r[~m] == 0)


@pytest.mark.parametrize(("a", "b", "c"), [(0.8, -0.5, 0.3), (0.6, 0.9, -0.4), (-1.2, -0.7, 0.0)])
def test_curvatures_of_paraboloid_match_fundamental_forms(a: float, b: float, c: float) -> None:
    x, y, h, ok = paraboloid(a, b, c)
    out = gis_metrics(x, y, h, ok, CURVATURE_METRICS, step=1)
    p, q = 2 * a * x + c * y, 2 * b * y + c * x
    r, s, t = (np.full_like(x, v) for v in (2 * a, c, 2 * b))
    truth = fundamental_truth(p, q, r, s, t)
    sloped = np.hypot(p, q) > 0.05
    seen = well_seen(p, q, x, y, h)
    for name, want in truth.items():
        vals, m = out[name]
        assert vals.dtype == np.float32 and m.dtype == np.bool_
        use = m & seen
        if name in ("tangential_curvature", "profile_curvature", "difference_curvature"):
            use &= sloped
        if name.endswith("excess_curvature"):
            use &= sloped
        assert_close(vals, want, use, 5e-3, 2e-3, name)
    # Plan curvature: kh = kp * sin(slope) (the contour's normal section tilts by the slope).
    kp, m = out["planimetric_curvature"]
    sin_slope = np.hypot(p, q) / np.sqrt(1 + p**2 + q**2)
    assert_close(kp * sin_slope, truth["tangential_curvature"], m & sloped & seen, 5e-3, 2e-3, "kp")


def test_curvatures_at_paraboloid_origin() -> None:
    """At the vertex p = q = 0: H = -(a + b), K = 4ab - c^2, kmin/kmax = eigenvalues of -Hess."""
    a, b, c = 0.8, -0.5, 0.3
    x, y, h, ok = paraboloid(a, b, c)
    out = gis_metrics(x, y, h, ok, CURVATURE_METRICS, step=1)
    i, j = int(CY), int(CX)
    assert abs(x[i, j]) < 1e-12 and abs(y[i, j]) < 1e-12
    eig = np.linalg.eigvalsh(-np.array([[2 * a, c], [c, 2 * b]]))
    assert out["mean_curvature"][0][i, j] == pytest.approx(-(a + b), abs=5e-4)
    assert out["minimal_curvature"][0][i, j] == pytest.approx(eig[0], abs=5e-4)
    assert out["maximal_curvature"][0][i, j] == pytest.approx(eig[1], abs=5e-4)
    assert out["unsphericity_curvature"][0][i, j] == pytest.approx((eig[1] - eig[0]) / 2, abs=5e-4)
    # Direction-dependent curvatures are undefined on a flat point: invalid, value 0.
    for name in ("tangential_curvature", "profile_curvature", "planimetric_curvature"):
        vals, m = out[name]
        if not m[i, j]:
            assert vals[i, j] == 0.0


def test_sphere_cap_curvatures_are_one_over_r() -> None:
    radius = 0.5
    x, y, h, ok = sphere(radius, zc=1.6)
    out = gis_metrics(x, y, h, ok, GIS_METRICS, step=1)
    rho = np.hypot(x, y)
    cap = ok & (rho < 0.7 * radius)
    inv_r = np.full_like(x, 1 / radius)
    for name in (
        "minimal_curvature",
        "maximal_curvature",
        "mean_curvature",
        "tangential_curvature",
        "profile_curvature",
    ):
        vals, m = out[name]
        use = m & cap
        if name in ("tangential_curvature", "profile_curvature"):
            use &= rho > 0.05
        assert_close(vals, inv_r, use, 2e-2, 0, name)
    zero = np.zeros_like(x)
    for name in ("unsphericity_curvature", "difference_curvature"):
        vals, m = out[name]
        assert_close(vals, zero, m & cap & (rho > 0.05), 0, 2e-2, name)
    # Contours of a sphere cap are circles of radius rho: plan curvature 1/rho (convex, > 0).
    kp, m = out["planimetric_curvature"]
    assert_close(kp, 1 / np.where(rho > 0, rho, 1), m & cap & (rho > 0.05), 2e-2, 0, "kp")
    # Roughness = 1/cos(slope) = R / sqrt(R^2 - rho^2) on the sphere.
    rg, m = out["surface_roughness"]
    want = radius / np.sqrt(np.maximum(radius**2 - rho**2, 1e-12))
    assert_close(rg, want, m & cap, 1e-2, 0, "roughness")
    # A hill: the slope azimuths diverge.
    conv, m = out["slope_azimuth_convergence"]
    assert np.all(conv[m & cap & (rho > 0.02)] > 0)


@pytest.mark.parametrize(("a", "b"), [(0.0, 0.0), (0.4, -0.3), (-1.0, 0.7)])
def test_plane(a: float, b: float) -> None:
    xn, yn = rays()
    z0 = 1.2
    Z = z0 / (1 + a * xn + b * yn)  # h = -z0 + a X + b Y
    x, y, h, ok = cloud(Z, xn, yn)
    out = gis_metrics(x, y, h, ok, GIS_METRICS, step=1)
    zero = np.zeros_like(x)
    for name in CURVATURE_METRICS:
        vals, m = out[name]
        if (
            a == 0
            and b == 0
            and name
            in (
                "tangential_curvature",
                "profile_curvature",
                "planimetric_curvature",
                "difference_curvature",
                "horizontal_excess_curvature",
                "vertical_excess_curvature",
            )
        ):
            assert not m.any(), f"{name} must be undefined on a horizontal plane"
            continue
        assert_close(vals, zero, m, 0, 1e-5, name)
    rg, m = out["surface_roughness"]
    assert_close(rg, np.full_like(x, np.sqrt(1 + a * a + b * b)), m, 1e-5, 0, "roughness")
    if a == 0 and b == 0:
        # No slope azimuth anywhere: SAGA's convention gives 0, divergence is undefined.
        assert not out["slope_azimuth_divergence"][1].any()
        assert np.all(out["slope_azimuth_convergence"][0] == 0)
        return
    for name, want, tol in (
        ("slope_azimuth_convergence", 0.0, 0.05),
        ("slope_azimuth_divergence", 0.0, 1e-3),
        ("slope_azimuth_homogeneity", 1.0, 1e-5),
    ):
        vals, m = out[name]
        assert_close(vals, np.full_like(x, want), m, 0, tol, name)


def brute_force_azimuth(x, y, ux, uy, step):
    """SAGA convergence index and homogeneity by direct loops with the given aspect field."""
    conv = np.zeros_like(x)
    hom = np.zeros_like(x)
    for i in range(step, x.shape[0] - step):
        for j in range(step, x.shape[1] - step):
            angles = []
            sx = sy = 0.0
            for di in (-step, 0, step):
                for dj in (-step, 0, step):
                    ii, jj = i + di, j + dj
                    sx += ux[ii, jj]
                    sy += uy[ii, jj]
                    if di == 0 and dj == 0:
                        continue
                    to_centre = np.arctan2(y[i, j] - y[ii, jj], x[i, j] - x[ii, jj])
                    aspect = np.arctan2(uy[ii, jj], ux[ii, jj])
                    d = np.angle(np.exp(1j * (aspect - to_centre)))
                    angles.append(abs(d))
            conv[i, j] = (np.mean(angles) - np.pi / 2) * 100 / (np.pi / 2)
            hom[i, j] = np.hypot(sx, sy) / 9
    return conv, hom


@pytest.mark.parametrize("peak", [True, False])
def test_cone(peak: bool) -> None:
    slope, step = 0.8, 2
    x, y, h, ok = cone(slope, z0=1.0, peak=peak)
    out = gis_metrics(x, y, h, ok, GIS_METRICS, step=step)
    rho = np.hypot(x, y)
    away = ok & (rho > 0.15)
    sign = 1.0 if peak else -1.0
    # Contours are circles of radius rho: kp = +-1/rho; the radial profile is straight: kv = 0.
    kp, m = out["planimetric_curvature"]
    assert_close(kp, sign / np.where(rho > 0, rho, 1), m & away, 2e-2, 0, "kp")
    kv, m = out["profile_curvature"]
    assert_close(kv, np.zeros_like(x), m & away, 0, 5e-2, "kv")
    # Divergence of the unit downslope field (radial): +-1/rho in the continuum.
    div, m = out["slope_azimuth_divergence"]
    assert_close(div, sign / np.where(rho > 0, rho, 1), m & away, 3e-2, 0, "divergence")
    # Convergence and homogeneity against the definitions with the exact azimuths.
    ux = sign * np.where(rho > 0, x / np.where(rho > 0, rho, 1), 0.0)
    uy = sign * np.where(rho > 0, y / np.where(rho > 0, rho, 1), 0.0)
    conv_bf, hom_bf = brute_force_azimuth(x, y, ux, uy, step)
    conv, m = out["slope_azimuth_convergence"]
    assert_close(conv, conv_bf, m & away, 0, 0.05, "convergence")
    assert np.all(np.sign(conv[m & away]) == sign)
    hom, m = out["slope_azimuth_homogeneity"]
    assert_close(hom, hom_bf, m & away, 0, 1e-3, "homogeneity")
    # At the apex every neighbour drains away from (peak) or into (pit) the centre.
    i, j = int(CY), int(CX)
    assert conv[i, j] == pytest.approx(100 * sign, abs=1.0)
    assert hom[i, j] < 0.2


def test_float32_fields_give_the_same_metrics() -> None:
    x, y, h, ok = sphere(0.5, zc=1.6)
    o64 = gis_metrics(x, y, h, ok, ["mean_curvature", "surface_roughness"], step=2)
    f = [a.astype(np.float32) for a in (x, y, h)]
    o32 = gis_metrics(*f, ok, ["mean_curvature", "surface_roughness"], step=2)
    for name in o64:
        m = o64[name][1] & o32[name][1]
        assert m.sum() > 1000
        assert_close(o32[name][0], o64[name][0], m, 2e-2, 1e-3, name)


def test_a_hole_changes_only_its_neighbourhood() -> None:
    x, y, h, ok = paraboloid(0.8, -0.5, 0.3)
    full = gis_metrics(x, y, h, ok, GIS_METRICS, step=1)
    holed = ok.copy()
    rr, cc = np.mgrid[0:H, 0:W]
    hole = (rr - 40) ** 2 + (cc - 70) ** 2 < 36
    holed[hole] = False
    xh, yh, hh = x.copy(), y.copy(), h.copy()
    xh[hole], yh[hole], hh[hole] = np.nan, np.inf, np.nan  # garbage where invalid
    out = gis_metrics(xh, yh, hh, holed, GIS_METRICS, step=1)
    # Pixels within 2 stencil steps of the hole may lose validity; the others are untouched.
    near = np.zeros_like(hole)
    for di in range(-2, 3):
        for dj in range(-2, 3):
            near |= np.roll(np.roll(hole, di, axis=0), dj, axis=1)
    for name in GIS_METRICS:
        vals, m = out[name]
        assert np.isfinite(vals).all(), name
        assert not m[hole].any(), name
        assert np.all(vals[~m] == 0), name
        far = ~near
        assert np.array_equal(m[far], full[name][1][far]), name
        assert np.array_equal(vals[far], full[name][0][far]), name


def test_depth_edges_break_the_stencil() -> None:
    xn, yn = rays()
    Z = np.where(xn < 0, 1.0, 2.0)
    x, y, h, ok = cloud(Z, xn, yn)
    out = gis_metrics(x, y, h, ok, ["mean_curvature"], step=1, max_step=0.05)
    vals, m = out["mean_curvature"]
    edge_cols = [int(CX) - 1, int(CX)]
    assert not m[:, edge_cols].any()
    assert m[10:-10, 10:50].all()
    assert np.all(vals[m] == 0)  # both sides are planes
    no_test = gis_metrics(x, y, h, ok, ["mean_curvature"], step=1)
    assert no_test["mean_curvature"][1][:, edge_cols].any()


def test_all_invalid_and_tiny_inputs() -> None:
    z = np.zeros((20, 30))
    out = gis_metrics(z, z, z, np.zeros((20, 30), bool), GIS_METRICS)
    for name, (vals, m) in out.items():
        assert not m.any(), name
        assert np.all(vals == 0), name
    nan = np.full((5, 5), np.nan)
    out = gis_metrics(nan, nan, nan, None, GIS_METRICS, step=2)
    assert not any(m.any() for _, m in out.values())
    one = np.ones((1, 1))
    out = gis_metrics(one, one, one, None, ["mean_curvature"])
    assert not out["mean_curvature"][1].any()


def test_bad_input_raises() -> None:
    a = np.zeros((10, 10))
    with pytest.raises(InputError, match="y: expected shape"):
        gis_metrics(a, np.zeros((10, 11)), a)
    with pytest.raises(InputError, match="x: expected shape"):
        gis_metrics(np.zeros(10), a, a)
    with pytest.raises(InputError, match="dtype"):
        gis_metrics(a.astype(bool), a, a)
    with pytest.raises(InputError, match="dtype"):
        gis_metrics(a.astype(str), a, a)
    with pytest.raises(InputError, match="valid: expected a bool"):
        gis_metrics(a, a, a, np.ones((10, 10)))
    with pytest.raises(InputError, match="valid: expected shape"):
        gis_metrics(a, a, a, np.ones((9, 10), bool))
    with pytest.raises(InputError, match="unknown GIS metrics"):
        gis_metrics(a, a, a, None, ["mean_curvature", "slope"])
    with pytest.raises(InputError, match="duplicate"):
        gis_metrics(a, a, a, None, ["mean_curvature", "mean_curvature"])
    with pytest.raises(InputError, match="sequence"):
        gis_metrics(a, a, a, None, "mean_curvature")
    with pytest.raises(InputError, match="step"):
        gis_metrics(a, a, a, None, step=0)
    with pytest.raises(InputError, match="step"):
        gis_metrics(a, a, a, None, step=1.5)
    with pytest.raises(InputError, match="max_step"):
        gis_metrics(a, a, a, None, max_step=-1.0)
    with pytest.raises(InputError, match="max_step"):
        surface_derivatives(a, a, a, max_step=np.zeros((3, 3)))


def bumpy(n: int = 64, seed: int = 5):
    """A seeded random smooth terrain (sum of Gaussian bumps) seen by a centred square camera."""
    rng = np.random.default_rng(seed)
    c = (n - 1) / 2
    rr, cc = np.mgrid[0:n, 0:n].astype(np.float64)
    xn, yn = (cc - c) / F, (rr - c) / F
    Z = np.full((n, n), 1.5)
    for _ in range(6):
        ax, ay = rng.uniform(-0.2, 0.2, 2)
        amp, width = rng.uniform(-0.05, 0.05), rng.uniform(0.05, 0.15)
        Z += amp * np.exp(-((xn - ax) ** 2 + (yn - ay) ** 2) / (2 * width**2))
    return cloud(Z, xn, yn)


@pytest.mark.parametrize("transform", ["rot90", "fliplr", "flipud"])
def test_metrics_are_invariant_under_rotation_and_mirror_of_the_image(transform: str) -> None:
    """Rotating the camera about its axis or mirroring the image rotates or mirrors every map."""
    x, y, h, ok = bumpy()
    if transform == "rot90":
        # Image rotated 90 degrees counter-clockwise: new X = old Y, new Y = -old X.
        t = np.rot90
        xt, yt = t(y), -t(x)
    elif transform == "fliplr":
        t = np.fliplr
        xt, yt = -t(x), t(y)
    else:
        t = np.flipud
        xt, yt = t(x), -t(y)
    ht, okt = t(h), t(ok)
    a = gis_metrics(x, y, h, ok, GIS_METRICS, step=2)
    b = gis_metrics(
        np.ascontiguousarray(xt), np.ascontiguousarray(yt), ht, okt, GIS_METRICS, step=2
    )
    for name in GIS_METRICS:
        va, ma = a[name]
        vb, mb = b[name]
        assert np.array_equal(t(ma), mb), name
        assert ma.sum() > 1000, name
        scale = max(1.0, float(np.abs(va[ma]).max()))
        np.testing.assert_allclose(t(va)[mb], vb[mb], rtol=1e-3, atol=1e-4 * scale, err_msg=name)


def test_float32_atan2_approximation_matches_numpy() -> None:
    rng = np.random.default_rng(2)
    y = np.abs(rng.normal(size=20000)).astype(np.float32)
    x = rng.normal(size=20000).astype(np.float32)
    y[:4] = [0.0, 1.0, 0.0, 0.0]
    x[:4] = [-1.0, 0.0, 2.0, 0.0]
    got = _gis_kernels.atan2_pos32(y, x)
    assert got.dtype == np.float32
    assert np.max(np.abs(got - np.arctan2(y.astype(np.float64), x))) < 2.5e-6
    assert got[3] == 0.0  # atan2(0, 0): no division by zero, no NaN


def evans_young_d1(f: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Evans–Young first derivatives (per pixel) on the interior [k:-k, k:-k], float64."""
    f = f.astype(np.float64)
    H_, W_ = f.shape

    def at(di: int, dj: int) -> np.ndarray:
        return f[k + di : H_ - k + di, k + dj : W_ - k + dj]

    fc = (at(-k, k) + at(0, k) + at(k, k) - at(-k, -k) - at(0, -k) - at(k, -k)) / (6 * k)
    fr = (at(k, -k) + at(k, 0) + at(k, k) - at(-k, -k) - at(-k, 0) - at(-k, k)) / (6 * k)
    return fc, fr


def test_float32_azimuth_path_matches_the_float64_formulas() -> None:
    # The kernels compute the downslope field and the divergence in float32 (the fields'
    # precision) for speed; a straightforward float64 evaluation of the same formulas on the same
    # float32 point cloud (a saddle-shaped paraboloid) must agree to float32 rounding.
    x, y, h, ok = (
        a.astype(np.float32) if a.dtype != bool else a for a in paraboloid(0.8, -0.5, 0.3)
    )
    k = 1
    names = ["slope_azimuth_divergence", "slope_azimuth_convergence", "slope_azimuth_homogeneity"]
    out = gis_metrics(x, y, h, ok, names, step=k)
    # p, q by the chain rule in float64.
    xc, xr = evans_young_d1(x, k)
    yc, yr = evans_young_d1(y, k)
    hc, hr = evans_young_d1(h, k)
    det = xc * yr - xr * yc
    p = (hc * yr - hr * yc) / det
    q = (hr * xc - hc * xr) / det
    g = np.hypot(p, q)
    g_safe = np.where(g > 0, g, 1.0)
    ux = np.zeros_like(x, dtype=np.float64)
    uy = np.zeros_like(ux)
    ux[k:-k, k:-k] = np.where(g > 0, -p / g_safe, 0.0)
    uy[k:-k, k:-k] = np.where(g > 0, -q / g_safe, 0.0)
    uxc, uxr = evans_young_d1(ux, k)
    uyc, uyr = evans_young_d1(uy, k)
    # div u = d(ux)/dx + d(uy)/dy with [d/dx, d/dy] = [d/dc, d/dr] J^-1.
    div = np.zeros_like(ux)
    div[k:-k, k:-k] = (uxc * yr - uxr * yc) / det + (uyr * xc - uyc * xr) / det
    conv_bf, hom_bf = brute_force_azimuth(x.astype(np.float64), y.astype(np.float64), ux, uy, k)
    inner = np.zeros_like(ok)
    inner[3 * k : -3 * k, 3 * k : -3 * k] = True
    got, m = out["slope_azimuth_divergence"]
    use = m & inner
    assert use.sum() > 0.8 * inner.sum()
    assert_close(got, div, use, 2e-4, 1e-4, "divergence")
    # (The brute force does not skip flat neighbours: compare where the stencil has none, i.e.
    # where the divergence is valid.)
    got, m = out["slope_azimuth_convergence"]
    assert_close(got, conv_bf, m & use, 0, 1e-3, "convergence")
    got, m = out["slope_azimuth_homogeneity"]
    assert_close(got, hom_bf, m & use, 0, 1e-6, "homogeneity")


def test_every_kernel_releases_the_gil() -> None:
    # Imaging runs in a thread next to SLAM: every compiled kernel must be nogil.
    from numba.core.registry import CPUDispatcher

    kernels = {n: f for n, f in vars(_gis_kernels).items() if isinstance(f, CPUDispatcher)}
    assert {"downslope", "azimuth", "roughness", "fill_stack_canonical"} <= set(kernels)
    for name, f in kernels.items():
        assert f.targetoptions.get("nogil") is True, name
