"""MATLAB .mat frames written with scipy.io.savemat and read back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.io import savemat
from scipy.spatial.transform import Rotation

from cans.config import DataError, load_config
from cans.imaging.sources import open_source
from cans.imaging.sources.matfile import MatSource

H, W, N = 24, 32, 4


def _data(rng: np.random.Generator) -> dict:
    depth = rng.uniform(0.5, 4.0, (H, W, N))
    depth[rng.random((H, W, N)) < 0.1] = np.nan
    poses = np.zeros((4, 4, N))
    for k in range(N):
        poses[:, :, k] = np.eye(4)
        poses[:3, :3, k] = Rotation.from_rotvec([0, 0, 0.1 * k]).as_matrix()
        poses[:3, 3, k] = [k, 0, 0]
    return {
        "rgb": rng.integers(0, 256, (H, W, 3, N), dtype=np.uint8),
        "depth": depth,
        "timestamps": np.array([0.5, 0.6, 0.7, 0.8]),
        "fx": 30.0,
        "fy": 31.0,
        "cx": 15.5,
        "cy": 11.5,
        "poses": poses,
        "labels": rng.integers(-1, 5, (H, W, N)).astype(np.int16),
    }


def test_multi_frame_file(tmp_path: Path) -> None:
    data = _data(np.random.default_rng(0))
    path = tmp_path / "seq.mat"
    savemat(path, data)
    with open_source(f"mat:{path}") as src:
        assert len(src) == N
        frames = list(src)
    intr = frames[0].intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height) == (
        30,
        31,
        15.5,
        11.5,
        W,
        H,
    )
    for k, f in enumerate(frames):
        assert f.stamp_s == data["timestamps"][k]
        np.testing.assert_array_equal(f.rgb, data["rgb"][:, :, :, k])
        want = np.nan_to_num(data["depth"][:, :, k], nan=0.0).astype(np.float32)
        np.testing.assert_array_equal(f.depth_m, want)
        np.testing.assert_allclose(f.T_world_camera_gt, data["poses"][:, :, k])
        np.testing.assert_array_equal(f.labels_gt, data["labels"][:, :, k])


def test_single_frame_millimetres_and_defaults(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    mm = rng.integers(0, 5000, (480, 640)).astype(np.uint16)
    path = tmp_path / "one.mat"
    savemat(path, {"rgb": rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), "depth_mm": mm})
    frames = list(MatSource(path))
    assert len(frames) == 1 and frames[0].stamp_s == 0.0
    np.testing.assert_allclose(frames[0].depth_m, mm / 1000.0, rtol=1e-6)
    intr = frames[0].intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (525.0, 525.0, 319.5, 239.5)  # Kinect v1


def test_K_matrix_and_fps(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    path = tmp_path / "k.mat"
    K = np.array([[40.0, 0, 16.0], [0, 41.0, 12.0], [0, 0, 1]])
    savemat(
        path,
        {
            "rgb": rng.integers(0, 256, (H, W, 3, 2), dtype=np.uint8),
            "depth": rng.uniform(1, 2, (H, W, 2)),
            "K": K,
            "fps": 10.0,
        },
    )
    frames = list(MatSource(path))
    assert [f.stamp_s for f in frames] == [0.0, 0.1]
    assert frames[0].intrinsics.fx == 40.0 and frames[0].intrinsics.cy == 12.0


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ({"depth": np.ones((H, W))}, "'rgb'"),
        ({"rgb": np.zeros((H, W, 3), np.uint8)}, "'depth'"),
        ({"rgb": np.zeros((H, W, 3)), "depth": np.ones((H, W))}, "uint8"),
        ({"rgb": np.zeros((H, W, 3), np.uint8), "depth": np.ones((H, W), np.uint16)}, "depth_mm"),
        ({"rgb": np.zeros((H, W, 3), np.uint8), "depth": np.ones((H, W + 1))}, "same"),
        ({"rgb": np.zeros((H, W, 4), np.uint8), "depth": np.ones((H, W))}, "HxWx3"),
        (
            {
                "rgb": np.zeros((H, W, 3, 2), np.uint8),
                "depth": np.ones((H, W, 2)),
                "timestamps": np.array([1.0, 2.0, 3.0]),
            },
            "timestamps",
        ),
    ],
)
def test_bad_variables(tmp_path: Path, content: dict, match: str) -> None:
    path = tmp_path / "bad.mat"
    savemat(path, content)
    with pytest.raises(DataError, match=match):
        MatSource(path)


def test_bad_files_and_skip(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not found"):
        MatSource(tmp_path / "none.mat")
    junk = tmp_path / "junk.mat"
    junk.write_bytes(b"MATLAB nonsense" * 50)
    with pytest.raises(DataError, match="junk.mat"):
        MatSource(junk)
    rng = np.random.default_rng(3)
    path = tmp_path / "t.mat"
    savemat(
        path,
        {
            "rgb": rng.integers(0, 256, (H, W, 3, 3), dtype=np.uint8),
            "depth": rng.uniform(1, 2, (H, W, 3)),
            "timestamps": np.array([1.0, np.nan, 3.0]),
        },
    )
    with pytest.raises(DataError, match="frame 1"):
        list(MatSource(path))
    src = MatSource(path, load_config(None, ["imaging.sources.skip_bad=true"]))
    assert [f.stamp_s for f in src] == [1.0, 3.0] and src.skipped == 1
