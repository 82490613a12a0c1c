"""``cans sources inspect|export`` with ROS bags: topic listing, ``--bench``, the export round
trip (TUM folder → bag → same frames), and the one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cans.agents.cli import main
from cans.agents.cli.sources import INSPECT_KEYS
from cans.imaging.sources import open_source


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(
    "out_name, extra",
    [("x.bag", []), ("x_ros2", ["--compression", "png", "--depth-encoding", "16UC1"])],
)
def test_export_bag_round_trip(capsys, tmp_path: Path, out_name: str, extra) -> None:
    tum = tmp_path / "tum"
    code, _, err = _run(
        capsys, "sources", "export", "synthetic:2", "--frames", "3", "--out", str(tum)
    )
    assert code == 0, err
    bag = tmp_path / out_name
    code, out, err = _run(
        capsys, "sources", "export", f"tum:{tum}", "--format", "bag", "--out", str(bag), *extra
    )
    assert code == 0, err
    assert "wrote 3 frames" in out
    with open_source(f"tum:{tum}") as a, open_source(f"bag:{bag}") as b:
        for f, g in zip(a, b, strict=True):
            np.testing.assert_array_equal(f.rgb, g.rgb)
            tol = 0.0005 + 1e-6 if extra else 0.0
            assert np.abs(f.depth_m - g.depth_m).max() <= tol
            assert abs(f.stamp_s - g.stamp_s) < 1e-9


def test_inspect_bag_lists_topics_and_json(capsys, tmp_path: Path) -> None:
    bag = tmp_path / "s.bag"
    code, _, err = _run(
        capsys,
        "sources",
        "export",
        "synthetic:1",
        "--frames",
        "2",
        "--format",
        "bag",
        "--out",
        str(bag),
    )
    assert code == 0, err
    code, out, err = _run(capsys, "sources", "inspect", f"bag:{bag}")
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].split() == ["topic", "type", "count"]
    assert "/camera/rgb/image_color  sensor_msgs/msg/Image       2" in out
    assert "frames            2 (skipped 0)" in out
    code, out, err = _run(capsys, "sources", "inspect", f"bag:{bag}", "--json")
    got = json.loads(out)
    assert tuple(got)[: len(INSPECT_KEYS)] == INSPECT_KEYS
    assert got["damage"] is None
    assert {
        "topic": "/imu",
        "type": "sensor_msgs/msg/Imu",
        "count": got["topics"][-1]["count"],
    } in got["topics"]
    assert got["frames"] == 2 and got["has_ground_truth"] is False


def test_inspect_bench_json(capsys, tmp_path: Path) -> None:
    bag = tmp_path / "b.bag"
    _run(
        capsys,
        "sources",
        "export",
        "synthetic:1",
        "--frames",
        "3",
        "--format",
        "bag",
        "--out",
        str(bag),
    )
    code, out, err = _run(capsys, "sources", "inspect", f"bag:{bag}", "--bench", "--json")
    assert code == 0, err
    got = json.loads(out)
    assert got["frames"] == 3 and got["imaging_frames"] == 2
    assert got["read_fps"] > 0 and got["imaging_fps"] > 0 and got["ratio"] > 0


def test_ambiguous_bag_shows_topics_then_one_error_line(capsys, tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    bag = tmp_path / "two.bag"
    w = Writer(bag)
    w.open()
    T = ts.types
    for topic in ("/a/image", "/b/image"):
        c = w.add_connection(topic, "sensor_msgs/msg/Image", typestore=ts)
        hdr = T["std_msgs/msg/Header"](
            seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="c"
        )
        img = T["sensor_msgs/msg/Image"](
            header=hdr, height=2, width=2, encoding="rgb8", is_bigendian=0, step=6,
            data=np.zeros(12, np.uint8),
        )  # fmt: skip
        w.write(c, 10**9, ts.serialize_ros1(img, "sensor_msgs/msg/Image"))
    w.close()
    code, out, err = _run(capsys, "sources", "inspect", f"bag:{bag}")
    assert code == 2
    assert "/a/image" in out and "/b/image" in out  # the listing comes first
    assert len(err.strip().splitlines()) == 1
    assert "2 candidate rgb topics (/a/image, /b/image); choose one with bag:FILE?rgb=TOPIC" in err


def test_export_bag_refuses_an_existing_output(capsys, tmp_path: Path) -> None:
    bag = tmp_path / "e.bag"
    bag.write_bytes(b"")
    code, _, err = _run(
        capsys,
        "sources",
        "export",
        "synthetic:1",
        "--frames",
        "1",
        "--format",
        "bag",
        "--out",
        str(bag),
    )
    assert code == 2 and "exists already" in err


@pytest.mark.timeout(300)
def test_run_over_a_bag_then_view_it(capsys, tmp_path: Path, shared_data: Path) -> None:
    """The whole system over a bag made from a TUM folder (raw images, distortion in the
    CameraInfo), then the run in a saved rerun recording."""
    bag = tmp_path / "desk.bag"
    folder = shared_data / "tum_fr1_desk"
    code, _, err = _run(
        capsys, "sources", "export", f"tum:{folder}", "--format", "bag", "--out", str(bag),
        "--set", "imaging.sources.undistort=false",
    )  # fmt: skip
    assert code == 0, err
    run = tmp_path / "run"
    code, out, err = _run(
        capsys, "run", "--source", f"bag:{bag}", "--out", str(run), "--frames", "3"
    )
    assert code == 0, err
    assert json.loads(out)["frames"] == 3
    lines = [ln for ln in (run / "trajectory.tum").read_text().splitlines() if ln.strip()]
    assert len(lines) == 3
    with open_source(f"tum:{folder}", frames=3) as src:
        stamps = [f.stamp_s for f in src]
    assert [round(float(ln.split()[0]), 6) for ln in lines] == [round(t, 6) for t in stamps]
    code, out, err = _run(capsys, "view", str(run), "--viz", f"save:{tmp_path / 'r.rrd'}")
    assert code == 0, err
    assert "3 poses" in out and (tmp_path / "r.rrd").stat().st_size > 0


def _frames_320(n: int):
    from cans.imaging.frames import Intrinsics, RGBDFrame

    intr = Intrinsics(260.0, 260.0, 160.0, 120.0, 320, 240)
    return [
        RGBDFrame(
            index=k,
            stamp_s=1.0 + k / 30,
            rgb=np.full((240, 320, 3), k, np.uint8),
            depth_m=np.full((240, 320), 1.0 + k / 10, np.float32),
            intrinsics=intr,
        )  # fmt: skip
        for k in range(n)
    ]


def test_inspect_a_truncated_bag_says_where_it_stopped(capsys, tmp_path: Path) -> None:
    from cans.imaging.sources.bag import write_bag

    bag = tmp_path / "cut.bag"
    write_bag(_frames_320(20), bag)
    size = bag.stat().st_size
    with bag.open("r+b") as fh:
        fh.truncate(size // 2)
    code, out, err = _run(capsys, "sources", "inspect", f"bag:{bag}")
    assert code == 0, err
    frames = int(out.split("frames            ")[1].split()[0])
    assert 0 < frames < 20
    assert f"stopped early     {bag}: damaged or truncated at byte" in out
    assert f"of {size // 2}" in out


def test_a_truncated_db3_is_read_up_to_the_damage(capsys, tmp_path: Path) -> None:
    from cans.imaging.sources.bag import write_bag

    bag = tmp_path / "d"
    write_bag(_frames_320(6), bag, storage="sqlite3")
    db = next(bag.glob("*.db3"))
    with db.open("r+b") as fh:
        fh.truncate(db.stat().st_size // 2)
    code, out, _ = _run(capsys, "sources", "inspect", f"bag:{bag}")
    assert code == 0
    frames = int(out.split("frames            ")[1].split()[0])
    assert 0 < frames < 6
    assert f"stopped early     {db}: damaged or truncated at message" in out


def test_a_db3_cut_inside_its_tables_is_one_line(capsys, tmp_path: Path) -> None:
    from cans.imaging.sources.bag import write_bag

    bag = tmp_path / "d"
    write_bag(_frames_320(6), bag, storage="sqlite3")
    db = next(bag.glob("*.db3"))
    with db.open("r+b") as fh:
        fh.truncate(4096)  # the first page only: no topics table left
    code, _, err = _run(capsys, "sources", "inspect", f"bag:{bag}")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "cannot read its topics table" in err
