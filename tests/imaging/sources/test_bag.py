"""ROS bag sources: bags written with rosbags' own writer (ROS 1, ROS 2 mcap and sqlite3, raw
and compressed) read back frame for frame; a TUM ROS 1 layout against the TUM folder; bad input."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from cans.config import DataError, InputError, load_config
from cans.imaging.frames import Intrinsics, RGBDFrame
from cans.imaging.sources import open_source
from cans.imaging.sources.bag import (
    TUM_BAG_TOPICS,
    BagSource,
    bag_topics,
    decode_compressed_depth,
    encode_compressed_depth,
    parse_bag_arg,
    write_bag,
)
from cans.imaging.sources.tum import read_image, read_list

FRAMES = 4


@pytest.fixture(scope="module")
def synthetic_frames() -> list[RGBDFrame]:
    with open_source("synthetic:3", frames=FRAMES) as src:
        return list(src)


def _typestore(ros2: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)


def _same_imu(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and np.allclose(a, b, rtol=0, atol=1e-9, equal_nan=True)


@pytest.mark.parametrize(
    "name, kw",
    [
        ("ros1.bag", {}),
        ("ros2_mcap", {}),
        ("ros2_db3", {"storage": "sqlite3"}),
        ("ros1_png.bag", {"compression": "png"}),
        ("ros2_png", {"compression": "png", "depth_encoding": "16UC1"}),
        ("ros1_16.bag", {"depth_encoding": "16UC1"}),
    ],
)
def test_round_trip_frame_for_frame(tmp_path: Path, synthetic_frames, name: str, kw) -> None:
    out = tmp_path / name
    assert write_bag(synthetic_frames, out, **kw) == FRAMES
    with open_source(f"bag:{out}") as src:
        got = list(src)
        assert src.damage is None
        assert len(src) == FRAMES
    assert len(got) == FRAMES
    for f, g in zip(synthetic_frames, got, strict=True):
        assert g.index == f.index
        assert abs(g.stamp_s - f.stamp_s) < 1e-9
        np.testing.assert_array_equal(g.rgb, f.rgb)  # raw rgb8 and PNG are lossless
        assert _same_imu(g.imu, f.imu)
        assert g.T_world_camera_gt is None  # bags carry no ground truth
        i, j = g.intrinsics, f.intrinsics
        assert (i.fx, i.fy, i.cx, i.cy, i.width, i.height) == (
            j.fx,
            j.fy,
            j.cx,
            j.cy,
            j.width,
            j.height,
        )
        if kw.get("depth_encoding") == "16UC1":
            # millimetres: to half a millimetre, invalid pixels stay invalid
            assert np.abs(g.depth_m - f.depth_m).max() <= 0.0005 + 1e-6
            np.testing.assert_array_equal(g.depth_m == 0, np.rint(f.depth_m * 1000) == 0)
        elif kw.get("compression"):
            # 32FC1 compressedDepth quantises inverse depth: step d^2 / (q (q + 1)), q = 100
            step = f.depth_m.astype(np.float64) ** 2 / (100 * 101)
            assert np.all(np.abs(g.depth_m - f.depth_m) <= 0.5 * step + 1e-5)
            np.testing.assert_array_equal(g.depth_m == 0, f.depth_m == 0)
        else:
            np.testing.assert_array_equal(g.depth_m, f.depth_m)  # 32FC1: exact


def test_jpeg_colour_is_close(tmp_path: Path, synthetic_frames) -> None:
    out = tmp_path / "jpeg.bag"
    write_bag(synthetic_frames, out, compression="jpeg")
    with BagSource(out) as src:
        got = list(src)
    for f, g in zip(synthetic_frames, got, strict=True):
        assert np.abs(g.rgb.astype(int) - f.rgb).mean() < 3.0


def test_inspect_lists_topics(tmp_path: Path, synthetic_frames) -> None:
    out = tmp_path / "t.bag"
    write_bag(synthetic_frames, out)
    rows = {r["topic"]: r for r in bag_topics(out)}
    assert rows[TUM_BAG_TOPICS["rgb"]] == {
        "topic": "/camera/rgb/image_color",
        "type": "sensor_msgs/msg/Image",
        "count": FRAMES,
    }
    assert rows["/imu"]["count"] == sum(len(f.imu) for f in synthetic_frames)
    assert rows["/camera/rgb/camera_info"]["type"] == "sensor_msgs/msg/CameraInfo"


def test_handles_decode_lazily(tmp_path: Path, synthetic_frames) -> None:
    out = tmp_path / "h.bag"
    write_bag(synthetic_frames, out)
    with BagSource(out) as src:
        hs = list(src.handles())
        assert [h.index for h in hs] == list(range(FRAMES))
        np.testing.assert_array_equal(hs[2].load().rgb, synthetic_frames[2].rgb)


# ---------------------------------------------------------------------------------------------
# Bags written message by message with rosbags' writer


def _writer(path: Path):
    if path.suffix == ".bag":
        from rosbags.rosbag1 import Writer

        return Writer(path), _typestore(False), False
    from rosbags.rosbag2 import StoragePlugin, Writer

    return Writer(path, version=9, storage_plugin=StoragePlugin.MCAP), _typestore(True), True


def _header(T, ros2: bool, ns: int, seq: int = 0):
    t = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    if ros2:
        return T["std_msgs/msg/Header"](stamp=t, frame_id="cam")
    return T["std_msgs/msg/Header"](seq=seq, stamp=t, frame_id="cam")


def _image(T, hdr, img: np.ndarray, encoding: str):
    h, w = img.shape[:2]
    data = np.ascontiguousarray(img).view(np.uint8).ravel()
    return T["sensor_msgs/msg/Image"](
        header=hdr, height=h, width=w, encoding=encoding, is_bigendian=0,
        step=data.size // h, data=data,
    )  # fmt: skip


def _info(T, ros2: bool, hdr, K, D, w: int, h: int):
    roi = T["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    P = np.array([K[0], 0, K[2], 0, 0, K[4], K[5], 0, 0, 0, 1, 0], dtype=np.float64)
    geo = {"d": np.asarray(D, float), "k": np.asarray(K, float), "r": np.eye(3).ravel(), "p": P}
    if not ros2:
        geo = {k.upper(): v for k, v in geo.items()}
    return T["sensor_msgs/msg/CameraInfo"](
        header=hdr, height=h, width=w, distortion_model="plumb_bob", binning_x=0, binning_y=0,
        roi=roi, **geo,
    )  # fmt: skip


def _tum_layout_bag(folder: Path, out: Path, *, extra_colour: bool = False) -> None:
    """A bag with the topics of TUM's own ROS 1 bags from a TUM folder: rgb8 colour, 32FC1 depth
    (metres, raw / 5000 in float32) with their own stamps, CameraInfo with TUM's fr1 calibration."""
    from cans.imaging.sources.tum import TUM_INTRINSICS

    writer, ts, ros2 = _writer(out)
    T = ts.types
    ser = ts.serialize_cdr if ros2 else ts.serialize_ros1
    fx, fy, cx, cy = TUM_INTRINSICS[1]["K"]
    K = [fx, 0, cx, 0, fy, cy, 0, 0, 1]
    D = TUM_INTRINSICS[1]["distortion"]
    t_rgb, rgb_names = read_list(folder / "rgb.txt")
    t_depth, depth_names = read_list(folder / "depth.txt")
    writer.open()
    img_t = "sensor_msgs/msg/Image"
    c_rgb = writer.add_connection(TUM_BAG_TOPICS["rgb"], img_t, typestore=ts)
    c_depth = writer.add_connection(TUM_BAG_TOPICS["depth"], img_t, typestore=ts)
    c_info = writer.add_connection(
        TUM_BAG_TOPICS["info"], "sensor_msgs/msg/CameraInfo", typestore=ts
    )
    c_other = (
        writer.add_connection("/camera/rgb/image_mono", img_t, typestore=ts)
        if extra_colour
        else None
    )
    msgs = []
    for k, (t, name) in enumerate(zip(t_rgb, rgb_names, strict=True)):
        ns = round(t * 1e9)
        rgb = read_image(folder / name, "rgb")
        hdr = _header(T, ros2, ns, k)
        msgs.append((ns, c_rgb, ser(_image(T, hdr, rgb, "rgb8"), img_t)))
        info = _info(T, ros2, hdr, K, D, 640, 480)
        msgs.append((ns, c_info, ser(info, "sensor_msgs/msg/CameraInfo")))
        if c_other is not None:
            grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            msgs.append((ns, c_other, ser(_image(T, hdr, grey, "mono8"), img_t)))
    for k, (t, name) in enumerate(zip(t_depth, depth_names, strict=True)):
        ns = round(t * 1e9)
        raw = read_image(folder / name, "depth")
        depth = np.divide(raw, np.float32(5000.0), dtype=np.float32)
        depth[raw == 0] = np.nan  # TUM's bags mark missing depth with NaN
        msgs.append((ns, c_depth, ser(_image(T, _header(T, ros2, ns, k), depth, "32FC1"), img_t)))
    for ns, conn, data in sorted(msgs, key=lambda m: m[0]):
        writer.write(conn, ns, data)
    writer.close()


