"""TUM RGB-D reader and writer: real folders, closed forms, corrupted copies, round trips."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from cans.config import CansConfig, DataError, InputError, load_config
from cans.imaging.frames import Intrinsics, RGBDFrame, Source
from cans.imaging.sources import open_source
from cans.imaging.sources.tum import (
    TUM_INTRINSICS,
    TumSource,
    associate,
    interpolate_poses,
    read_image,
    read_list,
    read_table,
    write_tum_folder,
)


def _cfg(*overrides: str) -> CansConfig:
    return load_config(None, list(overrides))


# ---------------------------------------------------------------------------------------------
# Real folders


def test_fr1_rpy_full_sequence(shared_data: Path) -> None:
    folder = shared_data / "tum_fr1_rpy"
    t_rgb, _ = read_list(folder / "rgb.txt")
    t_depth, _ = read_list(folder / "depth.txt")
    gt = read_table(folder / "groundtruth.txt", 8)
    acc = read_table(folder / "accelerometer.txt", 4)
    with open_source(f"tum:{folder}") as src:
        assert len(src) == 100
        frames = list(src)
    assert len(frames) == 100 and src.skipped == 0
    intr = frames[0].intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (517.3, 516.5, 318.6, 255.3)
    assert intr.distortion == ()  # undistorted on reading
    stamps = np.array([f.stamp_s for f in frames])
    np.testing.assert_array_equal(stamps, t_rgb)  # every rgb frame has a depth within 11.5 ms
    nearest = np.abs(t_depth[None, :] - t_rgb[:, None]).min(axis=1)
    assert nearest.max() < 0.0115
    # Ground truth: independent lerp + quaternion slerp at frame 37.
    k = 37
    t = stamps[k]
    j = np.searchsorted(gt[:, 0], t) - 1
    a = (t - gt[j, 0]) / (gt[j + 1, 0] - gt[j, 0])
    q0, q1 = (
        gt[j, 4:8] / np.linalg.norm(gt[j, 4:8]),
        gt[j + 1, 4:8] / np.linalg.norm(gt[j + 1, 4:8]),
    )
    if q0 @ q1 < 0:
        q1 = -q1
    om = np.arccos(np.clip(q0 @ q1, -1, 1))
    q = (np.sin((1 - a) * om) * q0 + np.sin(a * om) * q1) / np.sin(om)
    T = frames[k].T_world_camera_gt
    np.testing.assert_allclose(T[:3, 3], (1 - a) * gt[j, 1:4] + a * gt[j + 1, 1:4], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-9)
    # IMU: accelerometer only (gyro NaN), every sample up to the last frame exactly once.
    imu = np.vstack([f.imu for f in frames])
    assert np.isnan(imu[:, 1:4]).all() and np.isfinite(imu[:, 4:7]).all()
    np.testing.assert_array_equal(imu[:, 0], acc[acc[:, 0] <= stamps[-1], 0])
    for prev, f in zip(frames[:-1], frames[1:], strict=True):
        assert np.all((f.imu[:, 0] > prev.stamp_s) & (f.imu[:, 0] <= f.stamp_s))
    valid = np.mean([f.valid_depth_fraction for f in frames])
    assert 0.70 < valid < 0.76  # SOURCE.md: 75.9 % raw; undistortion blanks a thin border


def test_raw_depth_and_colour_match_an_independent_decoder(shared_data: Path) -> None:
    folder = shared_data / "tum_fr1_desk"
    _, rgb_names = read_list(folder / "rgb.txt")
    _, depth_names = read_list(folder / "depth.txt")
    cfg = _cfg("imaging.sources.undistort=false")
    with open_source(f"tum:{folder}", cfg, frames=2) as src:
        frames = list(src)
    assert frames[0].intrinsics.distortion == TUM_INTRINSICS[1]["distortion"]
    raw = np.array(Image.open(folder / depth_names[0]))
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(frames[0].depth_m, (raw / 5000.0).astype(np.float32))
    np.testing.assert_array_equal(frames[0].rgb, np.array(Image.open(folder / rgb_names[0])))
    assert len(frames) == 2


def test_fr1_desk_nine_frames_with_ground_truth(shared_data: Path) -> None:
    with open_source(f"tum:{shared_data / 'tum_fr1_desk'}") as src:
        frames = list(src)
    assert len(frames) == 9
    assert all(f.T_world_camera_gt is not None for f in frames)
    assert [f.index for f in frames] == list(range(9))
    assert frames[0].stamp_s == 1305031453.359684 and frames[-1].stamp_s == 1305031453.627706


def test_fr3_cabinet_keyframe_layout(shared_data: Path) -> None:
    folder = shared_data / "tum_fr3_cabinet_keyframes"
    poses = read_table(folder / "truth_cam_poses.txt", 8)
    with open_source(f"tum:{folder}", frames=3) as src:
        assert len(src) == 3
        frames = list(src)
    intr = frames[0].intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.distortion) == (535.4, 539.2, 320.1, 247.6, ())
    for i, f in enumerate(frames):
        assert f.stamp_s == poses[i, 0]
        np.testing.assert_allclose(f.T_world_camera_gt[:3, 3], poses[i, 1:4])
        q = poses[i, 4:8] / np.linalg.norm(poses[i, 4:8])
        np.testing.assert_allclose(
            f.T_world_camera_gt[:3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-12
        )


# ---------------------------------------------------------------------------------------------
# Association, interpolation, intrinsics: closed forms and brute force


def _brute_associate(a: np.ndarray, b: np.ndarray, max_dt: float) -> list[tuple[int, int]]:
    cands = sorted(
        (abs(a[i] - b[j]), i, j)
        for i in range(a.size)
        for j in range(b.size)
        if abs(a[i] - b[j]) <= max_dt
    )
    ua, ub, out = set(), set(), []
    for _, i, j in cands:
        if i not in ua and j not in ub:
            ua.add(i)
            ub.add(j)
            out.append((i, j))
    return sorted(out)


@pytest.mark.parametrize("seed", range(5))
def test_associate_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = np.sort(rng.uniform(0, 3, 60))
    b = np.sort(rng.uniform(0, 3, 55))
    pairs = associate(a, b, 0.02)
    assert pairs == _brute_associate(a, b, 0.02)
    assert all(abs(a[i] - b[j]) <= 0.02 for i, j in pairs)


def test_associate_rejects_bad_window() -> None:
    with pytest.raises(InputError, match="max_dt_s"):
        associate(np.zeros(2), np.zeros(2), 0.0)


def test_interpolation_closed_form() -> None:
    w = 0.7  # rad/s about z; translation v t
    v = np.array([0.1, -0.2, 0.05])
    ts = np.arange(0.0, 2.01, 0.1)
    rows = [[t, *(v * t), *Rotation.from_rotvec([0, 0, w * t]).as_quat()] for t in ts]
    query = np.array([-0.01, 0.0, 0.05, 1.234, 2.0, 2.05])
    out = interpolate_poses(np.array(rows), query)
    assert out[0] is None and out[-1] is None
    for t, T in zip(query[1:-1], out[1:-1], strict=True):
        np.testing.assert_allclose(T[:3, 3], v * t, atol=1e-12)
        np.testing.assert_allclose(
            T[:3, :3], Rotation.from_rotvec([0, 0, w * t]).as_matrix(), atol=1e-12
        )


def _fake_folder(
    folder: Path, n: int = 2, *, size=(48, 64), camera: dict | None = None, dt_depth: float = 0.0
) -> Path:
    h, w = size
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rng = np.random.default_rng(0)
    rgb_lines, depth_lines = [], []
    for k in range(n):
        t = 10.0 + k * 0.1
        cv2.imwrite(str(folder / "rgb" / f"{k}.png"), rng.integers(0, 256, (h, w, 3), np.uint8))
        cv2.imwrite(str(folder / "depth" / f"{k}.png"), rng.integers(0, 20000, (h, w), np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{k}.png")
        depth_lines.append(f"{t + dt_depth:.6f} depth/{k}.png")
    (folder / "rgb.txt").write_text("# rgb\n" + "\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("# depth\n" + "\n".join(depth_lines) + "\n")
    if camera is not None:
        (folder / "camera.json").write_text(json.dumps(camera))
    return folder


CAM = {
    "fx": 50.0,
    "fy": 51.0,
    "cx": 31.5,
    "cy": 23.5,
    "width": 64,
    "height": 48,
    "depth_scale": 1000,
}


def test_association_window_comes_from_config(tmp_path: Path) -> None:
    folder = _fake_folder(tmp_path / "seq", 3, camera=CAM, dt_depth=0.025)
    assert len(TumSource(folder)) == 0  # 25 ms > the 20 ms default
    src = TumSource(folder, _cfg("imaging.sources.max_association_dt_s=0.03"))
    assert len(src) == 3 and len(list(src)) == 3


def test_intrinsics_sources(tmp_path: Path) -> None:
    fr2 = _fake_folder(tmp_path / "rgbd_dataset_freiburg2_xyz", size=(480, 640))
    intr = TumSource(fr2).raw_intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (520.9, 521.0, 325.1, 249.7)
    assert intr.distortion == (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)
    fr3 = _fake_folder(tmp_path / "my_fr3_walk", size=(480, 640))
    assert TumSource(fr3).intrinsics.fx == 535.4
    # camera.json wins over the name
    both = _fake_folder(tmp_path / "freiburg1_small", camera=CAM)
    assert TumSource(both).intrinsics == Intrinsics(50.0, 51.0, 31.5, 23.5, 64, 48, 1000.0)
    nameless = _fake_folder(tmp_path / "sequence", size=(480, 640))
    with pytest.raises(DataError, match="camera.json"):
        TumSource(nameless)
    (nameless / "camera.json").write_text(json.dumps({**CAM, "focal": 3}))
    with pytest.raises(DataError, match="unknown keys"):
        TumSource(nameless)


def _brown(xn: np.ndarray, yn: np.ndarray, d: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    k1, k2, p1, p2, k3 = d
    r2 = xn**2 + yn**2
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn**2)
    yd = yn * radial + p1 * (r2 + 2 * yn**2) + 2 * p2 * xn * yn
    return xd, yd


def test_undistortion_follows_the_brown_model(tmp_path: Path) -> None:
    """Each undistorted pixel samples the distorted image where Brown–Conrady maps its ray."""
    h, w = 48, 64
    d = (0.3, -0.1, 0.002, -0.001, 0.02)
    cam = {**CAM, "distortion": list(d)}
    folder = tmp_path / "seq"
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    cols = np.tile(np.arange(w), (h, 1))
    rows = np.tile(np.arange(h)[:, None], (1, w))
    rgb = np.stack([cols * 3, rows * 4, np.zeros_like(cols)], axis=2).astype(np.uint8)
    cv2.imwrite(str(folder / "rgb" / "0.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(folder / "depth" / "0.png"), (1000 + cols).astype(np.uint16))
    (folder / "labels").mkdir()
    cv2.imwrite(str(folder / "labels" / "0.png"), (1 + cols).astype(np.uint16))
    (folder / "rgb.txt").write_text("1.0 rgb/0.png\n")
    (folder / "depth.txt").write_text("1.0 depth/0.png\n")
    (folder / "camera.json").write_text(json.dumps(cam))
    frame = next(iter(TumSource(folder)))
    assert frame.intrinsics.distortion == ()
    v, u = np.mgrid[6 : h - 6, 8 : w - 8]
    xd, yd = _brown((u - cam["cx"]) / cam["fx"], (v - cam["cy"]) / cam["fy"], d)
    ud, vd = xd * cam["fx"] + cam["cx"], yd * cam["fy"] + cam["cy"]
    got_col = frame.depth_m[v, u] * 1000.0 - 1000.0  # nearest: the sampled source column
    assert np.all(np.abs(got_col - ud) <= 0.5 + 1e-3)
    np.testing.assert_array_equal(frame.labels_gt[v, u], np.rint(got_col))  # same nearest map
    assert frame.labels_gt[0, 0] == -1  # outside the source image: background
    np.testing.assert_allclose(frame.rgb[v, u, 0], 3 * ud, atol=1.0)  # bilinear
    np.testing.assert_allclose(frame.rgb[v, u, 1], 4 * vd, atol=1.0)
    assert np.any(np.abs(ud - u) > 1.0)  # the test distortion is not negligible


# ---------------------------------------------------------------------------------------------
# Bad input: corrupted copies of a real folder


@pytest.fixture
def desk_copy(shared_data: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "tum_fr1_desk"
    shutil.copytree(shared_data / "tum_fr1_desk", dst)
    for p in dst.rglob("*"):
        p.chmod(0o644 if p.is_file() else 0o755)
    return dst


def _nth(folder: Path, listing: str, k: int) -> Path:
    return folder / read_list(folder / listing)[1][k]


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _garbage(p: Path) -> None:
    p.write_bytes(np.random.default_rng(1).integers(0, 256, 5000, np.uint8).tobytes())


def _eight_bit(p: Path) -> None:
    cv2.imwrite(str(p), (cv2.imread(str(p), cv2.IMREAD_UNCHANGED) // 256).astype(np.uint8))


def _wrong_size(p: Path) -> None:
    cv2.imwrite(str(p), cv2.imread(str(p), cv2.IMREAD_UNCHANGED)[:240, :320].copy())


def _delete(p: Path) -> None:
    p.unlink()


@pytest.mark.parametrize(
    ("listing", "damage", "match"),
    [
        ("rgb.txt", _truncate, "cannot decode"),
        ("depth.txt", _garbage, "cannot decode"),
        ("depth.txt", _eight_bit, "uint16"),
        ("depth.txt", _wrong_size, "320x240"),
        ("rgb.txt", _delete, "not found"),
    ],
)
def test_corrupted_frames_raise_or_are_skipped(desk_copy: Path, listing, damage, match) -> None:
    bad = _nth(desk_copy, listing, 4)
    damage(bad)
    with pytest.raises(DataError, match=match) as err:
        list(TumSource(desk_copy, _cfg("imaging.sources.undistort=false")))
    assert bad.name in str(err.value)
    src = TumSource(
        desk_copy, _cfg("imaging.sources.skip_bad=true", "imaging.sources.undistort=false")
    )
    frames = list(src)
    assert len(frames) == 8 and src.skipped == 1
    assert [f.index for f in frames] == list(range(8))
    # The skipped frame's IMU window goes to the next frame: windows still tile the time line.
    assert frames[4].stamp_s == read_list(desk_copy / "rgb.txt")[0][5]


def test_bad_folders_and_text_files(desk_copy: Path, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not found"):
        TumSource(tmp_path / "nothing_fr1")
    gt = desk_copy / "groundtruth.txt"
    gt.write_text(gt.read_text() + "1305031454.2 1 2 3\n")
    with pytest.raises(DataError, match=r"groundtruth.txt:\d+: expected 8 columns"):
        TumSource(desk_copy)
    (desk_copy / "depth.txt").unlink()
    with pytest.raises(DataError, match="depth.txt"):
        TumSource(desk_copy)


# ---------------------------------------------------------------------------------------------
# Writer round trip


class FakeSource(Source):
    """A few random frames with every optional field set."""

    def __init__(self, n: int = 3, h: int = 30, w: int = 40) -> None:
        self.intrinsics = Intrinsics(40.0, 41.0, 19.5, 14.5, w, h, 5000.0)
        rng = np.random.default_rng(7)
        self._frames = []
        t_prev = -0.02
        for k in range(n):
            t = 0.1 + k / 30.0
            depth = rng.uniform(0.5, 4.5, (h, w)).astype(np.float32)
            depth[rng.random((h, w)) < 0.2] = 0.0
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
            T[:3, 3] = rng.normal(0, 1, 3)
            ti = np.linspace(t_prev, t, 4)[1:]
            imu = np.column_stack([ti, rng.normal(0, 1, (3, 6))])
            imu[1, 1:4] = np.nan
            self._frames.append(
                RGBDFrame(
                    index=k,
                    stamp_s=t,
                    rgb=rng.integers(0, 256, (h, w, 3), np.uint8),
                    depth_m=depth,
                    intrinsics=self.intrinsics,
                    T_world_camera_gt=T,
                    imu=imu,
                    labels_gt=rng.integers(-1, 12, (h, w)).astype(np.int32),
                )
            )
            t_prev = t
        self.objects = [{"id": 0, "kind": "box", "centre_m": [1.0, 2.0, 0.5]}]

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self):
        return iter(self._frames)


def test_writer_round_trip(tmp_path: Path) -> None:
    fake = FakeSource()
    assert write_tum_folder(fake, tmp_path / "out") == 3
    back = TumSource(tmp_path / "out")
    assert back.intrinsics == fake.intrinsics
    assert back.objects == fake.objects
    got = list(back)
    assert len(got) == 3
    for a, b in zip(fake, got, strict=True):
        assert a.stamp_s == b.stamp_s
        np.testing.assert_array_equal(a.rgb, b.rgb)
        assert np.abs(a.depth_m - b.depth_m).max() <= 0.5 / 5000 + 1e-7
        np.testing.assert_array_equal(a.depth_m == 0, b.depth_m == 0)
        np.testing.assert_array_equal(a.labels_gt, b.labels_gt)
        np.testing.assert_allclose(a.T_world_camera_gt, b.T_world_camera_gt, atol=1e-12)
        np.testing.assert_array_equal(a.imu, b.imu)  # NaN positions included


def test_writer_rejects_bad_input(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no frames"):
        write_tum_folder([], tmp_path / "empty")
    frames = list(FakeSource())
    with pytest.raises(InputError, match="does not increase"):
        write_tum_folder([frames[1], frames[0]], tmp_path / "order")
    with pytest.raises(InputError, match="RGBDFrame"):
        write_tum_folder([1, 2], tmp_path / "junk")


def test_synthetic_export_reads_back(tmp_path: Path) -> None:
    src = open_source("synthetic:3", frames=2)
    frames = list(src)
    write_tum_folder(frames, tmp_path / "syn", objects=src.objects)
    back = list(TumSource(tmp_path / "syn"))
    assert len(back) == 2
    scale = frames[0].intrinsics.depth_scale
    for a, b in zip(frames, back, strict=True):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        assert np.abs(a.depth_m - b.depth_m).max() <= 0.5 / scale + 1e-6
        np.testing.assert_array_equal(a.labels_gt, b.labels_gt)
        np.testing.assert_allclose(a.T_world_camera_gt, b.T_world_camera_gt, atol=1e-12)
        np.testing.assert_array_equal(a.imu, b.imu)
    assert TumSource(tmp_path / "syn").objects == json.loads(json.dumps(src.objects))


def test_open3d_folder_reads_with_lists_and_camera_json(shared_data: Path, tmp_path: Path) -> None:
    """The documented recipe for the Open3D/Redwood test folder (docs/sources.md)."""
    src_dir = shared_data / "open3d_testdata" / "RGBD"
    folder = tmp_path / "redwood"
    folder.mkdir()
    for sub in ("color", "depth"):
        shutil.copytree(src_dir / sub, folder / sub)
    pairs = [line.split() for line in (src_dir / "rgbd.match").read_text().splitlines() if line]
    (folder / "rgb.txt").write_text(
        "".join(f"{k / 30:.6f} {c}\n" for k, (_, c) in enumerate(pairs))
    )
    (folder / "depth.txt").write_text(
        "".join(f"{k / 30:.6f} {d}\n" for k, (d, _) in enumerate(pairs))
    )
    prime = json.loads((shared_data / "open3d_testdata" / "camera_primesense.json").read_text())
    m = prime["intrinsic_matrix"]  # column-major 3x3
    cam = {
        "fx": m[0],
        "fy": m[4],
        "cx": m[6],
        "cy": m[7],
        "width": prime["width"],
        "height": prime["height"],
        "depth_scale": 1000,
    }
    (folder / "camera.json").write_text(json.dumps(cam))
    frames = list(TumSource(folder))
    assert len(frames) == 5
    assert frames[0].intrinsics == Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480, 1000.0)
    for f in frames:  # SOURCE.md: 0.96 m to 2.70 m, 87 % valid
        d = f.depth_m[f.depth_m > 0]
        assert 0.95 <= d.min() and d.max() <= 2.71
        assert 0.85 < f.valid_depth_fraction < 0.89


def test_undistorted_frames_equal_the_float_remap_of_converted_images(shared_data: Path) -> None:
    """The reader remaps raw depth units and decodes 8-bit RGB PNGs straight to R G B; both
    must give exactly the frames of decoding BGR + cvtColor and remapping float32 metres."""
    folder = shared_data / "tum_fr1_desk"
    _, rgb_names = read_list(folder / "rgb.txt")
    _, depth_names = read_list(folder / "depth.txt")
    with open_source(f"tum:{folder}", frames=3) as src:
        frames = list(src)
    intr = TumSource(folder).raw_intrinsics
    K = intr.K
    mx, my = cv2.initUndistortRectifyMap(
        K, np.asarray(intr.distortion), None, K, (intr.width, intr.height), cv2.CV_32FC1
    )
    for f, rn, dn in zip(frames, rgb_names, depth_names, strict=False):
        bgr = cv2.imread(str(folder / rn), cv2.IMREAD_UNCHANGED)
        rgb = cv2.remap(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), mx, my, cv2.INTER_LINEAR)
        metres = cv2.imread(str(folder / dn), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000
        depth = cv2.remap(metres, mx, my, cv2.INTER_NEAREST)
        np.testing.assert_array_equal(f.rgb, rgb)
        np.testing.assert_array_equal(f.depth_m, depth)
        assert f.depth_m.dtype == np.float32 and (f.depth_m == 0).any()  # the blank border


@pytest.mark.parametrize("mode", ["L", "RGB", "RGBA", "RGB16"])
def test_read_image_colour_variants(tmp_path: Path, mode: str) -> None:
    rng = np.random.default_rng(7)
    rgb = rng.integers(0, 256, (6, 9, 3), dtype=np.uint8)
    path = tmp_path / "c.png"
    if mode == "L":
        cv2.imwrite(str(path), rgb[:, :, 0])
        want = np.repeat(rgb[:, :, :1], 3, axis=2)
    elif mode == "RGB":
        cv2.imwrite(str(path), rgb[:, :, ::-1])
        want = rgb
    elif mode == "RGBA":
        cv2.imwrite(str(path), np.dstack([rgb[:, :, ::-1], np.full((6, 9), 128, np.uint8)]))
        want = rgb
    else:
        cv2.imwrite(str(path), rgb[:, :, ::-1].astype(np.uint16) * 257)
        with pytest.raises(DataError, match="expected 8-bit"):
            read_image(path, "rgb")
        return
    got = read_image(path, "rgb", (6, 9))
    assert got.dtype == np.uint8 and got.flags.c_contiguous
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got, np.array(Image.open(path).convert("RGB")))
