"""The synthetic generator's fast paths against the plain numpy computations they replace.

The inline PCG64 draws must equal numpy's ``Generator`` value for value (and leave it in the same
state); the fused depth-noise and colour kernels must equal the numpy expressions of the noise
model (written out below as the reference) bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from cans.config.imaging import SyntheticConfig
from cans.imaging.sources.synthetic import SyntheticSource, kinect_depth_noise
from cans.imaging.sources.synthetic import _render as _k
from cans.imaging.sources.synthetic import _rng as _fast_rng


@pytest.mark.parametrize("seed", [0, [1, 3, 7], [5, 4, 299]])
def test_fast_draws_equal_numpy(seed):
    ours = np.random.default_rng(seed)
    ref = np.random.default_rng(seed)
    # Odd sizes leave half of a 64-bit output buffered between calls; mixing normals and
    # uniforms checks that the buffer is handed over exactly as numpy does.
    for shape in [(3,), (301, 401), (1,), (5, 7, 3), (400, 500)]:
        a = _fast_rng.standard_normal_f32(ours, shape)
        b = ref.standard_normal(shape, dtype=np.float32)
        assert a.dtype == np.float32 and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
        assert ours.bit_generator.state == ref.bit_generator.state
        a = _fast_rng.random_f32(ours, shape)
        b = ref.random(shape, dtype=np.float32)
        np.testing.assert_array_equal(a, b)
        assert ours.bit_generator.state == ref.bit_generator.state
    # The big draw went through the ziggurat's tail (beyond r) and its wedge rejections.
    tail = _fast_rng.standard_normal_f32(ours, (400_000,))
    np.testing.assert_array_equal(tail, ref.standard_normal(400_000, dtype=np.float32))
    assert np.abs(tail).max() > float(_fast_rng._R_F)
    # Draws after the fast ones still agree (numpy continues from the state we left).
    np.testing.assert_array_equal(ours.standard_normal(9), ref.standard_normal(9))


def test_fast_draws_other_generators_fall_back():
    ours = np.random.Generator(np.random.Philox(4))
    ref = np.random.Generator(np.random.Philox(4))
    np.testing.assert_array_equal(
        _fast_rng.standard_normal_f32(ours, (50,)), ref.standard_normal(50, dtype=np.float32)
    )
    np.testing.assert_array_equal(
        _fast_rng.random_f32(ours, (50,)), ref.random(50, dtype=np.float32)
    )


def _reference_depth_noise(z, rng, cfg, cos, scale):
    """The noise model as plain numpy (the implementation before the fused kernel)."""
    z = np.asarray(z, dtype=np.float64)
    surface = np.isfinite(z) & (z > 0)
    z = np.where(surface, z, 0.0)
    a, b, z0 = cfg.axial_sigma_m
    if cfg.depth_noise:
        zn = z + (a + b * (z - z0) ** 2) * rng.standard_normal(z.shape, dtype=np.float32)
    else:
        zn = z
    out = np.rint(zn * scale) / scale
    valid = surface & (out >= cfg.depth_min_m) & (out <= cfg.depth_max_m)
    if cos is not None:
        valid &= np.asarray(cos, dtype=np.float64) >= cfg.grazing_cos_min
    if cfg.depth_noise:
        jump = np.zeros(z.shape, dtype=bool)
        dv = np.abs(np.diff(z, axis=0)) > cfg.edge_jump_m
        dh = np.abs(np.diff(z, axis=1)) > cfg.edge_jump_m
        jump[1:] |= dv
        jump[:-1] |= dv
        jump[:, 1:] |= dh
        jump[:, :-1] |= dh
        valid &= ~(jump & (rng.random(z.shape, dtype=np.float32) < cfg.edge_dropout))
        valid &= rng.random(z.shape, dtype=np.float32) >= cfg.random_dropout
    return np.where(valid, out, 0.0).astype(np.float32)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize(
    "cfg",
    [
        SyntheticConfig(),
        # Other thresholds (0.7 rounds down in float32, 0.3 up; the kernel compares the
        # float32 uniforms with float32 thresholds, as numpy does) and a smaller edge jump.
        SyntheticConfig(edge_dropout=0.7, random_dropout=0.3, edge_jump_m=0.02),
        SyntheticConfig(depth_noise=False),
    ],
)
def test_fused_depth_noise_equals_numpy(cfg, dtype):
    gen = np.random.default_rng(11)
    z = gen.uniform(0.2, 5.0, (90, 120))
    z[20:40, 30:70] = 1.3  # flat patches and steps for the edge test
    z[50:, :60] = 2.2
    z[3, 4] = np.nan
    z[5, 6] = np.inf
    z[7, 8:12] = 0.0
    z[9, 9] = -1.0
    z = z.astype(dtype)
    cos = gen.uniform(0.0, 1.0, z.shape).astype(dtype)
    for c in (cos, None):
        ours = kinect_depth_noise(z, np.random.default_rng(3), cfg, cos_incidence=c)
        ref = _reference_depth_noise(z, np.random.default_rng(3), cfg, c, 5000.0)
        assert ours.dtype == np.float32
        np.testing.assert_array_equal(ours, ref)
        assert 0 < np.count_nonzero(ours) < ours.size


def test_colour_quantise_equals_numpy():
    gen = np.random.default_rng(2)
    rgb = gen.uniform(-5.0, 262.0, (40, 50, 3)).astype(np.float32)
    rgb[0, :6, 0] = [0.5, 1.5, 2.5, 254.5, -0.5, 255.5]  # ties round to even
    noise = gen.standard_normal(rgb.shape, dtype=np.float32)
    sigma = np.float32(2.0)
    ref = rgb + noise * sigma
    ref = np.clip(np.rint(ref), 0, 255).astype(np.uint8)
    out = np.empty(rgb.shape, dtype=np.uint8)
    _k.colour_quantise(rgb, noise, sigma, True, out)
    np.testing.assert_array_equal(out, ref)
    _k.colour_quantise(rgb, noise, sigma, False, out)
    np.testing.assert_array_equal(out, np.clip(np.rint(rgb), 0, 255).astype(np.uint8))


def test_frame_colour_is_the_documented_noise():
    """A frame's rgb = clip(rint(g view + 2 N(0, 1))) with numpy's own draws of the colour stream
    and the gain g = exp(0.02 n) of the gain stream."""
    from cans.imaging.sources.synthetic.scene import _STREAM_COLOUR, _STREAM_GAIN, render_view

    src = SyntheticSource(4, width=80, height=60)
    frame = src.frame(3)
    view = render_view(src.scene, frame.T_world_camera_gt, src.intrinsics)
    noise = np.random.default_rng([4, _STREAM_COLOUR, 3]).standard_normal(
        view.rgb.shape, dtype=np.float32
    )
    noise *= np.float32(2.0)
    gain = np.exp(0.02 * np.random.default_rng([4, _STREAM_GAIN, 3]).standard_normal())
    assert src.colour_gain(3) == gain
    ref = np.clip(np.rint(view.rgb * np.float32(gain) + noise), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(frame.rgb, ref)