@pytest.mark.parametrize("bag_name", ["fr1_desk.bag", "fr1_desk_mcap"])
def test_tum_layout_bag_equals_tum_folder(tmp_path: Path, shared_data: Path, bag_name) -> None:
    folder = shared_data / "tum_fr1_desk"
    out = tmp_path / bag_name
    _tum_layout_bag(folder, out)
    q = "&".join(f"{k}={v}" for k, v in TUM_BAG_TOPICS.items() if k != "imu")
    with open_source(f"tum:{folder}") as tum, open_source(f"bag:{out}?{q}") as bag:
        a, b = list(tum), list(bag)
        assert bag.intrinsics == tum.intrinsics
        assert bag.raw_intrinsics.distortion == tum.raw_intrinsics.distortion
    assert len(a) == len(b) == 9  # pairs within 20 ms of the 11 + 11 images
    for f, g in zip(a, b, strict=True):
        assert abs(f.stamp_s - g.stamp_s) < 1e-6  # the bag's stamps are nanoseconds
        np.testing.assert_array_equal(g.rgb, f.rgb)
        # 32FC1 of raw / 5000 against the folder's float32 raw / 5000, both undistorted alike
        np.testing.assert_array_equal(g.depth_m, f.depth_m)
    # found automatically too
    with open_source(f"bag:{out}") as bag:
        assert bag.topics == {k: v for k, v in TUM_BAG_TOPICS.items() if k != "imu"}
        assert len(bag) == 9


