"""OpenNI2 sources: the real Kinect recording, the library folder, errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cans.config import DataError, load_config
from cans.imaging.sources import open_source
from cans.imaging.sources.openni import OpenNISource, find_libopenni2, openni_redist_dir

pytestmark = pytest.mark.timeout(120)

ONI = "openni_oni_kinect/test.oni"


@pytest.fixture(scope="module")
def oni_frames(shared_data: Path):
    try:
        find_libopenni2()
    except DataError as exc:
        pytest.skip(str(exc))
    with open_source(f"oni:{shared_data / ONI}") as src:
        frames = list(src)
        info = (src.frame_counts, src.dropped, src.intrinsics)
    return frames, info


def test_reads_every_frame_without_hanging(oni_frames) -> None:
    frames, (counts, dropped, intr) = oni_frames
    # SOURCE.md: 12 depth and 12 colour frames in the file, 30 fps, depth 0..4581 mm.
    assert counts == (12, 12)
    assert 10 <= len(frames) <= 12 and dropped == 12 - len(frames)
    assert [f.index for f in frames] == list(range(len(frames)))
    stamps = np.array([f.stamp_s for f in frames])
    assert np.all(np.diff(stamps) > 0.02) and stamps[-1] <= 0.378742
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.depth_scale) == (525, 525, 319.5, 239.5, 1000)
    for f in frames:
        assert f.rgb.shape == (480, 640, 3) and f.depth_m.shape == (480, 640)
        assert 0.74 < f.valid_depth_fraction < 0.79  # SOURCE.md: about 76.5 % non-zero
        assert f.depth_m.max() <= 4.581 + 1e-6
        # millimetre steps: metres * 1000 are integers
        mm = f.depth_m[f.depth_m > 0] * 1000.0
        assert np.abs(mm - np.rint(mm)).max() < 1e-3
        assert f.T_world_camera_gt is None


def test_frame_limit_and_repeat_opening(shared_data: Path, oni_frames) -> None:
    frames, _ = oni_frames
    with open_source(f"oni:{shared_data / ONI}", frames=3) as src:
        got = list(src)
    assert len(got) == 3
    for a, b in zip(frames, got, strict=False):  # manual playback: the same frames every time
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        assert a.stamp_s == b.stamp_s


def test_camera_json_beside_the_file_wins(shared_data: Path, tmp_path: Path, oni_frames) -> None:
    oni = tmp_path / "rec.oni"
    shutil.copyfile(shared_data / ONI, oni)
    cam = {"fx": 580.0, "fy": 581.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    (tmp_path / "camera.json").write_text(json.dumps(cam))
    src = OpenNISource(str(oni), load_config(), is_file=True)
    try:
        assert (src.intrinsics.fx, src.intrinsics.fy, src.intrinsics.depth_scale) == (
            580,
            581,
            1000,
        )
    finally:
        src.close()


def test_bad_files(tmp_path: Path, oni_frames) -> None:
    with pytest.raises(DataError, match="not found"):
        open_source(f"oni:{tmp_path / 'none.oni'}")
    junk = tmp_path / "junk.oni"
    junk.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(DataError, match="junk.oni"):
        open_source(f"oni:{junk}")


def test_redist_dir_layout(tmp_path: Path) -> None:
    try:
        lib = find_libopenni2()
    except DataError as exc:
        pytest.skip(str(exc))
    root = openni_redist_dir(tmp_path / "cache")
    assert (root / "libOpenNI2.so").resolve() == lib.resolve()
    drivers = sorted(p.name for p in (root / "OpenNI2" / "Drivers").iterdir())
    installed = sorted(p.name for p in (lib.parent / "OpenNI2" / "Drivers").glob("lib*.so*"))
    assert drivers == installed and "libOniFile.so.0" in drivers
    assert openni_redist_dir(tmp_path / "cache") == root  # idempotent


def test_missing_runtime_says_how_to_install(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="apt-get install libopenni2-0"):
        find_libopenni2([str(tmp_path / "*" / "libOpenNI2.so.0")])
    fake = tmp_path / "lib" / "libOpenNI2.so.0"
    fake.parent.mkdir()
    fake.write_bytes(b"")
    (tmp_path / "lib" / "OpenNI2" / "Drivers").mkdir(parents=True)
    with pytest.raises(DataError, match="no OpenNI2 drivers"):
        openni_redist_dir(tmp_path / "cache", lib=fake)


def test_openni_uri_errors_and_file_uri(shared_data: Path, oni_frames) -> None:
    with pytest.raises(DataError, match="bogus://x"):
        open_source("openni:bogus://x")
    frames, _ = oni_frames
    with open_source(f"openni:{shared_data / ONI}") as src:  # a URI naming a recording
        assert src.is_file and len(src) == 12
        got = list(src)
    assert len(got) == len(frames)
