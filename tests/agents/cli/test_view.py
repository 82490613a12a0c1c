"""The rerun viewer: ``cans view`` and the viz agent write recordings that rerun's own reader
(``rerun.chunk.RrdReader``) reads back with the expected entities and counts; without the
extra, ``--viz`` says how to install it."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.agents.cli import main
from cans.agents.nodes.viz import INSTALL_HINT, VizAgent, parse_viz_target, viewer_executable
from cans.agents.runtime.agent import RunContext
from cans.agents.runtime.bus import InProcessBus, Topic
from cans.agents.runtime.messages import RGBDFrameMsg, SlamStateMsg
from cans.config import DataError, InputError, load_config
from cans.imaging.sources.synthetic import SyntheticSource
from cans.imaging.sources.tum import tum_pose_line
from cans.kvdb.store import Store
from cans.slam.evaluation import read_tum_trajectory

N = 12


def _rrd(path: Path, *, streamed: bool = False) -> tuple[Counter, dict]:
    """Rows per entity, and per entity the last record batch (as Python values).

    ``streamed``: a file a viewer wrote with ``--save`` as the data came in, which has no
    footer (rerun warns, then scans the whole file)."""
    import warnings

    from rerun.chunk import RrdReader
    from rerun.error_utils import RerunWarning

    rows: Counter = Counter()
    last: dict = {}
    with warnings.catch_warnings():
        if streamed:
            warnings.filterwarnings("ignore", "RRD file has no footer", RerunWarning)
        reader = RrdReader(path)
    for chunk in reader.stream():
        rows[chunk.entity_path] += chunk.num_rows
        batch = chunk.to_record_batch()
        # log_time and stamp (ns) do not convert to datetime without pandas
        last[chunk.entity_path] = {
            n: batch.column(n).to_pylist()
            for n in batch.schema.names
            if n not in ("log_time", "stamp")
        }
    return rows, last


def _run_folder(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    t = np.arange(N) / 30.0
    pos = np.column_stack([np.cos(t), np.sin(t), np.full(N, 1.2)])
    quat = Rotation.from_euler("z", t[:, None]).as_quat()
    (run / "trajectory.tum").write_text(
        "".join(tum_pose_line(t[k], pos[k], quat[k]) + "\n" for k in range(N))
    )
    (run / "groundtruth.txt").write_text(
        "".join(tum_pose_line(t[k], pos[k] + 0.01, quat[k]) + "\n" for k in range(N))
    )
    feats = []
    for i, kind in ((3, "ellipsoid"), (5, "ellipsoid"), (9, "prism")):
        feats.append(
            {"id": i, "kind": kind, "centroid": [i * 0.1, 0.0, 0.5], "axes": [0.2, 0.1, 0.05],
             "quat_xyzw": [0.0, 0.0, 0.0, 1.0], "means": {"R": 10.0, "G": 200.0, "B": 30.0}}
        )  # fmt: skip
    # two areas of interest: a flat one turned 90 degrees about z, a steep one (codes of the
    # default imaging.areas.classes: flat 0, steep 2)
    for i, code, quat in ((11, 0.0, [0.0, 0.0, 0.7071068, 0.7071068]), (12, 2.0, [0, 0, 0, 1])):
        feats.append(
            {"id": i, "kind": "area", "centroid": [1.0, float(i), 0.0], "axes": [0.8, 0.5, 0.01],
             "quat_xyzw": quat, "means": {"R": 90.0, "area_class": code}}
        )  # fmt: skip
    (run / "map.json").write_text(json.dumps({"features": feats}))
    lines = ["frame,stage,ms"] + [
        f"{k},{s},{k + 1}.5" for k in range(N) for s in ("imaging", "total")
    ]
    (run / "timing.csv").write_text("\n".join(lines) + "\n")
    return run


def test_view_saves_a_recording_rerun_reads_back(tmp_path: Path, capsys) -> None:
    run = _run_folder(tmp_path)
    rrd = tmp_path / "run.rrd"
    assert main(["view", str(run), "--viz", f"save:{rrd}"]) == 0
    out = capsys.readouterr().out
    assert "12 poses, 2 ellipsoids, 1 prisms, 2 areas" in out and "ground truth (12 poses)" in out
    rows, last = _rrd(rrd)
    assert rows["/world/camera"] == N  # one pose per frame on the frame timeline
    assert rows["/timing/imaging"] == N and rows["/timing/total"] == N
    assert rows["/world/map/ellipsoids"] == 1 and rows["/world/map/prisms"] == 1
    ell = last["/world/map/ellipsoids"]
    assert len(ell["Ellipsoids3D:centers"][0]) == 2
    assert ell["Ellipsoids3D:labels"][0] == ["3", "5"]
    assert last["/world/map/prisms"]["Boxes3D:labels"][0] == ["9"]
    areas = last["/world/areas"]
    assert areas["Boxes3D:labels"][0] == ["flat 11", "steep 12"]
    assert np.allclose(areas["Boxes3D:centers"][0], [[1.0, 11.0, 0.0], [1.0, 12.0, 0.0]])
    assert np.allclose(areas["Boxes3D:half_sizes"][0], [[0.8, 0.5, 0.01]] * 2)
    q = np.array(areas["Boxes3D:quaternions"][0])
    assert np.allclose(np.abs(q[0]), [0, 0, 0.7071068, 0.7071068], atol=1e-6)
    colours = areas["Boxes3D:colors"][0]
    assert colours[0] != colours[1]  # one colour per class
    est = last["/world/trajectory/estimated"]["LineStrips3D:strips"][0]
    assert len(est) == 1 and len(est[0]) == N
    gt = np.array(last["/world/trajectory/ground_truth"]["LineStrips3D:strips"][0][0])
    est_pts = np.array(est[0])
    assert np.abs(gt - est_pts).max() < 1e-3  # aligned to the estimate (Umeyama)
    assert last["/world/camera"]["frame"][-1] == N - 1


def test_viz_agent_logs_the_bus(tmp_path: Path) -> None:
    cfg = load_config(
        None,
        [
            "launch.viz.target=save:viz.rrd",
            "launch.viz.image_every=2",
            "launch.viz.image_scale=0.25",
        ],
    )
    store = Store(["x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw"])
    store.add(
        [[0.0, 0.0, 1.0, 0.1, 0.1, 0.1, 0.0, 0.0, 0.0, 1.0]] * 2, None, ["ellipsoid", "prism"]
    )
    bus = InProcessBus(cfg.bus)
    agent = VizAgent(bus, RunContext(config=cfg, out_dir=tmp_path, store=store, run_id="t"))
    agent.setup()
    frames = list(SyntheticSource(1, frames=4, width=160, height=120))
    for k, fr in enumerate(frames):
        bus.publish(Topic.RGBD, RGBDFrameMsg.from_frame(fr))
        bus.publish(
            Topic.STATE,
            SlamStateMsg(
                stamp_s=fr.stamp_s, position_m=np.array([k * 0.1, 0, 0]), velocity_mps=np.zeros(3),
                quat_xyzw=np.array([0.0, 0, 0, 1]), angular_rate_rps=np.zeros(3),
                covariance=np.eye(12),
            ),
        )  # fmt: skip
        assert agent.step(float(k))
    agent.close()
    bus.close()
    rows, last = _rrd(tmp_path / "viz.rrd")
    assert rows["/world/camera/image/rgb"] == 2  # every second frame
    assert rows["/world/camera/image/depth"] == 2
    assert rows["/world/camera"] == 4
    assert len(last["/world/trajectory/estimated"]["LineStrips3D:strips"][-1][0]) == 4
    assert rows["/world/map/ellipsoids"] >= 1 and rows["/world/map/prisms"] >= 1
    buf = last["/world/camera/image/rgb"]["Image:format"][-1][0]
    assert (buf["width"], buf["height"]) == (40, 30)  # 0.25 of 160 x 120


def test_viz_targets() -> None:
    assert parse_viz_target("spawn") == ("spawn", None)
    assert parse_viz_target("save:a/b.rrd") == ("save", "a/b.rrd")
    assert parse_viz_target("connect") == ("connect", "rerun+http://127.0.0.1:9876/proxy")
    assert parse_viz_target("connect:10.0.0.2:9000") == (
        "connect",
        "rerun+http://10.0.0.2:9000/proxy",
    )
    with pytest.raises(InputError, match="expected spawn, save:FILE.rrd or connect"):
        parse_viz_target("show")


def test_without_the_extra_viz_says_how_to_install(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError
    code = main(
        [
            "run",
            "--source",
            "synthetic",
            "--frames",
            "1",
            "--out",
            str(tmp_path / "r"),
            "--viz",
            "spawn",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and INSTALL_HINT in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()  # nothing ran
    code = main(["view", str(_run_folder(tmp_path)), "--viz", "save:x.rrd"])
    assert code == 2 and "pip install 'cans[viz]'" in capsys.readouterr().err


@pytest.mark.timeout(300)
def test_lockstep_run_with_viz_saves_images_and_labels(tmp_path: Path, capsys) -> None:
    run = tmp_path / "r"
    rrd = tmp_path / "r.rrd"
    assert (
        main(
            [
                "run",
                "--source",
                "synthetic:1",
                "--frames",
                "12",
                "--out",
                str(run),
                "--viz",
                f"save:{rrd}",
            ]
        )
        == 0
    )
    rows, _ = _rrd(rrd)
    assert rows["/world/camera"] == 12
    assert rows["/world/camera/image/rgb"] == 2 and rows["/world/camera/image/depth"] == 2  # 0, 10
    out = tmp_path / "v.rrd"
    assert main(["view", str(run), "--viz", f"save:{out}", "--images", "4", "--labels"]) == 0
    assert "3 frames of images" in capsys.readouterr().out
    rows, last = _rrd(out)
    assert rows["/world/camera/image/labels"] == 3  # frames 0, 4, 8
    assert rows["/world/camera/image"] == 3  # the pinhole of each


# --------------------------------------------------------------------------- live viewers
# ``--viz connect:HOST:PORT`` and ``--viz spawn[:PORT]`` against a real rerun viewer process:
# rerun's own binary (installed with rerun-sdk) run headless with ``--save`` listens on a
# loopback port and writes what it receives to an .rrd file that rerun's reader reads back.
# For ``spawn``, a ``rerun`` wrapper first on PATH adds ``--save`` to the command line rerun's
# ``spawn`` builds, so the spawned viewer needs no display.

RERUN = viewer_executable()
needs_viewer = pytest.mark.skipif(RERUN is None, reason="the rerun viewer binary is not installed")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f"no viewer listening on 127.0.0.1:{port} after {timeout_s} s")


def _stop(pid: int) -> None:
    """SIGINT (rerun then closes its .rrd), SIGKILL if it lingers."""
    try:
        os.kill(pid, signal.SIGINT)
    except ProcessLookupError:
        return
    end = time.monotonic() + 10.0
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        try:  # our child: reap it, or it stays a zombie that kill(0) still finds
            if os.waitpid(pid, os.WNOHANG)[0] == pid:
                return
        except ChildProcessError:
            pass
        time.sleep(0.1)
    os.kill(pid, signal.SIGKILL)


@needs_viewer
@pytest.mark.timeout(120)
def test_connect_streams_the_run_to_a_running_viewer(tmp_path: Path, capsys) -> None:
    run = _run_folder(tmp_path)
    port = _free_port()
    got = tmp_path / "received.rrd"
    viewer = subprocess.Popen(
        [RERUN, "--port", str(port), "--save", str(got)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        _wait_listening(port)
        assert main(["view", str(run), "--viz", f"connect:127.0.0.1:{port}", "--images", "0"]) == 0
        assert "12 poses, 2 ellipsoids, 1 prisms" in capsys.readouterr().out
    finally:
        _stop(viewer.pid)
        viewer.wait(timeout=10)
    rows, last = _rrd(got, streamed=True)
    assert rows["/world/camera"] == N
    assert rows["/world/map/ellipsoids"] == 1 and rows["/world/map/prisms"] == 1
    assert last["/world/map/ellipsoids"]["Ellipsoids3D:labels"] == [["3", "5"]]


@needs_viewer
@pytest.mark.timeout(120)
def test_spawn_starts_the_viewer_found_beside_python(tmp_path: Path, capsys, monkeypatch) -> None:
    run = _run_folder(tmp_path)
    port = _free_port()
    got = tmp_path / "spawned.rrd"
    pid_file = tmp_path / "viewer.pid"
    wrapper_dir = tmp_path / "bin"
    wrapper_dir.mkdir()
    wrapper = wrapper_dir / "rerun"
    wrapper.write_text(f'#!/bin/sh\necho $$ > "{pid_file}"\nexec "{RERUN}" "$@" --save "{got}"\n')
    wrapper.chmod(0o755)
    monkeypatch.setenv("PATH", f"{wrapper_dir}{os.pathsep}{os.environ.get('PATH', '')}")
    monkeypatch.setenv("DISPLAY", ":cans-test")  # never opened: --save runs without a window
    try:
        assert main(["view", str(run), "--viz", f"spawn:{port}", "--images", "0"]) == 0
        assert "12 poses" in capsys.readouterr().out
    finally:
        if pid_file.is_file():
            _stop(int(pid_file.read_text()))
    rows, _ = _rrd(got, streamed=True)
    assert rows["/world/camera"] == N and rows["/world/map/prisms"] == 1


def test_spawn_without_a_display_is_one_line(tmp_path: Path, capsys, monkeypatch) -> None:
    run = _run_folder(tmp_path)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux's")
    assert main(["view", str(run), "--viz", "spawn"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no display" in err[0] and "save:FILE.rrd" in err[0]


def test_connect_to_nothing_is_a_clear_error(tmp_path: Path) -> None:
    from cans.agents.nodes.viz import flush_recording, open_recording

    rec = open_recording(f"connect:127.0.0.1:{_free_port()}")
    rec.log("x", __import__("rerun").Points3D([[0.0, 0.0, 0.0]]))
    with pytest.raises(DataError, match="not reachable"):
        flush_recording(rec, "connect")


def test_view_draws_loop_closures_between_the_keyframes_poses(tmp_path: Path, capsys) -> None:
    run = _run_folder(tmp_path)
    t = read_tum_trajectory(run / "trajectory.tum")
    recs = [
        {"key": 9, "anchor": 1, "stamp_s": float(t.stamps_s[9]),
         "anchor_stamp_s": float(t.stamps_s[1]), "inliers": 7},
        {"key": 11, "anchor": 2, "stamp_s": float(t.stamps_s[11]), "anchor_stamp_s": 99.0},
        {"key": "x"},
    ]  # fmt: skip
    (run / "loops.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    rrd = tmp_path / "loops.rrd"
    assert main(["view", str(run), "--viz", f"save:{rrd}", "--images", "0"]) == 0
    assert "1 loop closures" in capsys.readouterr().out  # no pose at 99 s; a malformed line
    rows, last = _rrd(rrd)
    strips = last["/world/loop_closures"]["LineStrips3D:strips"][0]
    assert len(strips) == 1
    np.testing.assert_allclose(strips[0], [t.positions_m[9], t.positions_m[1]], atol=1e-6)
    assert last["/world/loop_closures"]["LineStrips3D:labels"] == [["9→1"]]


def test_the_live_view_shows_the_corrected_pose() -> None:
    from cans.agents.nodes.viz import corrected_pose

    C = Rotation.from_euler("z", 30, degrees=True)
    st = SlamStateMsg(
        stamp_s=1.0, position_m=[1.0, 0.0, 0.0], velocity_mps=np.zeros(3),
        quat_xyzw=[0.0, 0.0, 0.0, 1.0], angular_rate_rps=np.zeros(3), covariance=np.eye(12),
        correction_position_m=[0.0, 0.0, 0.5], correction_quat_xyzw=C.as_quat(),
    )  # fmt: skip
    p, q = corrected_pose(st)
    np.testing.assert_allclose(p, [np.cos(np.pi / 6), np.sin(np.pi / 6), 0.5], atol=1e-12)
    np.testing.assert_allclose(abs(np.dot(q, C.as_quat())), 1.0, atol=1e-12)