# ---------------------------------------------------------------------------------------------
# Bad input


def test_two_colour_topics_need_a_choice(tmp_path: Path, shared_data: Path) -> None:
    out = tmp_path / "two.bag"
    _tum_layout_bag(shared_data / "tum_fr1_desk", out, extra_colour=True)
    with pytest.raises(
        InputError, match=r"2 candidate rgb topics .*image_color.*image_mono.*\?rgb="
    ):
        BagSource(out)
    with BagSource(f"{out}?rgb=/camera/rgb/image_mono") as src:
        f = next(iter(src))
        assert np.all(f.rgb[..., 0] == f.rgb[..., 1])  # mono8 as grey RGB


def _small_bag(
    path: Path, *, encoding: str = "rgb8", K=None, info: bool = True, depth: bool = True
):
    writer, ts, ros2 = _writer(path)
    T = ts.types
    ser = ts.serialize_cdr if ros2 else ts.serialize_ros1
    writer.open()
    img_t = "sensor_msgs/msg/Image"
    c = writer.add_connection("/cam/image", img_t, typestore=ts)
    cd = writer.add_connection("/cam/depth", img_t, typestore=ts) if depth else None
    ci = (
        writer.add_connection("/cam/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        if info
        else None
    )
    for k in range(3):
        ns = 10**9 + k * 33_000_000
        hdr = _header(T, ros2, ns, k)
        img = (
            np.full((8, 10, 3), 7 * k, np.uint8)
            if encoding in ("rgb8", "bgr8")
            else np.zeros((8, 10), np.uint16)
        )
        writer.write(c, ns, ser(_image(T, hdr, img, encoding), img_t))
        if cd is not None:
            writer.write(
                cd, ns, ser(_image(T, hdr, np.full((8, 10), 1.5, np.float32), "32FC1"), img_t)
            )
        if ci is not None:
            kk = K if K is not None else [5.0, 0, 4.5, 0, 5.0, 3.5, 0, 0, 1]
            writer.write(
                ci, ns, ser(_info(T, ros2, hdr, kk, [0.0] * 5, 10, 8), "sensor_msgs/msg/CameraInfo")
            )
    writer.close()


def test_small_bag_reads(tmp_path: Path) -> None:
    _small_bag(tmp_path / "ok.bag", encoding="bgr8")
    with BagSource(tmp_path / "ok.bag") as src:
        frames = list(src)
    assert [f.index for f in frames] == [0, 1, 2]
    assert frames[1].rgb[0, 0].tolist() == [7, 7, 7]
    assert frames[0].stamp_s == 1.0 and np.all(frames[0].depth_m == 1.5)


@pytest.mark.parametrize("suffix", [".bag", ".mcap"])
def test_no_colour_topic(tmp_path: Path, suffix: str) -> None:
    out = tmp_path / f"x{suffix}"
    writer, ts, ros2 = _writer(out)
    writer.open()
    c = writer.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
    from cans.imaging.sources.bag import _imu_msg

    msg = _imu_msg(ts.types, _header(ts.types, ros2, 10**9), np.array([1.0, 0, 0, 0, 0, 0, 9.8]))
    writer.write(
        c, 10**9, (ts.serialize_cdr if ros2 else ts.serialize_ros1)(msg, "sensor_msgs/msg/Imu")
    )
    writer.close()
    with pytest.raises(
        DataError, match=r"no colour \(Image rgb8/bgr8/mono8 .*topics: /imu \(sensor_msgs/msg/Imu\)"
    ):
        BagSource(out)


def test_unknown_encoding(tmp_path: Path) -> None:
    _small_bag(tmp_path / "enc.bag", encoding="bayer_rggb16", depth=False)
    with pytest.raises(DataError, match=r"/cam/image \('bayer_rggb16'\): expected rgb8"):
        BagSource(tmp_path / "enc.bag")


def test_missing_camera_info(tmp_path: Path) -> None:
    _small_bag(tmp_path / "noinfo.bag", info=False)
    with pytest.raises(
        DataError, match=r"no sensor_msgs/CameraInfo message for /cam/image; expected one"
    ):
        BagSource(tmp_path / "noinfo.bag")


def test_all_zero_camera_info(tmp_path: Path) -> None:
    _small_bag(tmp_path / "zero.bag", K=[0.0] * 9)
    with pytest.raises(
        DataError, match=r"/cam/camera_info: CameraInfo K is \[0.0, .*expected fx = K\[0\] > 0"
    ):
        BagSource(tmp_path / "zero.bag")


def test_named_topic_missing_or_wrong_type(tmp_path: Path) -> None:
    _small_bag(tmp_path / "n.bag")
    with pytest.raises(InputError, match=r"rgb=/nope: no such topic; topics: /cam/camera_info"):
        BagSource(f"{tmp_path / 'n.bag'}?rgb=/nope")
    with pytest.raises(InputError, match=r"depth=/cam/camera_info is a sensor_msgs/msg/CameraInfo"):
        BagSource(f"{tmp_path / 'n.bag'}?depth=/cam/camera_info")
    with pytest.raises(InputError, match=r"unknown key 'colour'"):
        parse_bag_arg("x.bag?colour=/a")


def test_not_a_bag(tmp_path: Path) -> None:
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"this is not a bag\n" * 50)
    with pytest.raises(
        DataError, match=r"junk.bag: .*ROS 1 bag|junk.bag: cannot read as a ROS bag"
    ):
        open_source(f"bag:{junk}")
    with pytest.raises(DataError, match="bag not found"):
        open_source(f"bag:{tmp_path / 'missing.bag'}")


