"""The run folder: the one module that creates it and writes every file a run leaves in it.

``cans run`` and ``cans launch`` write into ``DIR`` (DESIGN.md "cans run writes"):

==================  ============================================================================
``trajectory.tum``  one line per processed frame, ``timestamp tx ty tz qx qy qz qw``, the camera
                    optical frame in the world (:class:`TrajectoryWriter`, the slam agent's)
``map.sqlite``      the store (:meth:`cans.kvdb.store.Store.open`, written by dbutil)
``map.json``        the map's features as records (:func:`write_map_json`)
``timing.csv``      ``frame,stage,ms`` (:func:`write_timing_csv`)
``summary.json``    :func:`write_summary`, with the keys of :data:`SUMMARY_KEYS`
``features.jsonl``  the imaging features of every frame (``cans run --dump-features``)
``merges.jsonl``    dbutil's merges of duplicate ellipsoids (:func:`append_jsonl`)
``carves.jsonl``    dbutil's cuts of obstacles the camera passed through (:func:`append_jsonl`)
``slam_status.csv`` one row per processed frame: motion input, odometry outcome, gate
                    (:class:`CsvAppender`, the slam agent's)
``agents.json``     in realtime, the supervisor's record of its agents (:func:`write_json_atomic`)
==================  ============================================================================

JSON files are replaced atomically (a temporary file, then ``os.replace``), so a reader never
sees half of one, even when the writer is killed.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any

import numpy as np

from cans.config import CansError
from cans.imaging.sources.tum import parse_tum_pose_line, tum_pose_line
from cans.slam.ukf import quat_from_matrix

__all__ = [
    "OUTPUT_FILES",
    "SUMMARY_KEYS",
    "RunError",
    "CsvAppender",
    "TrajectoryWriter",
    "append_jsonl",
    "loop_segments",
    "merge_timing_logs",
    "open_features_file",
    "prepare_run_dir",
    "write_json_atomic",
    "write_map_json",
    "write_summary",
    "write_timing_csv",
]

#: Files a run writes (and ``--force`` removes first).
OUTPUT_FILES = (
    "trajectory.tum",
    "map.sqlite",
    "map.sqlite-wal",
    "map.sqlite-shm",
    "map.json",
    "timing.csv",
    "summary.json",
    "features.jsonl",
    "merges.jsonl",
    "carves.jsonl",
    "loops.jsonl",
    "agents.json",
    "slam_status.csv",
    "trajectory_online.tum",
    "mission.toml",
    "mission.json",
    "active.json",
)

#: Keys every ``summary.json`` holds, lockstep or realtime (each runtime adds its own beside):
#: ``mode`` (``lockstep`` | ``realtime``), ``source``, ``frames``, ``wall_s``, ``fps``,
#: ``stage_median_ms`` (stage -> median ms), ``features``, ``dropped_messages``, ``agents``.
SUMMARY_KEYS = (
    "mode",
    "source",
    "frames",
    "wall_s",
    "fps",
    "stage_median_ms",
    "features",
    "dropped_messages",
    "agents",
)


class RunError(CansError):
    """A run cannot start (an existing run folder, a missing map to resume, ...)."""


def prepare_run_dir(out_dir: str | Path, *, resume: bool = False, force: bool = False) -> Path:
    """Create the run folder, or check an existing one may be used.

    An existing non-empty folder is refused unless ``resume`` (keep ``map.sqlite``, start the
    other outputs anew) or ``force`` (remove every run output first).

    Raises
    ------
    RunError
        ``out_dir`` is a file, holds files and neither flag is given, both flags are given, or
        ``resume`` finds no ``map.sqlite``.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise RunError(f"--out {str(out)!r} exists and is not a folder")
    existing = out.is_dir() and any(out.iterdir())
    if existing and not (resume or force):
        raise RunError(
            f"--out {str(out)!r} already holds files; use --resume to continue from its map "
            "or --force to replace it"
        )
    if resume and force:
        raise RunError("--resume and --force exclude each other (keep the map, or replace it)")
    if resume and not (out / "map.sqlite").is_file():
        raise RunError(f"--resume: {str(out / 'map.sqlite')!r} does not exist")
    out.mkdir(parents=True, exist_ok=True)
    keep = {"map.sqlite", "map.sqlite-wal", "map.sqlite-shm"} if resume else set()
    for name in OUTPUT_FILES:
        if name not in keep:
            (out / name).unlink(missing_ok=True)
    return out


