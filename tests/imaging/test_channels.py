"""Channels of a frame: X Y Z from the pinhole model, colour, CIE-Luv, GIS metrics, limits, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cans.config import CansConfig
from cans.config.errors import InputError
from cans.config.imaging import CHANNEL_NAMES, ChannelConfig, ChannelLimits, ImagingConfig
from cans.imaging.channels import Channels, compute_channels, luv_from_rgb, points_from_depth
from cans.imaging.frames import Intrinsics, RGBDFrame
from cans.imaging.gis import GIS_METRICS

INTR = Intrinsics(fx=200.0, fy=210.0, cx=40.0, cy=30.0, width=80, height=60)
RAW = ChannelConfig(gis_decimation=1, gis_step_px=1, gis_smoothing_px=0.0, limits={})


def rng_rgb(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (60, 80, 3), dtype=np.uint8)


def sphere_depth(radius: float, zc: float, intr: Intrinsics = INTR) -> np.ndarray:
    rr, cc = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    xn, yn = (cc - intr.cx) / intr.fx, (rr - intr.cy) / intr.fy
    d2 = xn**2 + yn**2 + 1
    disc = zc**2 - d2 * (zc**2 - radius**2)
    with np.errstate(invalid="ignore"):
        return np.where(disc > 0, (zc - np.sqrt(disc)) / d2, 0.0).astype(np.float32)


def test_xyz_follow_the_pinhole_model_and_invalid_is_zero() -> None:
    depth = np.random.default_rng(2).uniform(0.5, 3.0, (60, 80)).astype(np.float32)
    depth[5, 7] = 0.0
    depth[6, 8] = np.nan
    depth[7, 9] = np.inf
    ch = compute_channels((None, depth, INTR), ["X", "Y", "Z"])
    assert ch.data.shape == (60, 80, 3) and ch.data.dtype == np.float32
    r, c = 20, 65
    z = float(depth[r, c])
    assert ch["X"][r, c] == pytest.approx((c - 40.0) * z / 200.0, rel=1e-6)
    assert ch["Y"][r, c] == pytest.approx((r - 30.0) * z / 210.0, rel=1e-6)
    assert ch["Z"][r, c] == pytest.approx(z)
    for rc in ((5, 7), (6, 8), (7, 9)):
        assert not ch.valid[rc]
        assert np.all(ch.data[rc] == 0)
    assert np.isfinite(ch.data).all()
    assert ch.valid.sum() == 60 * 80 - 3
    pts = points_from_depth(depth, INTR)
    np.testing.assert_array_equal(pts, ch.data)


def test_colour_and_luv() -> None:
    rgb = rng_rgb()
    rgb[0, 0] = (255, 255, 255)
    rgb[0, 1] = (0, 0, 0)
    ch = compute_channels((rgb, None, INTR), ["R", "G", "B", "L", "u", "v"])
    np.testing.assert_array_equal(ch.data[:, :, :3], rgb.astype(np.float32))
    np.testing.assert_array_equal(ch.data[:, :, 3:], cv2.cvtColor(rgb, cv2.COLOR_RGB2Luv))
    np.testing.assert_array_equal(luv_from_rgb(rgb), ch.data[:, :, 3:])
    assert ch.valid.all()  # colour needs no depth
    # OpenCV's 8-bit scaling: L = 2.55 L*, u = 255/354 (u* + 134), v = 255/262 (v* + 140).
    assert tuple(ch.data[0, 0, 3:]) == pytest.approx((255, 255 / 354 * 134, 255 / 262 * 140), abs=1)
    assert tuple(ch.data[0, 1, 3:]) == pytest.approx((0, 255 / 354 * 134, 255 / 262 * 140), abs=1)


def test_frame_mapping_and_tuple_inputs_agree() -> None:
    rgb = rng_rgb(3)
    depth = sphere_depth(0.3, 1.0)
    frame = RGBDFrame(index=0, stamp_s=0.0, rgb=rgb, depth_m=depth, intrinsics=INTR)
    names = ["Z", "L", "mean_curvature"]
    a = compute_channels(frame, names)
    b = compute_channels({"rgb": rgb, "depth_m": depth, "intrinsics": INTR}, names)
    c = compute_channels((rgb, depth, INTR), names, ImagingConfig())
    d = compute_channels((rgb, depth, INTR), names, CansConfig())
    for other in (b, c, d):
        np.testing.assert_array_equal(a.data, other.data)
        np.testing.assert_array_equal(a.channel_valid, other.channel_valid)


def test_default_names_are_all_channels_and_never_nan() -> None:
    depth = sphere_depth(0.3, 1.0)
    depth[20:25, 30:36] = 0.0  # a hole in the ball
    ch = compute_channels((rng_rgb(), depth, INTR))
    assert ch.names == CHANNEL_NAMES
    assert np.isfinite(ch.data).all()
    assert np.all(ch.data[~ch.channel_valid] == 0)
    z_ok = ch.mask("Z")
    for name in GIS_METRICS:
        assert not np.any(ch.mask(name) & ~z_ok), name
        assert not ch.mask(name)[20:25, 30:36].any(), name
    assert np.array_equal(ch.valid, np.logical_and.reduce(ch.channel_valid, axis=2))


@pytest.mark.parametrize(("decimation", "step"), [(1, 2), (2, 1)])
def test_sphere_curvature_through_channels(decimation: int, step: int) -> None:
    radius = 0.3
    intr = Intrinsics(fx=300.0, fy=300.0, cx=60.0, cy=50.0, width=120, height=100)
    depth = sphere_depth(radius, 1.0, intr)
    cfg = RAW.model_copy(update={"gis_decimation": decimation, "gis_step_px": step})
    names = ["X", "Y", "minimal_curvature", "maximal_curvature", "mean_curvature"]
    ch = compute_channels((None, depth, intr), names, cfg)
    rho = np.hypot(ch["X"], ch["Y"])
    for name in names[2:]:
        m = ch.mask(name) & (rho < 0.6 * radius)
        assert m.sum() > 500, name
        # float32 depth, 3 mm pixels: within 5 % of 1/R.
        np.testing.assert_allclose(ch[name][m], 1 / radius, rtol=0.05, err_msg=name)


@pytest.mark.parametrize("decimation", [2, 3])
def test_decimation_of_an_odd_sized_image(decimation: int) -> None:
    radius = 0.3
    intr = Intrinsics(fx=300.0, fy=300.0, cx=60.0, cy=50.0, width=121, height=101)
    depth = sphere_depth(radius, 1.0, intr)
    cfg = RAW.model_copy(update={"gis_decimation": decimation})
    ch = compute_channels((None, depth, intr), ["X", "Y", "mean_curvature"], cfg)
    m = ch.mask("mean_curvature")
    assert m.shape == (101, 121)
    rest_r, rest_c = 101 % decimation, 121 % decimation
    assert not m[101 - rest_r :].any() and not m[:, 121 - rest_c :].any()
    # A block value is shared by the whole block.
    v = ch["mean_curvature"]
    i, j = 30, 45
    bi, bj = i - i % decimation, j - j % decimation
    assert m[bi : bi + decimation, bj : bj + decimation].all()
    assert np.all(v[bi : bi + decimation, bj : bj + decimation] == v[bi, bj])
    rho = np.hypot(ch["X"], ch["Y"])
    use = m & (rho < 0.6 * radius)
    assert use.sum() > 500
    np.testing.assert_allclose(v[use], 1 / radius, rtol=0.05)


def test_limits_clip_and_dead_band() -> None:
    depth = sphere_depth(0.3, 1.0)
    cfg = RAW.model_copy(
        update={
            "limits": {
                "mean_curvature": ChannelLimits(lo=-1.0, hi=2.0),
                "Z": ChannelLimits(noise=0.9),
                "R": ChannelLimits(lo=10.0, hi=20.0),
            }
        }
    )
    ch = compute_channels((rng_rgb(), depth, INTR), ["Z", "R", "mean_curvature"], cfg)
    raw = compute_channels((rng_rgb(), depth, INTR), ["Z", "R", "mean_curvature"], RAW)
    h, m = ch["mean_curvature"], ch.mask("mean_curvature")
    assert raw["mean_curvature"][m].min() > 2.0  # 1/R = 3.3 /m: all clipped
    assert np.all(h[m] == 2.0) and np.all(h[~m] == 0)
    zr = raw["Z"]
    assert np.all(ch["Z"][zr <= 0.9] == 0) and np.array_equal(ch["Z"][zr > 0.9], zr[zr > 0.9])
    assert ch["R"].min() == 10.0 and ch["R"].max() == 20.0
    with pytest.raises(ValueError, match="lo < hi"):
        ChannelLimits(lo=1.0, hi=1.0)


def test_default_limits_clip_curvatures() -> None:
    depth = sphere_depth(0.005, 0.6)  # a 5 mm bead: 1/R = 200 /m
    depth[depth == 0] = 0.6
    ch = compute_channels((None, depth, INTR), ["mean_curvature"], ChannelConfig())
    assert np.abs(ch["mean_curvature"]).max() <= 100.0


def test_depth_range_marks_invalid() -> None:
    depth = np.full((60, 80), 2.0, np.float32)
    depth[:, :40] = 12.0
    ch = compute_channels((None, depth, INTR), ["Z"], ChannelConfig(depth_max_m=10.0))
    assert not ch.mask("Z")[:, :40].any() and ch.mask("Z")[:, 40:].all()
    ch = compute_channels(
        (None, depth, INTR), ["Z"], ChannelConfig(depth_min_m=3.0, depth_max_m=20.0)
    )
    assert ch.mask("Z")[:, :40].all() and not ch.mask("Z")[:, 40:].any()
    with pytest.raises(ValueError, match="depth_min_m"):
        ChannelConfig(depth_min_m=5.0, depth_max_m=4.0)


def test_depth_edge_invalidates_gis_but_not_xyz() -> None:
    depth = np.full((60, 80), 1.0, np.float32)
    depth[:, 40:] = 2.0
    ch = compute_channels((None, depth, INTR), ["Z", "surface_roughness"], RAW)
    assert ch.mask("Z").all()
    rough_ok = ch.mask("surface_roughness")
    assert not rough_ok[:, 39:41].any()
    assert rough_ok[5:-5, 5:35].all() and rough_ok[5:-5, 45:-5].all()
    np.testing.assert_allclose(ch["surface_roughness"][rough_ok], 1.0, atol=1e-5)


def test_all_invalid_depth() -> None:
    depth = np.zeros((60, 80), np.float32)
    ch = compute_channels((rng_rgb(), depth, INTR))
    assert not ch.valid.any()
    assert ch.mask("R").all() and ch.mask("v").all()
    for name in ("X", "Y", "Z", *GIS_METRICS):
        assert not ch.mask(name).any(), name
    assert np.isfinite(ch.data).all()


def test_constant_colour_and_tiny_image() -> None:
    intr = Intrinsics(fx=10.0, fy=10.0, cx=1.0, cy=1.0, width=2, height=2)
    rgb = np.full((2, 2, 3), 7, np.uint8)
    ch = compute_channels((rgb, np.ones((2, 2), np.float32), intr))
    assert np.isfinite(ch.data).all()
    assert not ch.mask("mean_curvature").any()
    assert np.all(ch["R"] == 7)


def test_channels_accessors() -> None:
    ch = compute_channels((rng_rgb(), sphere_depth(0.3, 1.0), INTR), ["Z", "R", "G"])
    assert isinstance(ch, Channels)
    assert len(ch) == 3 and list(ch) == ["Z", "R", "G"] and "R" in ch and "B" not in ch
    assert ch.shape == (60, 80)
    assert ch.index("G") == 2
    vals, ok = ch.stack(["G", "Z"])
    assert vals.shape == (60, 80, 2)
    np.testing.assert_array_equal(vals[:, :, 1], ch["Z"])
    np.testing.assert_array_equal(ok, ch.mask("Z"))
    with pytest.raises(InputError, match="'B' is not in this stack"):
        ch["B"]
    with pytest.raises(InputError, match="at least one"):
        ch.stack([])


def test_bad_input_raises() -> None:
    rgb, depth = rng_rgb(), np.ones((60, 80), np.float32)
    with pytest.raises(InputError, match="unknown channels"):
        compute_channels((rgb, depth, INTR), ["Z", "slope"])
    with pytest.raises(InputError, match="duplicate"):
        compute_channels((rgb, depth, INTR), ["Z", "Z"])
    with pytest.raises(InputError, match="at least one"):
        compute_channels((rgb, depth, INTR), [])
    with pytest.raises(InputError, match="sequence"):
        compute_channels((rgb, depth, INTR), "Z")
    with pytest.raises(InputError, match="floating-point depth"):
        compute_channels((rgb, (depth * 5000).astype(np.uint16), INTR), ["Z"])
    with pytest.raises(InputError, match=r"depth_m: expected shape \(60, 80\)"):
        compute_channels((rgb, depth[:, :-1], INTR), ["Z"])
    with pytest.raises(InputError, match="rgb: expected dtype uint8"):
        compute_channels((rgb.astype(np.float32), depth, INTR), ["R"])
    with pytest.raises(InputError, match="rgb: expected shape"):
        compute_channels((rgb[:, :, :2], depth, INTR), ["R"])
    with pytest.raises(InputError, match="colour channels need an rgb"):
        compute_channels((None, depth, INTR), ["R"])
    with pytest.raises(InputError, match="geometry channels need a depth"):
        compute_channels((rgb, None, INTR), ["Z"])
    with pytest.raises(InputError, match="intrinsics"):
        compute_channels((rgb, depth, None), ["Z"])
    with pytest.raises(InputError, match="unknown keys"):
        compute_channels({"rgb": rgb, "depth": depth, "intrinsics": INTR}, ["Z"])
    with pytest.raises(InputError, match="frame: expected"):
        compute_channels(depth, ["Z"])
    with pytest.raises(InputError, match="config"):
        compute_channels((rgb, depth, INTR), ["Z"], {"gis_step_px": 2})
    with pytest.raises(InputError, match="intrinsics"):
        points_from_depth(depth, None)


def test_real_tum_frames(shared_data) -> None:
    folder = shared_data / "tum_fr1_rpy"
    depth_files = sorted((folder / "depth").glob("*.png"))[:2]
    rgb_files = sorted((folder / "rgb").glob("*.png"))[:2]
    intr = Intrinsics(fx=517.3, fy=516.5, cx=318.6, cy=255.3, width=640, height=480)
    for dfile, rfile in zip(depth_files, rgb_files, strict=True):
        depth = cv2.imread(str(dfile), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000
        rgb = cv2.cvtColor(cv2.imread(str(rfile)), cv2.COLOR_BGR2RGB)
        ch = compute_channels((rgb, depth, intr))
        assert np.isfinite(ch.data).all()
        z_ok = depth > 0
        assert np.array_equal(ch.mask("Z"), z_ok)
        for name in GIS_METRICS:
            m = ch.mask(name)
            assert not np.any(m & ~z_ok), name
            assert m.sum() > 0.3 * z_ok.sum(), name
        hom = ch["slope_azimuth_homogeneity"][ch.mask("slope_azimuth_homogeneity")]
        assert hom.min() >= 0 and hom.max() <= 1 + 1e-6
        conv = ch["slope_azimuth_convergence"][ch.mask("slope_azimuth_convergence")]
        assert conv.min() >= -100 - 1e-3 and conv.max() <= 100 + 1e-3
        rough = ch["surface_roughness"][ch.mask("surface_roughness")]
        assert rough.min() >= 1 - 1e-5


def straightforward_channels(rgb, depth, intr, names, cfg):
    """The channels by the plain formulas, one numpy/OpenCV call per step (no fused kernels)."""
    from cans.imaging.gis import gis_metrics

    H, W = depth.shape
    ok = (depth > 0) & (depth >= cfg.depth_min_m) & (depth <= cfg.depth_max_m)
    depth = np.where(ok, depth, np.float32(0.0))
    xn = ((np.arange(W, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx))[None, :]
    yn = ((np.arange(H, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy))[:, None]
    luv = cv2.cvtColor(rgb, cv2.COLOR_RGB2Luv)
    planes = {"X": (xn * depth, ok), "Y": (yn * depth, ok), "Z": (depth, ok)}
    for c, n in enumerate("RGB"):
        planes[n] = (rgb[:, :, c].astype(np.float32), np.ones((H, W), bool))
    for c, n in enumerate("Luv"):
        planes[n] = (luv[:, :, c].astype(np.float32), np.ones((H, W), bool))
    n = cfg.gis_decimation
    hd, wd = H // n, W // n
    m = ok[: hd * n, : wd * n].astype(np.float32)
    num = cv2.resize(depth[: hd * n, : wd * n] * m, (wd, hd), interpolation=cv2.INTER_AREA)
    den = cv2.resize(m, (wd, hd), interpolation=cv2.INTER_AREA)
    vd = den > np.float32(1.0 - 1e-4)
    dd = np.zeros_like(num)
    np.divide(num, den, out=dd, where=vd)
    s = cfg.gis_smoothing_px
    mv = vd.astype(np.float32)
    snum = cv2.GaussianBlur(dd * mv, (0, 0), s, borderType=cv2.BORDER_REPLICATE)
    sden = cv2.GaussianBlur(mv, (0, 0), s, borderType=cv2.BORDER_REPLICATE)
    zs = np.zeros_like(dd)
    np.divide(snum, sden, out=zs, where=vd & (sden > 1e-6))
    c0 = (n - 1) / 2.0
    xd = ((np.arange(wd) * n + c0 - intr.cx) / intr.fx).astype(np.float32)[None, :]
    yd = ((np.arange(hd) * n + c0 - intr.cy) / intr.fy).astype(np.float32)[:, None]
    gis = [g for g in names if g in GIS_METRICS]
    res = gis_metrics(
        xd * zs,
        yd * zs,
        -zs,
        vd,
        gis,
        step=cfg.gis_step_px,
        max_step=np.float32(cfg.gis_max_depth_step * n) * dd,
        edge_field=-dd,
    )
    for g, (vals, vok) in res.items():
        up = np.zeros((H, W), np.float32)
        upok = np.zeros((H, W), bool)
        up[: hd * n, : wd * n] = np.repeat(np.repeat(vals, n, axis=0), n, axis=1)
        upok[: hd * n, : wd * n] = np.repeat(np.repeat(vok, n, axis=0), n, axis=1)
        upok &= ok
        planes[g] = (np.where(upok, up, np.float32(0.0)), upok)
    for g, lim in cfg.limits.items():
        if g in planes:
            vals, vok = planes[g]
            vals = np.clip(vals, lim.lo, lim.hi)
            vals[np.abs(vals) <= lim.noise] = 0.0
            planes[g] = (np.where(vok, vals, np.float32(0.0)), vok)
    return np.stack([planes[g][0] for g in names], axis=2), np.stack(
        [planes[g][1] for g in names], axis=2
    )


def bumpy_frame(h: int, w: int, seed: int = 4):
    """A ball in front of a tilted plane, with holes and noise: edges, flats and curvature."""
    intr = Intrinsics(fx=1.3 * w, fy=1.3 * w, cx=w / 2 - 0.3, cy=h / 2 + 0.2, width=w, height=h)
    rng = np.random.default_rng(seed)
    ball = sphere_depth(0.25, 1.2, intr)
    rr, cc = np.mgrid[0:h, 0:w]
    plane = (1.8 + 0.004 * rr + 0.001 * cc).astype(np.float32)
    depth = np.where((ball > 0) & (ball < plane), ball, plane).astype(np.float32)
    depth += rng.normal(0, 1e-3, depth.shape).astype(np.float32)
    depth[rng.random(depth.shape) < 0.01] = 0.0
    depth[5:9, 10:17] = 0.0
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return rgb, depth, intr


@pytest.mark.parametrize(("h", "w", "decimation"), [(96, 128, 2), (101, 121, 2), (100, 125, 3)])
def test_fused_path_matches_the_straightforward_formulas(h: int, w: int, decimation: int) -> None:
    rgb, depth, intr = bumpy_frame(h, w)
    cfg = ChannelConfig(gis_decimation=decimation)
    four = list(ImagingConfig().gis_metrics)
    base = ["X", "Y", "Z", "R", "G", "B", "L", "u", "v"]
    for names in (base + four, ["slope_azimuth_homogeneity", "Z", "u", "X", *four[:2]]):
        ch = compute_channels((rgb, depth, intr), names, cfg)
        want, want_ok = straightforward_channels(rgb, depth, intr, names, cfg)
        np.testing.assert_array_equal(ch.channel_valid, want_ok)
        assert np.array_equal(ch.valid, want_ok.all(axis=2))
        gis = [names.index(g) for g in names if g in GIS_METRICS]
        rest = [c for c in range(len(names)) if c not in gis]
        np.testing.assert_array_equal(ch.data[:, :, rest], want[:, :, rest])
        if w % 16 == 0 and decimation == 2:
            # The 2×2 block means are summed in OpenCV's order and the smoothing of the pair
            # (depth · valid, valid) in one call equals two calls when the grid width leaves no
            # tail to OpenCV's vector loop: the same metrics, bit for bit.
            np.testing.assert_array_equal(ch.data, want)
            continue
        # Otherwise the sums differ in the last bit here and there, which the azimuth indices
        # (directions of near-flat gradients) amplify to a few 1e-4.
        for c in gis:
            atol = (
                5e-3
                if names[c] in ("slope_azimuth_convergence", "slope_azimuth_divergence")
                else 1e-4
            )
            np.testing.assert_allclose(
                ch.data[:, :, c], want[:, :, c], rtol=1e-4, atol=atol, err_msg=names[c]
            )


def test_masks_are_lazy_shared_and_read_only() -> None:
    rgb, depth, intr = bumpy_frame(60, 80)
    names = ["X", "Z", "R", "v", "surface_roughness", "slope_azimuth_convergence"]
    ch = compute_channels((rgb, depth, intr), names)
    assert ch.mask("X") is ch.mask("Z") and ch.mask("R") is ch.mask("v")
    assert ch.mask("surface_roughness") is ch.mask("surface_roughness")
    for m in ch.masks:
        assert m.dtype == bool and m.shape == (60, 80) and not m.flags.writeable
    assert ch.mask("R").all()
    assert np.array_equal(ch.valid, np.logical_and.reduce(ch.masks))
    with pytest.raises(ValueError):
        ch.mask("Z")[0, 0] = False


@pytest.mark.parametrize(("h", "w"), [(1, 9), (9, 1), (3, 3), (5, 7)])
def test_images_smaller_than_the_gis_stencil(h: int, w: int) -> None:
    intr = Intrinsics(fx=10.0, fy=10.0, cx=w / 2, cy=h / 2, width=w, height=h)
    rgb = np.full((h, w, 3), 9, np.uint8)
    depth = np.full((h, w), 1.5, np.float32)
    for names in (
        None,
        ["X", "Y", "Z", "R", "G", "B", "L", "u", "v", *ImagingConfig().gis_metrics],
    ):
        ch = compute_channels((rgb, depth, intr), names, ChannelConfig(gis_decimation=2))
        assert np.isfinite(ch.data).all()
        assert ch.mask("Z").all()
        for name in GIS_METRICS:
            if name in ch:
                assert not ch.mask(name).any(), name
                assert np.all(ch[name] == 0), name


def test_threads_give_the_serial_results() -> None:
    # The kernels release the GIL and share only read-only cached rays: frames computed in
    # concurrent threads equal the serial results.
    from concurrent.futures import ThreadPoolExecutor

    frames = [bumpy_frame(96, 128, seed) for seed in range(6)]
    names = ["X", "Y", "Z", "R", "G", "B", "L", "u", "v", *ImagingConfig().gis_metrics]
    serial = [compute_channels(f, names).data for f in frames]
    with ThreadPoolExecutor(max_workers=3) as pool:
        threaded = list(pool.map(lambda f: compute_channels(f, names).data, frames * 2))
    for k, data in enumerate(threaded):
        np.testing.assert_array_equal(data, serial[k % len(frames)])
