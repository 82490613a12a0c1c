"""SRC parsing, open_source dispatch and frame limits, depth-to-colour registration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cans.config import DataError, InputError
from cans.imaging.sources import (
    FrameLimit,
    SourceSpec,
    open_source,
    parse_src,
    register_depth_to_color,
)


@pytest.mark.parametrize(
    ("src", "spec"),
    [
        ("tum:/data/fr1", SourceSpec("tum", "/data/fr1")),
        ("TUM:rel/a:b", SourceSpec("tum", "rel/a:b")),
        ("oni:x.oni", SourceSpec("oni", "x.oni")),
        ("openni", SourceSpec("openni", None)),
        ("openni:1d27/0601@2/3", SourceSpec("openni", "1d27/0601@2/3")),
        ("mat:frames.mat", SourceSpec("mat", "frames.mat")),
        ("synthetic", SourceSpec("synthetic", "0")),
        ("synthetic:5", SourceSpec("synthetic", "5")),
        ("synthetic:", SourceSpec("synthetic", "0")),
    ],
)
def test_parse_src(src: str, spec: SourceSpec) -> None:
    assert parse_src(src) == spec


@pytest.mark.parametrize(
    ("src", "match"),
    [
        ("kinect:/x", "unknown source kind 'kinect'"),
        ("tum", "needs a path"),
        ("mat:", "needs a path"),
        ("synthetic:-1", "non-negative integer"),
        ("synthetic:abc", "non-negative integer"),
        ("", "expected a string"),
    ],
)
def test_parse_src_rejects(src: str, match: str) -> None:
    with pytest.raises(InputError, match=match):
        parse_src(src)


def test_open_source_limits_and_errors(shared_data: Path, tmp_path: Path) -> None:
    src = open_source(f"tum:{shared_data / 'tum_fr1_desk'}", frames=3)
    assert isinstance(src, FrameLimit) and len(src) == 3
    assert src.registered and src.objects == []
    frames = list(src)
    assert [f.index for f in frames] == [0, 1, 2] and src.skipped == 0
    with pytest.raises(InputError, match="frames"):
        open_source(f"tum:{shared_data / 'tum_fr1_desk'}", frames=-1)
    with pytest.raises(DataError, match="not found"):
        open_source(f"tum:{tmp_path / 'missing'}")
    with pytest.raises(InputError, match="CansConfig"):
        open_source(f"tum:{shared_data / 'tum_fr1_desk'}", config={"imaging": {}})


def test_open_synthetic_is_deterministic() -> None:
    a = list(open_source("synthetic:5", frames=2))
    b = list(open_source("synthetic:5", frames=2))
    assert len(a) == 2
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.rgb, y.rgb)
        np.testing.assert_array_equal(x.depth_m, y.depth_m)
        assert x.labels_gt is not None


# ---------------------------------------------------------------------------------------------
# Registration


def _K(f: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])


def _plane_depth(K: np.ndarray, shape, n: np.ndarray, d: float) -> np.ndarray:
    """Depth of the plane n·p = d seen by camera K: z = d / (n · K⁻¹ [u, v, 1])."""
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    rays = np.linalg.inv(K) @ np.vstack([u.ravel(), v.ravel(), np.ones(u.size)])
    return (d / (n @ rays)).reshape(shape)


def test_registration_identity_fast_path() -> None:
    depth = np.random.default_rng(0).uniform(0.5, 3, (20, 30)).astype(np.float32)
    K = _K(25.0, 14.5, 9.5)
    out = register_depth_to_color(depth, K, K, np.eye(4))
    assert out is depth


def test_registration_matches_a_plane_closed_form() -> None:
    shape = (120, 160)
    Kd, Kc = _K(140.0, 79.5, 59.5), _K(135.0, 81.0, 58.0)  # colour not magnified: no holes
    n_d = np.array([0.1, -0.2, 1.0])
    n_d /= np.linalg.norm(n_d)
    d_d = 2.0
    ang = 0.05
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    t = np.array([-0.025, 0.004, 0.003])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    depth = _plane_depth(Kd, shape, n_d, d_d).astype(np.float32)
    out = register_depth_to_color(depth, Kd, Kc, T, color_shape=shape)
    # The same plane in colour coordinates: n_c = R n_d, d_c = d_d + n_c · t.
    n_c = R @ n_d
    expect = _plane_depth(Kc, shape, n_c, d_d + n_c @ t)
    inner = (slice(15, -15), slice(25, -25))
    got, want = out[inner], expect[inner]
    valid = got > 0
    assert valid.mean() > 0.97
    # Nearest-pixel rounding moves a point by ≤ 0.5 px in u and v: bound the depth change by
    # the plane's slope there.
    gv, gu = np.gradient(expect)
    bound = 0.5 * (np.abs(gu) + np.abs(gv))[inner] * 1.2 + 1e-6
    assert np.all(np.abs(got - want)[valid] <= bound[valid])
    assert np.abs(got - want)[valid].max() > 0  # the cameras really differ
    assert out.dtype == np.float32


def test_registration_translation_only_shifts_the_border() -> None:
    shape = (60, 80)
    K = _K(60.0, 39.5, 29.5)
    depth = np.full(shape, 2.0, np.float32)
    T = np.eye(4)
    T[0, 3] = 0.1  # colour camera 10 cm to the left: points move right by f * 0.1 / 2 = 3 px
    out = register_depth_to_color(depth, K, K, T)
    np.testing.assert_array_equal(out[:, 3:], 2.0)
    np.testing.assert_array_equal(out[:, :3], 0.0)


def test_registration_validates() -> None:
    K = _K(60.0, 39.5, 29.5)
    with pytest.raises(InputError, match="floating-point"):
        register_depth_to_color(np.zeros((4, 4), np.uint16), K, K, np.eye(4))
    with pytest.raises(InputError, match="K_color"):
        register_depth_to_color(np.zeros((4, 4), np.float32), K, np.eye(2), np.eye(4))
    bad = np.eye(4)
    bad[0, 0] = 2
    with pytest.raises(InputError, match="rotation"):
        register_depth_to_color(np.zeros((4, 4), np.float32), K, K, bad)