def write_json_atomic(path: str | Path, obj: Any, *, indent: int = 2) -> None:
    """Write ``obj`` as JSON (sorted keys) to ``path`` through a temporary file and
    ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=indent, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def write_map_json(store: Any, out_dir: str | Path) -> Path:
    """Write ``DIR/map.json``: :func:`cans.kvdb.export.map_json` of ``store``, atomically.

    Returns
    -------
    Path
        The file written.
    """
    from cans.kvdb.export import map_json

    path = Path(out_dir) / "map.json"
    write_json_atomic(path, map_json(store), indent=1)
    return path


def write_timing_csv(out_dir: str | Path, rows: Iterable[tuple[int, str, float]]) -> Path:
    """Write ``DIR/timing.csv``: a ``frame,stage,ms`` header, then one row per ``(frame, stage,
    ms)`` with ms to three decimals."""
    path = Path(out_dir) / "timing.csv"
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "stage", "ms"])
        for fr, stage, ms in rows:
            w.writerow([fr, stage, f"{ms:.3f}"])
    return path


def merge_timing_logs(out_dir: str | Path) -> dict[str, float]:
    """Merge the agents' ``logs/timing-<agent>.csv`` of a realtime run into ``DIR/timing.csv``.

    In realtime ``frame`` is the agent's own count of steps that did work; malformed lines (a
    line cut by a kill) are passed over. No file is written when no agent timed anything.

    Returns
    -------
    dict
        Stage -> median ms (three decimals), for ``summary.json``'s ``stage_median_ms``.
    """
    import statistics

    out = Path(out_dir)
    rows: list[str] = []
    per: dict[str, list[float]] = {}
    for path in sorted((out / "logs").glob("timing-*.csv")):
        for line in path.read_text(encoding="utf-8").splitlines():
            parts = line.split(",")
            if len(parts) != 3:
                continue
            try:
                ms = float(parts[2])
            except ValueError:
                continue
            rows.append(line)
            per.setdefault(parts[1], []).append(ms)
    if rows:
        (out / "timing.csv").write_text("frame,stage,ms\n" + "\n".join(rows) + "\n")
    return {k: round(statistics.median(v), 3) for k, v in sorted(per.items())}


def open_features_file(out_dir: str | Path) -> IO[str]:
    """``DIR/features.jsonl`` opened for writing (one line per frame,
    :func:`cans.imaging.io.features_line`)."""
    return open(Path(out_dir) / "features.jsonl", "w", encoding="utf-8")


def append_jsonl(out_dir: str | Path, name: str, records: Iterable[dict[str, Any]]) -> None:
    """Append records to ``DIR/<name>`` (``merges.jsonl``, ``carves.jsonl``): one JSON object
    per line, keys in the records' order; nothing is written for no records.

    Raises
    ------
    ValueError
        ``name`` is not one of :data:`OUTPUT_FILES` ending in ``.jsonl``.
    """
    if name not in OUTPUT_FILES or not name.endswith(".jsonl"):
        raise ValueError(f"append_jsonl: {name!r} is not a JSON-lines run output")
    lines = [json.dumps(m) for m in records]
    if not lines:
        return
    with open(Path(out_dir) / name, "a", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")


def loop_segments(path: str | Path, trajectory: Any) -> tuple[list[tuple[Any, Any]], list[str]]:
    """``loops.jsonl``'s closures as (closing keyframe, anchor) positions in ``trajectory`` (a
    :class:`~cans.slam.evaluation.Trajectory`, found by stamp within 1 ms), with a
    ``"key→anchor"`` label each; malformed records and stamps without a pose are skipped.
    ``([], [])`` without the file."""
    path = Path(path)
    if not path.is_file() or not len(trajectory):
        return [], []
    stamps = np.asarray(trajectory.stamps_s, dtype=np.float64)

    def at(t: Any) -> Any:
        if not isinstance(t, int | float) or not np.isfinite(t):
            return None
        i = int(np.argmin(np.abs(stamps - float(t))))
        return trajectory.positions_m[i] if abs(stamps[i] - float(t)) < 1e-3 else None

    segs, labels = [], []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
            a, b = at(rec["stamp_s"]), at(rec["anchor_stamp_s"])
            label = f"{int(rec['key'])}→{int(rec['anchor'])}"
        except (ValueError, KeyError, TypeError):
            continue
        if a is not None and b is not None:
            segs.append((a, b))
            labels.append(label)
    return segs, labels


def write_summary(out_dir: str | Path, summary: dict[str, Any]) -> Path:
    """Write ``DIR/summary.json`` atomically, after checking it has every key of
    :data:`SUMMARY_KEYS`.

    Raises
    ------
    ValueError
        A key of :data:`SUMMARY_KEYS` is missing (a programming error of a runtime).
    """
    missing = [k for k in SUMMARY_KEYS if k not in summary]
    if missing:
        raise ValueError(f"summary.json: missing keys {missing}")
    path = Path(out_dir) / "summary.json"
    write_json_atomic(path, summary, indent=1)
    return path


class CsvAppender:
    """A CSV run output appended one row at a time and flushed at once (``slam_status.csv``).

    The header is written when the file is new or empty, so a restarted writer continues the
    same table.

    Parameters
    ----------
    out_dir : str or Path
        The run folder.
    name : str
        One of :data:`OUTPUT_FILES` ending in ``.csv`` (not ``timing.csv``, written whole).
    columns : sequence of str
        The header.
    """

    def __init__(self, out_dir: str | Path, name: str, columns: Iterable[str]) -> None:
        if name not in OUTPUT_FILES or not name.endswith(".csv") or name == "timing.csv":
            raise ValueError(f"CsvAppender: {name!r} is not a row-appended CSV run output")
        self.path = Path(out_dir) / name
        self.columns = tuple(columns)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._fh: IO[str] | None = open(self.path, "a", encoding="utf-8")
        if new:
            self._fh.write(",".join(self.columns) + "\n")

    def write_row(self, text: str) -> None:
        """Append one row, already formatted (no newline); flushed."""
        if self._fh is None:
            raise ValueError(f"{self.path}: the writer is closed")
        self._fh.write(text + "\n")
        self._fh.flush()

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None


class TrajectoryWriter:
    """``DIR/trajectory.tum``, appended one pose per processed frame and flushed at once.

    Parameters
    ----------
    out_dir : str or Path
        The run folder.
    resume : bool
        Continue an existing file: a last line cut short (the writer was killed while writing
        it) is removed, so that the lines appended next do not run on from it, and
        :attr:`last_pose` holds the newest well-formed pose.

    Attributes
    ----------
    path : Path
        The file.
    last_pose : tuple of (float, numpy.ndarray) or None
        With ``resume``, the stamp (s) and ``T_world_camera`` (4, 4) of the file's last pose.
    """

    def __init__(self, out_dir: str | Path, *, resume: bool = True) -> None:
        self.path = Path(out_dir) / "trajectory.tum"
        self.last_pose = _last_pose(self.path) if resume else None
        self._fh: IO[str] | None = open(self.path, "a", encoding="utf-8")

    def write(self, stamp_s: float, T_world_camera: np.ndarray) -> None:
        """Append the pose ``T_world_camera`` (4, 4) at ``stamp_s`` (s) as one TUM line."""
        if self._fh is None:
            raise ValueError(f"{self.path}: the trajectory writer is closed")
        T = np.asarray(T_world_camera, dtype=np.float64)
        q = quat_from_matrix(T[:3, :3])  # scalar part >= 0
        self._fh.write(tum_pose_line(stamp_s, T[:3, 3], q) + "\n")
        self._fh.flush()

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _last_pose(path: Path) -> tuple[float, np.ndarray] | None:
    """The newest well-formed pose of a trajectory file, or None (see :class:`TrajectoryWriter`)."""
    from scipy.spatial.transform import Rotation

    try:
        data = path.read_bytes()
        cut = data.rfind(b"\n") + 1
        if cut < len(data):
            with open(path, "r+b") as fh:
                fh.truncate(cut)
    except OSError:
        return None
    for ln in reversed(data[:cut].decode("utf-8", errors="replace").splitlines()):
        pose = parse_tum_pose_line(ln)
        if pose is None:
            continue
        stamp, t, q = pose
        if not 0.5 < np.linalg.norm(q) < 2:
            continue
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(q).as_matrix()
        T[:3, 3] = t
        return stamp, T
    return None
