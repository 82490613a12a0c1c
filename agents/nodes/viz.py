"""The viz agent and the rerun logging of CANS's outputs (optional extra ``cans[viz]``).

:class:`RunLogger` turns CANS records into rerun entities (world frame z up, metres):

==============================  ===============================================================
``world/camera``                the camera pose (``Transform3D``) and its pinhole
``world/camera/image/rgb``      colour, ``…/depth`` depth (metres), ``…/labels`` segment labels
                                (decimated: every ``image_every``-th frame, scaled by
                                ``image_scale``)
``world/trajectory/estimated``  the estimated camera path (``LineStrips3D``)
``world/trajectory/ground_truth``  the ground truth, aligned to the estimate, when known
``world/map/ellipsoids``        ellipsoids (``Ellipsoids3D``) labelled with their ids
``world/map/prisms``            prisms as boxes (``Boxes3D``) labelled with their ids
``world/loop_closures``         a segment between the two keyframes of each loop closure
``world/map/merges``            a segment from each merged feature to the one it merged into
``world/plan``                  the latest planned trajectory (``LineStrips3D``)
``world/areas``                 areas of interest (oriented boxes: in-plane half extents and
                                half thickness) coloured by class, labelled "<class> <id>"
``timing/<stage>``              stage times per frame, milliseconds (``Scalars``)
==============================  ===============================================================

Timelines: ``frame`` (frame index) and ``stamp`` (the source's seconds).

:func:`log_run_folder` logs a finished run folder (``cans view``); :class:`VizAgent` logs the
bus of a realtime run at its own rate (``trigger = "rate"``), taking the newest message of each
topic, so it never slows the pipeline: rerun sends from its own thread, and the agent is a
process of its own.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cans.agents.runtime.agent import Agent
from cans.agents.runtime.bus import Topic
from cans.config.errors import ConfigError, DataError, InputError

__all__ = [
    "INSTALL_HINT",
    "RunLogger",
    "VizAgent",
    "import_rerun",
    "log_run_folder",
    "corrected_pose",
    "flush_recording",
    "open_recording",
    "parse_viz_target",
    "viewer_executable",
]

_log = logging.getLogger(__name__)

#: What to do when rerun is not installed.
INSTALL_HINT = (
    "the viewer needs the optional extra 'viz' (rerun-sdk): pip install 'cans[viz]' "
    "(or pip install 'rerun-sdk>=0.24')"
)


def import_rerun():
    """The ``rerun`` module, or :class:`ConfigError` saying how to install it."""
    try:
        import rerun
    except ImportError:
        raise ConfigError(INSTALL_HINT) from None
    return rerun


def parse_viz_target(target: str) -> tuple[str, str | None]:
    """``spawn[:PORT]`` | ``save:FILE.rrd`` | ``connect[:ADDR]`` as (mode, argument).

    ``PORT`` is the spawned viewer's gRPC port (default 9876, rerun's); ``ADDR`` is
    ``HOST:PORT`` (a viewer's gRPC port, default ``127.0.0.1:9876``) or a full
    ``rerun+http://…/proxy`` URL.

    Raises
    ------
    InputError
        Another form, ``save:`` without a file, or a port that is not 1–65535.
    """
    mode, sep, arg = str(target).partition(":")
    if mode == "spawn":
        if not sep:
            return "spawn", None
        if not arg.isdigit() or not 0 < int(arg) < 65536:
            raise InputError(f"--viz {target!r}: expected spawn or spawn:PORT (1-65535)")
        return "spawn", arg
    if mode == "save":
        if not arg:
            raise InputError("--viz save:FILE.rrd needs a file name")
        return "save", arg
    if mode == "connect":
        addr = arg or "127.0.0.1:9876"
        return "connect", addr if "://" in addr else f"rerun+http://{addr}/proxy"
    raise InputError(f"--viz {target!r}: expected spawn, save:FILE.rrd or connect[:HOST:PORT]")


def open_recording(target: str, name: str = "cans", *, recording_id: str | None = None):
    """A rerun ``RecordingStream`` sending to ``target`` (:func:`parse_viz_target`)."""
    rr = import_rerun()
    mode, arg = parse_viz_target(target)
    rec = rr.RecordingStream(name, recording_id=recording_id)
    try:
        if mode == "save":
            Path(arg).parent.mkdir(parents=True, exist_ok=True)
            rec.save(arg)
        elif mode == "connect":
            rec.connect_grpc(arg)
        else:
            if sys.platform.startswith("linux") and not (
                os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            ):
                raise DataError(
                    f"--viz {target}: no display (DISPLAY and WAYLAND_DISPLAY are not set) for "
                    "a viewer window; use save:FILE.rrd, or connect:HOST:PORT to a viewer "
                    "running elsewhere"
                )
            kwargs: dict[str, Any] = {"port": int(arg) if arg else 9876, "recording": rec}
            exe = viewer_executable()
            if exe is not None:
                kwargs["executable_path"] = exe
            rr.spawn(**kwargs)
    except DataError:
        raise
    except Exception as exc:  # rerun raises its own kinds (no viewer binary, no display...)
        raise DataError(f"--viz {target}: cannot open the recording: {exc}") from exc
    return rec


def flush_recording(recording: Any, target: str) -> None:
    """Wait until ``recording`` has sent everything; :class:`DataError` when the viewer it
    sends to cannot be reached (a spawned viewer that found no display exits at once, a
    ``connect`` address where nothing listens)."""
    try:
        recording.flush()
    except Exception as exc:  # rerun's RuntimeError "gRPC has been unable to connect ..."
        spawned = str(target).startswith("spawn")
        hint = " (a spawned viewer needs a display; try save:FILE.rrd)" if spawned else ""
        raise DataError(f"--viz {target}: the viewer is not reachable{hint}: {exc}") from None


def viewer_executable() -> str | None:
    """The ``rerun`` viewer to spawn: the one on ``PATH``, else the one installed beside this
    Python (a virtual environment's ``bin``, which is not on ``PATH`` unless activated); None
    lets rerun search (and say how to install it)."""
    found = shutil.which("rerun")
    if found:
        return found
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None


def _rot_quat(T: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(T, dtype=np.float64)[:3, :3]).as_quat()


class RunLogger:
    """Logs CANS records to one rerun recording (module docstring for the entities).

    Parameters
    ----------
    recording : rerun.RecordingStream
        Where to log.
    image_every : int
        Log images of every n-th frame given to :meth:`log_frame` (1 = all).
    image_scale : float
        Images are resized by this factor (0 < s <= 1) before logging.
    """

    def __init__(self, recording: Any, *, image_every: int = 1, image_scale: float = 0.5) -> None:
        if image_every < 1 or not 0 < image_scale <= 1:
            raise InputError(
                f"image_every >= 1 and 0 < image_scale <= 1 expected, got {image_every}, "
                f"{image_scale}"
            )
        self.rr = import_rerun()
        self.rec = recording
        self.image_every = int(image_every)
        self.image_scale = float(image_scale)
        self._frames = 0
        self._path: list[np.ndarray] = []
        self.rec.log("world", self.rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _time(self, frame: int | None, stamp_s: float | None) -> None:
        if frame is not None:
            self.rec.set_time("frame", sequence=int(frame))
        if stamp_s is not None:
            self.rec.set_time("stamp", duration=float(stamp_s))

    def log_frame(
        self,
        frame: int,
        stamp_s: float,
        rgb: np.ndarray | None = None,
        depth_m: np.ndarray | None = None,
        labels: np.ndarray | None = None,
        intrinsics: Any = None,
    ) -> bool:
        """Log a frame's images (when it is one of every ``image_every``); True if logged."""
        self._frames += 1
        if (self._frames - 1) % self.image_every:
            return False
        import cv2

        rr = self.rr
        self._time(frame, stamp_s)
        s = self.image_scale

        def small(img: np.ndarray, nearest: bool) -> np.ndarray:
            if s == 1:
                return img
            h, w = img.shape[:2]
            size = (max(1, round(w * s)), max(1, round(h * s)))
            return cv2.resize(
                img, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
            )

        ref = rgb if rgb is not None else depth_m
        if intrinsics is not None and ref is not None:
            h, w = small(ref, True).shape[:2]
            self.rec.log(
                "world/camera/image",
                rr.Pinhole(
                    focal_length=[intrinsics.fx * s, intrinsics.fy * s],
                    principal_point=[intrinsics.cx * s, intrinsics.cy * s],
                    width=w,
                    height=h,
                    camera_xyz=rr.ViewCoordinates.RDF,
                ),
            )
        if rgb is not None:
            self.rec.log("world/camera/image/rgb", rr.Image(small(rgb, False)))
        if depth_m is not None:
            self.rec.log("world/camera/image/depth", rr.DepthImage(small(depth_m, True), meter=1.0))
        if labels is not None:
            lab = small(np.asarray(labels, dtype=np.int32), True)
            self.rec.log(
                "world/camera/image/labels", rr.SegmentationImage((lab + 1).astype(np.uint16))
            )
        return True

    def log_pose(
        self,
        frame: int | None,
        stamp_s: float | None,
        position_m: Any,
        quat_xyzw: Any,
        *,
        path: bool = True,
    ) -> None:
        """Log the camera pose; with ``path``, also the estimated trajectory up to it (the
        strip grows with the run: callers logging a whole file log it once instead)."""
        rr = self.rr
        self._time(frame, stamp_s)
        p = np.asarray(position_m, dtype=np.float64).reshape(3)
        q = np.asarray(quat_xyzw, dtype=np.float64).reshape(4)
        self.rec.log(
            "world/camera", rr.Transform3D(translation=p, quaternion=rr.Quaternion(xyzw=q))
        )
        if path:
            self._path.append(p)
            self.rec.log("world/trajectory/estimated", rr.LineStrips3D([np.array(self._path)]))

    def log_trajectory(self, name: str, positions_m: np.ndarray, *, static: bool = True) -> None:
        """A whole path at once (``world/trajectory/<name>``), e.g. the ground truth."""
        self.rec.log(
            f"world/trajectory/{name}",
            self.rr.LineStrips3D([np.asarray(positions_m, dtype=np.float64).reshape(-1, 3)]),
            static=static,
        )

    def log_map(self, ids: Sequence[int], features: Sequence[Any], *, static: bool = False) -> None:
        """Ellipsoids and prisms (world frame) labelled with their ids."""
        rr = self.rr
        for kind, path in (("ellipsoid", "world/map/ellipsoids"), ("prism", "world/map/prisms")):
            sel = [(i, f) for i, f in zip(ids, features, strict=True) if f.kind == kind]
            if not sel:
                self.rec.log(path, rr.Clear(recursive=False), static=static)
                continue
            centers = np.array([f.centroid_m for _, f in sel])
            half = np.maximum(np.array([f.axes_m for _, f in sel]), 1e-4)
            quats = [rr.Quaternion(xyzw=f.quat_xyzw) for _, f in sel]
            labels = [str(int(i)) for i, _ in sel]
            colours = [[int(np.clip(f.means.get(c, 160.0), 0, 255)) for c in "RGB"] for _, f in sel]
            arch = rr.Ellipsoids3D if kind == "ellipsoid" else rr.Boxes3D
            self.rec.log(
                path,
                arch(
                    centers=centers,
                    half_sizes=half,
                    quaternions=quats,
                    labels=labels,
                    colors=colours,
                    show_labels=False,
                ),  # fmt: skip
                static=static,
            )

    def log_map_rows(self, rows: Any, metrics: Sequence[str]) -> None:
        """:meth:`log_map` straight from store rows (vectorised: no Feature objects; 200
        features in about 2 ms instead of 45)."""
        rr = self.rr
        col = {n: j for j, n in enumerate(metrics)}
        v = np.asarray(rows.values, dtype=np.float64)
        kinds = np.asarray(rows.kinds)

        def cols(names: str | Sequence[str], default: float) -> np.ndarray:
            return np.column_stack(
                [v[:, col[n]] if n in col else np.full(len(v), default) for n in names]
            )

        centers = cols(("x", "y", "z"), 0.0)
        half = np.maximum(np.abs(cols(("a", "b", "c"), 0.0)), 1e-4)
        q = cols(("qx", "qy", "qz", "qw"), 0.0)
        if not {"qx", "qy", "qz", "qw"} <= col.keys():
            q[:, 3] = 1.0
        n = np.linalg.norm(q, axis=1, keepdims=True)
        q = np.where(n > 1e-12, q / np.where(n > 1e-12, n, 1.0), [0.0, 0.0, 0.0, 1.0])
        rgb = np.clip(cols("RGB", 160.0), 0, 255).astype(np.uint8)
        ids = np.asarray(rows.ids)
        for kind, path, arch in (
            ("ellipsoid", "world/map/ellipsoids", rr.Ellipsoids3D),
            ("prism", "world/map/prisms", rr.Boxes3D),
        ):
            m = kinds == kind
            if not m.any():
                self.rec.log(path, rr.Clear(recursive=False))
                continue
            self.rec.log(
                path,
                arch(
                    centers=centers[m],
                    half_sizes=half[m],
                    quaternions=q[m],
                    labels=[str(int(i)) for i in ids[m]],
                    colors=rgb[m],
                    show_labels=False,
                ),  # fmt: skip
            )

    def log_plan(self, positions_m: np.ndarray, success: bool = True) -> None:
        """The latest planned trajectory (green if collision-free, red otherwise)."""
        colour = [40, 200, 60] if success else [220, 40, 40]
        self.rec.log(
            "world/plan",
            self.rr.LineStrips3D([np.asarray(positions_m, dtype=np.float64)], colors=[colour]),
        )

    def log_loop_closures(
        self,
        segments: Iterable[tuple[Any, Any]],
        labels: Sequence[str] | None = None,
        *,
        static: bool = True,
    ) -> None:
        """Loop closures: a segment from each closing keyframe's position to its anchor's."""
        self._segments("world/loop_closures", segments, labels, [250, 180, 0], static)

    def log_merges(self, segments: Iterable[tuple[Any, Any]], *, static: bool = True) -> None:
        """Segments from each feature the map upkeep merged away to the one it merged into."""
        self._segments("world/map/merges", segments, None, [160, 160, 255], static)

    def _segments(self, path, segments, labels, colour, static) -> None:
        strips = [np.array([a, b], dtype=np.float64) for a, b in segments]
        if strips:
            self.rec.log(
                path,
                self.rr.LineStrips3D(
                    strips, colors=[colour], labels=None if labels is None else list(labels)
                ),
                static=static,
            )

    def log_areas(
        self,
        ids: Sequence[int],
        centers_m: np.ndarray,
        half_sizes_m: np.ndarray,
        quats_xyzw: np.ndarray,
        class_codes: Sequence[float],
        class_names: Sequence[str],
        *,
        static: bool = False,
    ) -> None:
        """Areas of interest (``world/areas``): oriented boxes (in-plane half extents and half
        thickness), coloured by class and labelled ``"<class> <id>"``.

        Parameters
        ----------
        ids : sequence of int
            (n,) feature ids.
        centers_m, half_sizes_m : numpy.ndarray
            (n, 3) centroids and half extents ``a b c``, world frame, metres.
        quats_xyzw : numpy.ndarray
            (n, 4) orientations (scalar last).
        class_codes : sequence of float
            (n,) the ``area_class`` codes: indices into ``class_names``.
        class_names : sequence of str
            ``imaging.areas.classes``.
        """
        rr = self.rr
        n = len(ids)
        if n == 0:
            self.rec.log("world/areas", rr.Clear(recursive=False), static=static)
            return
        names = list(class_names)
        codes = [int(c) if np.isfinite(c) and 0 <= c < len(names) else -1 for c in class_codes]
        q = np.asarray(quats_xyzw, dtype=np.float64).reshape(n, 4)
        q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
        self.rec.log(
            "world/areas",
            rr.Boxes3D(
                centers=np.asarray(centers_m, dtype=np.float64).reshape(n, 3),
                half_sizes=np.maximum(np.abs(np.asarray(half_sizes_m, dtype=np.float64)), 1e-3),
                quaternions=q,
                colors=[
                    _AREA_COLOURS[c % len(_AREA_COLOURS)] if c >= 0 else _NO_CLASS for c in codes
                ],
                labels=[
                    f"{names[c] if c >= 0 else '?'} {int(i)}"
                    for c, i in zip(codes, ids, strict=True)
                ],
                show_labels=True,
            ),  # fmt: skip
            static=static,
        )

    def log_area_rows(self, rows: Any, metrics: Sequence[str], class_names: Sequence[str]) -> None:
        """:meth:`log_areas` of the ``area`` rows of store rows (or nothing without the
        ``area_class`` metric)."""
        col = {n: j for j, n in enumerate(metrics)}
        need = ("x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw", "area_class")
        if not all(n in col for n in need):
            return
        m = np.asarray(rows.kinds) == "area"
        v = np.asarray(rows.values, dtype=np.float64)[m]
        self.log_areas(
            np.asarray(rows.ids)[m],
            v[:, [col["x"], col["y"], col["z"]]],
            v[:, [col["a"], col["b"], col["c"]]],
            v[:, [col["qx"], col["qy"], col["qz"], col["qw"]]],
            v[:, col["area_class"]],
            class_names,
        )

    def log_timing(self, frame: int, ms_by_stage: dict[str, float]) -> None:
        """Stage times of one frame, milliseconds."""
        self._time(frame, None)
        for stage, ms in ms_by_stage.items():
            self.rec.log(f"timing/{stage}", self.rr.Scalars(float(ms)))


#: Colours of the area classes by code (flat, rough, steep, edge, then repeating).
_AREA_COLOURS = ([60, 180, 75], [245, 130, 48], [0, 130, 200], [230, 25, 75], [145, 30, 180],
                 [70, 240, 240])  # fmt: skip
_NO_CLASS = [128, 128, 128]


def log_run_folder(
    recording: Any,
    run_dir: str | Path,
    gt: Any = None,
    *,
    image_every: int = 0,
    labels: bool = False,
    config: Any = None,
) -> dict[str, int]:
    """Log a finished run folder: trajectory, map, merges, timing (and the ground truth), and
    the images of every ``image_every``-th frame re-read from the run's source.

    Parameters
    ----------
    recording : rerun.RecordingStream
    run_dir : str or Path
        A ``cans run`` folder (``trajectory.tum`` required; ``map.sqlite``/``map.json``,
        ``timing.csv``, ``merges.jsonl``, ``loops.jsonl``, ``groundtruth.txt`` used when
        present).
    gt : cans.slam.evaluation.Trajectory, optional
        Ground truth; aligned to the estimate (Umeyama, as ``cans eval``) before logging.
    image_every : int
        0: no images; n: colour and depth of frames 0, n, 2n, ... of the source named in
        ``summary.json`` (opened again, as many frames as the run has poses).
    labels : bool
        With images, also the segment labels (the imaging pipeline run again on those frames).
    config : CansConfig, optional
        For the source and the pipeline (defaults if omitted).

    Returns
    -------
    dict
        What was logged: ``poses``, ``ellipsoids``, ``prisms``, ``areas``, ``timing_frames``,
        ``merges``, ``loop_closures``, ``ground_truth`` (poses), ``images`` (frames).
    """
    from cans.slam.evaluation import associate, read_tum_trajectory, umeyama_alignment

    run = Path(run_dir)
    traj_file = run / "trajectory.tum"
    if not traj_file.is_file():
        raise DataError(f"{run}: no trajectory.tum; expected a cans run folder")
    log = RunLogger(recording)
    est = read_tum_trajectory(traj_file)
    for k in range(len(est)):
        log.log_pose(k, est.stamps_s[k], est.positions_m[k], est.quat_xyzw[k], path=False)
    log.log_trajectory("estimated", est.positions_m)
    out = {"poses": len(est), "ellipsoids": 0, "prisms": 0, "areas": 0, "timing_frames": 0}
    out["merges"] = 0
    out["loop_closures"] = 0
    out["ground_truth"] = 0
    if gt is None and (run / "groundtruth.txt").is_file():
        gt = read_tum_trajectory(run / "groundtruth.txt")
    if gt is not None:
        pairs = associate(est.stamps_s, gt.stamps_s)
        if len(pairs) >= 3:
            R, t = umeyama_alignment(gt.positions_m[pairs[:, 1]], est.positions_m[pairs[:, 0]])[:2]
            log.log_trajectory("ground_truth", gt.positions_m @ np.asarray(R).T + np.asarray(t))
            out["ground_truth"] = len(gt)
    centroid: dict[int, np.ndarray] = {}
    if (run / "map.sqlite").is_file() or (run / "map.json").is_file():
        from cans.kvdb.ply import load_map_features

        ids, feats = load_map_features(run)
        log.log_map(ids, feats, static=True)
        out["ellipsoids"] = sum(f.kind == "ellipsoid" for f in feats)
        out["prisms"] = sum(f.kind == "prism" for f in feats)
        areas = [(i, f) for i, f in zip(ids, feats, strict=True) if f.kind == "area"]
        out["areas"] = len(areas)
        if areas:
            from cans.config import CansConfig

            classes = (config if config is not None else CansConfig()).imaging.areas.classes
            log.log_areas(
                [i for i, _ in areas],
                np.array([f.centroid_m for _, f in areas]),
                np.array([f.axes_m for _, f in areas]),
                np.array([f.quat_xyzw for _, f in areas]),
                [f.means.get("area_class", np.nan) for _, f in areas],
                classes,
                static=True,
            )
        centroid = {i: f.centroid_m for i, f in zip(ids, feats, strict=True)}
    merges = run / "merges.jsonl"
    if merges.is_file() and centroid:
        segs = []
        for line in merges.read_text().splitlines():
            try:
                rec = json.loads(line)
                a, b = int(rec["removed"]), int(rec["into"])
            except (ValueError, KeyError, TypeError):
                continue
            pos = rec.get("removed_centroid")
            if b in centroid and (pos is not None or a in centroid):
                segs.append((pos if pos is not None else centroid[a], centroid[b]))
        log.log_merges(segs)
        out["merges"] = len(segs)
    out["loop_closures"] = _log_loops(log, run / "loops.jsonl", est)
    timing = run / "timing.csv"
    if timing.is_file():
        by_frame: dict[int, dict[str, float]] = {}
        with timing.open(newline="") as fh:
            for row in csv.DictReader(fh):
                try:
                    by_frame.setdefault(int(row["frame"]), {})[row["stage"]] = float(row["ms"])
                except (KeyError, ValueError):
                    continue
        for k in sorted(by_frame):
            log.log_timing(k, by_frame[k])
        out["timing_frames"] = len(by_frame)
    out["images"] = _log_source_images(log, run, len(est), image_every, labels, config)
    return out


def _log_loops(log: RunLogger, path: Path, est: Any) -> int:
    """``loops.jsonl``'s closures as segments between the two keyframes' poses in the run's
    (corrected) trajectory (:func:`cans.agents.runtime.run_folder.loop_segments`)."""
    from cans.agents.runtime.run_folder import loop_segments

    segs, labels = loop_segments(path, est)
    log.log_loop_closures(segs, labels)
    return len(segs)


def _log_source_images(
    log: RunLogger, run: Path, frames: int, every: int, labels: bool, config: Any
) -> int:
    if every <= 0:
        return 0
    summary = run / "summary.json"
    if not summary.is_file():
        _log.warning("%s: no summary.json, so no source to read images from", run)
        return 0
    try:
        src = json.loads(summary.read_text())["source"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{summary}: names no source to read the images from ({exc})") from None
    from cans.imaging.sources import open_source

    pipeline = None
    if labels:
        from cans.imaging.pipeline import ImagingPipeline

        pipeline = ImagingPipeline(config)
    n = 0
    with open_source(src, config, frames=frames) as source:
        for frame in source:
            if frame.index % every:
                continue
            lab = pipeline.process(frame).labels if pipeline is not None else None
            log.log_frame(
                frame.index, frame.stamp_s, frame.rgb, frame.depth_m, lab, frame.intrinsics
            )
            n += 1
    return n


def corrected_pose(state: Any) -> tuple[np.ndarray, np.ndarray]:
    """A ``slam/state``'s pose moved by the loop closer's correction it carries:
    (position (3,) m, quaternion xyzw (4,)) of ``C · T_world_camera``
    (:func:`cans.agents.runtime.convert.map_pose_of`)."""
    from cans.agents.runtime.convert import map_pose_of

    T, _ = map_pose_of(state)
    return T[:3, 3].copy(), _rot_quat(T)


class VizAgent(Agent):
    """Logs a realtime run to rerun at its own rate (module docstring).

    Each step takes the newest frame, state, features and planned trajectory (one-slot
    mailboxes: whatever arrived in between is dropped, counted by the bus, never waited for),
    logs images of every ``image_every``-th step, and the map from the shared store once a
    second. The pose shown is the corrected one (the loop closer's correction that
    ``slam/state`` carries). Settings: ``launch.viz`` (``target``, ``image_every``,
    ``image_scale``).
    """

    name = "viz"
    inputs = (Topic.RGBD, Topic.STATE, Topic.FEATURES, Topic.TRAJECTORY)
    outputs = ()

    def setup(self) -> None:
        viz = self.config.launch.viz
        target = viz.target
        mode, arg = parse_viz_target(target)
        if mode == "save" and self.context.out_dir is not None and not Path(arg).is_absolute():
            target = f"save:{Path(self.context.out_dir) / arg}"
        self.rec = open_recording(target, recording_id=self.context.run_id or None)
        self.logger = RunLogger(self.rec, image_every=viz.image_every, image_scale=viz.image_scale)
        self._boxes = {t: self.mailbox(t) for t in self.inputs}
        self._last_map_s = -1e9
        self._frame = 0

    def step(self, now_s: float) -> bool:
        did = False
        frame = self._boxes[Topic.RGBD].take()
        if frame is not None:
            self._frame = int(frame.frame_index)
            self.logger.log_frame(
                self._frame, frame.stamp_s, frame.rgb, frame.depth_m, None, frame.intrinsics
            )
            self.counters["frames"] += 1
            did = True
        state = self._boxes[Topic.STATE].take()
        if state is not None:
            p, q = corrected_pose(state)
            self.logger.log_pose(self._frame, state.stamp_s, p, q)
            self.counters["states"] += 1
            did = True
        plan = self._boxes[Topic.TRAJECTORY].take()
        if plan is not None:
            self.logger.log_plan(plan.position_m, plan.success)
            did = True
        self._boxes[Topic.FEATURES].take()  # counted as taken; the map shows them once stored
        store = self.context.store
        if store is not None and now_s - self._last_map_s >= 1.0:
            rows = store.rows()
            if len(rows):
                self.logger.log_map_rows(rows, store.metrics)
                self.logger.log_area_rows(rows, store.metrics, self.config.imaging.areas.classes)
            self._last_map_s = now_s
            did = True
        return did

    def finish(self) -> None:
        rec = getattr(self, "rec", None)
        if rec is not None:
            try:
                flush_recording(rec, self.config.launch.viz.target)
            except DataError as exc:  # the run's outputs do not depend on the viewer
                _log.warning("%s", exc)

    def close(self) -> None:
        self.finish()
        rec = getattr(self, "rec", None)
        if rec is not None and hasattr(rec, "disconnect"):
            rec.disconnect()
        super().close()