@pytest.mark.parametrize(
    ("name", "storage", "where"),
    [
        ("cut.bag", None, "truncated at byte"),
        ("cut_ros2", None, "truncated at byte"),
        ("cut_db3", "sqlite3", "truncated at message"),
    ],
)
def test_truncated_bag_yields_frames_before_the_damage(
    tmp_path: Path, name: str, storage: str | None, where: str
) -> None:
    # 320x240: about two frames per 1 MiB chunk of rosbags' writers, so a cut keeps some chunks
    intr = Intrinsics(260.0, 260.0, 160.0, 120.0, 320, 240)
    frames = [
        RGBDFrame(
            index=k,
            stamp_s=1.0 + k / 30,
            rgb=np.full((240, 320, 3), k, np.uint8),
            depth_m=np.full((240, 320), 1.0 + k / 10, np.float32),
            intrinsics=intr,
        )  # fmt: skip
        for k in range(20)
    ]
    out = tmp_path / name
    write_bag(frames, out, **({"storage": storage} if storage else {}))
    file = out if out.suffix == ".bag" else next(out.glob("*.mcap")) if not storage else None
    file = file or next(out.glob("*.db3"))
    size = file.stat().st_size
    with file.open("r+b") as fh:
        fh.truncate(int(size * 0.6))
    with BagSource(out) as src:
        got = list(src)
        assert src.damage is not None and where in src.damage
    assert 0 < len(got) < 20
    for f, g in zip(frames, got, strict=False):
        np.testing.assert_array_equal(g.rgb, f.rgb)
        np.testing.assert_array_equal(g.depth_m, f.depth_m)


def test_compressed_depth_codec() -> None:
    rng = np.random.default_rng(0)
    d = rng.uniform(0.4, 6.0, (20, 30)).astype(np.float32)
    d[3, 4] = 0
    fmt, data = encode_compressed_depth(d, "16UC1")
    assert fmt == "16UC1; compressedDepth png"
    back = decode_compressed_depth(fmt, data)
    assert np.abs(back - d).max() <= 0.0005 + 1e-6 and back[3, 4] == 0
    fmt, data = encode_compressed_depth(d, "32FC1")
    back = decode_compressed_depth(fmt, data)
    assert back[3, 4] == 0
    ok = d > 0
    assert np.all(np.abs(back[ok] - d[ok]) <= 0.5 * d[ok].astype(float) ** 2 / 10100 + 1e-5)
    with pytest.raises(DataError, match=r"compressedDepth format '16UC1; compressedDepth rvl'"):
        decode_compressed_depth("16UC1; compressedDepth rvl", data)


def test_write_bag_refuses_existing_and_bad_options(tmp_path: Path, synthetic_frames) -> None:
    out = tmp_path / "a.bag"
    write_bag(synthetic_frames[:1], out)
    with pytest.raises(DataError, match="exists already"):
        write_bag(synthetic_frames[:1], out)
    with pytest.raises(InputError, match="compression"):
        write_bag(synthetic_frames[:1], tmp_path / "b.bag", compression="webp")
    with pytest.raises(InputError, match="no frames"):
        write_bag([], tmp_path / "c.bag")
    assert not (tmp_path / "c.bag").exists()


def test_skip_bad_frames(tmp_path: Path, synthetic_frames) -> None:
    out = tmp_path / "s.bag"
    write_bag(synthetic_frames, out, compression="jpeg")
    # damage one JPEG in place: same length, so the bag's structure stays readable
    blob = bytearray(out.read_bytes())
    at = blob.find(b"\xff\xd8\xff")
    blob[at : at + 200] = b"\x00" * 200
    out.write_bytes(bytes(blob))
    with BagSource(out) as src, pytest.raises(DataError, match="does not decode; expected JPEG"):
        list(src)
    cfg = load_config(None, ["imaging.sources.skip_bad=true"])
    with BagSource(out, cfg) as src:
        got = list(src)
        assert src.skipped == 1
    assert [f.index for f in got] == list(range(FRAMES - 1))
    assert math.isclose(got[0].stamp_s, synthetic_frames[1].stamp_s, abs_tol=1e-9)
