"""TUM RGB-D folders: reader (:class:`TumSource`) and writer (:func:`write_tum_folder`).

Folder layout (Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems", IROS 2012;
https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats):

- ``rgb.txt`` / ``depth.txt``: ``timestamp filename`` lines (``#`` comments), files relative to the
  folder; colour PNG/JPEG 8-bit, depth 16-bit PNG in units of ``1/depth_scale`` m (5000 for TUM),
  0 = no data.
- ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw``, ``T_world_camera`` of the colour
  camera's optical frame.
- ``accelerometer.txt`` (``timestamp ax ay az``, m/s²) and CANS's ``imu.txt``
  (``timestamp wx wy wz ax ay az``, rad/s and m/s², camera frame, ``nan`` for a missing sensor).
- ``camera.json`` (CANS): ``fx fy cx cy width height depth_scale`` and optional ``distortion``.
- ``labels/`` (CANS): uint16 PNG per frame, named like the colour file, value = label + 1
  (0 = background, label -1); ``objects.json``: the ground-truth object list.

Without ``camera.json``, a folder name containing ``freiburg1``/``fr1`` (2, 3) selects TUM's
published calibration of that Kinect. The ``tum_fr3_cabinet_keyframes`` layout (frame-index
timestamps and a ``truth_cam_poses.txt`` with one pose per line) is read as well.
"""

from __future__ import annotations

import functools
import json
import math
import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cans.config import CansConfig
from cans.config.errors import DataError, InputError
from cans.imaging.frames import IMU_COLUMNS, FrameHandle, Intrinsics, RGBDFrame, Source
from cans.imaging.sources.intrinsics import intrinsics_from_json

__all__ = [
    "TUM_INTRINSICS",
    "TumSource",
    "associate",
    "parse_tum_pose_line",
    "interpolate_poses",
    "read_image",
    "read_list",
    "read_table",
    "tum_pose_line",
    "write_tum_folder",
]

#: TUM's published colour-camera calibration per Kinect (fx fy cx cy, OpenCV k1 k2 p1 p2 k3).
#: freiburg3 images were undistorted by TUM already (zero distortion).
TUM_INTRINSICS: dict[int, dict[str, Any]] = {
    1: {
        "K": (517.3, 516.5, 318.6, 255.3),
        "distortion": (0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
    },
    2: {
        "K": (520.9, 521.0, 325.1, 249.7),
        "distortion": (0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
    },
    3: {"K": (535.4, 539.2, 320.1, 247.6), "distortion": ()},
}

_FREIBURG = re.compile(r"(?:freiburg|fr)_?([123])(?![0-9])", re.IGNORECASE)


def read_table(path: Path, columns: int) -> np.ndarray:
    """Read a whitespace-separated numeric text table (``#`` comments) as float64 (n, columns).

    Raises
    ------
    DataError
        Unreadable file, or a line with another number of columns or a non-number (naming the
        line).
    """
    rows: list[list[float]] = []
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read: {exc}") from exc
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != columns:
            raise DataError(
                f"{path}:{lineno}: expected {columns} columns, got {len(parts)}: {line[:80]!r}"
            )
        try:
            rows.append([float(p) for p in parts])
        except ValueError as exc:
            raise DataError(f"{path}:{lineno}: not a number: {line[:80]!r}") from exc
    return np.array(rows, dtype=np.float64).reshape(-1, columns)


def read_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """Read a TUM ``rgb.txt``/``depth.txt``: timestamps (s) and file names (relative).

    Raises
    ------
    DataError
        Missing or unreadable file, or a malformed line.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image list not found")
    stamps: list[float] = []
    names: list[str] = []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read: {exc}") from exc
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise DataError(f"{path}:{lineno}: expected 'timestamp filename', got {line[:80]!r}")
        try:
            t = float(parts[0])
        except ValueError as exc:
            raise DataError(f"{path}:{lineno}: timestamp is not a number: {parts[0]!r}") from exc
        if not math.isfinite(t):
            raise DataError(f"{path}:{lineno}: timestamp is not finite: {parts[0]!r}")
        stamps.append(t)
        names.append(parts[1])
    return np.array(stamps, dtype=np.float64), names


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt_s: float) -> list[tuple[int, int]]:
    """Pair two timestamp lists one-to-one by nearest time, at most ``max_dt_s`` apart.

    Candidate pairs are accepted in order of increasing time difference, each entry used at
    most once (the rule of TUM's ``associate.py``); the pairs come back sorted by ``t_a``.

    Parameters
    ----------
    t_a, t_b : numpy.ndarray
        float (n,), (m,) seconds.
    max_dt_s : float
        Largest accepted |t_a - t_b|, seconds.

    Returns
    -------
    list of (int, int)
        Index pairs (i into ``t_a``, j into ``t_b``).
    """
    a = np.asarray(t_a, dtype=np.float64).ravel()
    b = np.asarray(t_b, dtype=np.float64).ravel()
    if not (max_dt_s > 0):
        raise InputError(f"max_dt_s: expected > 0 seconds, got {max_dt_s!r}")
    if a.size == 0 or b.size == 0:
        return []
    order = np.argsort(b, kind="stable")
    bs = b[order]
    cand: list[tuple[float, int, int]] = []
    # Every b within max_dt of a[i] is a candidate: a window in the sorted b.
    lo = np.searchsorted(bs, a - max_dt_s, side="left")
    hi = np.searchsorted(bs, a + max_dt_s, side="right")
    for i in range(a.size):
        for k in range(lo[i], hi[i]):
            dt = abs(a[i] - bs[k])
            if dt <= max_dt_s:
                cand.append((dt, i, int(order[k])))
    cand.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort()
    return pairs


def interpolate_poses(gt: np.ndarray, stamps: np.ndarray) -> list[np.ndarray | None]:
    """Ground-truth ``T_world_camera`` at given times: linear translation, slerp rotation.

    Parameters
    ----------
    gt : numpy.ndarray
        float (n, 8): ``timestamp tx ty tz qx qy qz qw`` rows (TUM order, scalar last).
    stamps : numpy.ndarray
        float (m,) query times, seconds.

    Returns
    -------
    list
        (4, 4) float64 pose per query time, or None outside ``[gt[0, 0], gt[-1, 0]]``.

    References
    ----------
    K. Shoemake, "Animating rotation with quaternion curves", SIGGRAPH 1985 (slerp).
    """
    from scipy.spatial.transform import Rotation, Slerp

    gt = np.asarray(gt, dtype=np.float64)
    out: list[np.ndarray | None] = [None] * len(stamps)
    if gt.shape[0] == 0:
        return out
    gt = gt[np.argsort(gt[:, 0], kind="stable")]
    # Drop repeated timestamps (Slerp needs strictly increasing times).
    keep = np.concatenate([[True], np.diff(gt[:, 0]) > 0])
    gt = gt[keep]
    q = gt[:, 4:8]
    norms = np.linalg.norm(q, axis=1)
    if not np.all(np.isfinite(gt)) or np.any(norms < 1e-6):
        raise DataError("ground truth: a pose is not finite or has a zero quaternion")
    rots = Rotation.from_quat(q / norms[:, None])
    t = np.asarray(stamps, dtype=np.float64)
    inside = (t >= gt[0, 0]) & (t <= gt[-1, 0])
    if not inside.any():
        return out
    ti = t[inside]
    if gt.shape[0] == 1:
        R = np.repeat(rots.as_matrix()[None], ti.size, axis=0).reshape(-1, 3, 3)
        pos = np.repeat(gt[:, 1:4], ti.size, axis=0)
    else:
        R = Slerp(gt[:, 0], rots)(ti).as_matrix()
        pos = np.column_stack([np.interp(ti, gt[:, 0], gt[:, c]) for c in (1, 2, 3)])
    for k, idx in enumerate(np.flatnonzero(inside)):
        T = np.eye(4)
        T[:3, :3] = R[k]
        T[:3, 3] = pos[k]
        out[idx] = T
    return out


def read_image(path: Path, kind: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Decode one colour or 16-bit depth image, checking what it holds.

    Parameters
    ----------
    path : Path
        The image file.
    kind : {"rgb", "depth", "labels"}
        ``rgb``: 8-bit colour (grey or alpha accepted), returned uint8 (H, W, 3) R G B;
        ``depth``/``labels``: single-channel uint16, returned as read.
    shape : tuple of int, optional
        Expected (rows, cols).

    Raises
    ------
    DataError
        A missing, unreadable or truncated file, or the wrong dtype, channel count or size;
        the message names the file.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {kind} image not found")
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise DataError(f"{path}: cannot read {kind} image: {exc}") from exc
    # an 8-bit RGB PNG is decoded straight into R G B order (the pixels BGR + cvtColor gives)
    direct = _imread_rgb_flag(buf) if kind == "rgb" else None
    flags = cv2.IMREAD_UNCHANGED if direct is None else direct
    img = cv2.imdecode(buf, flags) if buf.size else None
    if img is None:
        raise DataError(f"{path}: cannot decode {kind} image (truncated or not an image)")
    if kind == "rgb":
        if direct is None:
            img = _as_rgb(img, path)
    else:
        if img.ndim != 2:
            raise DataError(
                f"{path}: {kind} image has {img.shape[2]} channels, expected one 16-bit channel"
            )
        if img.dtype != np.uint16:
            raise DataError(f"{path}: {kind} image has dtype {img.dtype}, expected uint16")
    if shape is not None and img.shape[:2] != tuple(shape):
        raise DataError(
            f"{path}: {kind} image is {img.shape[1]}x{img.shape[0]}, expected "
            f"{shape[1]}x{shape[0]} (width x height)"
        )
    return np.ascontiguousarray(img)


def _as_rgb(img: np.ndarray, path: Path) -> np.ndarray:
    """An image decoded with ``IMREAD_UNCHANGED`` as uint8 R G B (grey and alpha accepted)."""
    import cv2

    if img.dtype != np.uint8:
        raise DataError(f"{path}: colour image has dtype {img.dtype}, expected 8-bit")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    raise DataError(f"{path}: colour image has {img.shape[2]} channels, expected 3")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _imread_rgb_flag(buf: np.ndarray) -> int | None:
    """OpenCV's ``IMREAD_COLOR_RGB`` when ``buf`` is a PNG whose header says 8-bit truecolour
    RGB (colour type 2) and this OpenCV has the flag; None otherwise."""
    import cv2

    flag = getattr(cv2, "IMREAD_COLOR_RGB", None)
    if (
        flag is not None
        and buf.size > 26
        and buf[:8].tobytes() == _PNG_SIGNATURE
        and buf[12:16].tobytes() == b"IHDR"
        and int(buf[24]) == 8
        and int(buf[25]) == 2
    ):
        return int(flag)
    return None


def _intrinsics_for(folder: Path) -> Intrinsics:
    cam = folder / "camera.json"
    if cam.is_file():
        return intrinsics_from_json(cam)
    m = _FREIBURG.search(folder.name)
    if m is None:
        raise DataError(
            f"{folder}: no camera.json and the folder name names no TUM camera "
            "(freiburg1/2/3 or fr1/2/3); write a camera.json with fx fy cx cy width height "
            "depth_scale"
        )
    cal = TUM_INTRINSICS[int(m.group(1))]
    fx, fy, cx, cy = cal["K"]
    return Intrinsics(fx, fy, cx, cy, 640, 480, 5000.0, tuple(cal["distortion"]))


class TumSource(Source):
    """Frames of a TUM RGB-D folder (see the module docstring for the layout).

    Parameters
    ----------
    path : str or Path
        The folder.
    config : CansConfig, optional
        ``imaging.sources``: ``max_association_dt_s``, ``skip_bad``, ``undistort``.

    Attributes
    ----------
    intrinsics : Intrinsics
        Of the frames yielded (no distortion left when the images are undistorted).
    raw_intrinsics : Intrinsics
        As found (``camera.json`` or the TUM table), with distortion coefficients.
    objects : list of dict
        ``objects.json`` if present, else empty.
    registered : bool
        Always True: TUM depth is registered to the colour image by the OpenNI driver.
    skipped : int
        Frames skipped as unreadable (with ``skip_bad``).

    Raises
    ------
    DataError
        Missing folder, lists, or intrinsics; malformed text files.
    """

    registered = True

    def __init__(self, path: str | Path, config: CansConfig | None = None) -> None:
        cfg = (config if config is not None else CansConfig()).imaging.sources
        self.path = Path(path).expanduser()
        if not self.path.is_dir():
            raise DataError(f"{self.path}: TUM folder not found")
        self.skip_bad = bool(cfg.skip_bad)
        self.skipped = 0
        self.raw_intrinsics = _intrinsics_for(self.path.resolve())
        self._maps = None
        if cfg.undistort and self.raw_intrinsics.distortion:
            self._maps = _undistort_maps(self.raw_intrinsics)
            r = self.raw_intrinsics
            self.intrinsics = Intrinsics(r.fx, r.fy, r.cx, r.cy, r.width, r.height, r.depth_scale)
        else:
            self.intrinsics = self.raw_intrinsics
        t_rgb, rgb_names = read_list(self.path / "rgb.txt")
        t_depth, depth_names = read_list(self.path / "depth.txt")
        pairs = associate(t_rgb, t_depth, cfg.max_association_dt_s)
        self._stamps = np.array([t_rgb[i] for i, _ in pairs], dtype=np.float64)
        self._rgb = [rgb_names[i] for i, _ in pairs]
        self._depth = [depth_names[j] for _, j in pairs]
        self._poses = self._ground_truth(t_rgb, [i for i, _ in pairs])
        self._imu = self._read_imu()
        labels = self.path / "labels"
        self._labels_dir = labels if labels.is_dir() else None
        self.objects: list[dict[str, Any]] = []
        obj = self.path / "objects.json"
        if obj.is_file():
            try:
                data = json.loads(obj.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise DataError(f"{obj}: cannot read objects: {exc}") from exc
            if not isinstance(data, list):
                raise DataError(f"{obj}: expected a JSON list of objects")
            self.objects = data

    def _ground_truth(self, t_rgb: np.ndarray, rgb_idx: list[int]) -> list[np.ndarray | None]:
        gt_file = self.path / "groundtruth.txt"
        if gt_file.is_file():
            return interpolate_poses(read_table(gt_file, 8), self._stamps)
        keyframes = self.path / "truth_cam_poses.txt"
        if keyframes.is_file():
            # Keyframe layout: line i is the pose of the frame whose rgb.txt "timestamp" is i;
            # the frame's time becomes the pose's real timestamp.
            table = read_table(keyframes, 8)
            poses: list[np.ndarray | None] = []
            for n, i in enumerate(rgb_idx):
                k = t_rgb[i]
                if k != int(k) or not 0 <= int(k) < table.shape[0]:
                    raise DataError(
                        f"{keyframes}: rgb.txt timestamp {k} is not a line index of this file"
                    )
                row = table[int(k)]
                self._stamps[n] = row[0]
                poses.append(interpolate_poses(row[None], row[:1])[0])
            return poses
        return [None] * len(self._stamps)

    def _read_imu(self) -> np.ndarray:
        blocks = []
        acc = self.path / "accelerometer.txt"
        if acc.is_file():
            a = read_table(acc, 4)
            nan = np.full((a.shape[0], 3), np.nan)
            blocks.append(np.column_stack([a[:, 0], nan, a[:, 1:4]]))
        imu = self.path / "imu.txt"
        if imu.is_file():
            blocks.append(read_table(imu, len(IMU_COLUMNS)))
        if not blocks:
            return np.zeros((0, len(IMU_COLUMNS)))
        rows = np.vstack(blocks)
        return rows[np.argsort(rows[:, 0], kind="stable")]

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def stamps(self) -> np.ndarray:
        """Frame times (s) of the associated pairs, in order."""
        return self._stamps.copy()

    def _read_frame(self, n: int, index: int, prev_stamp: float) -> RGBDFrame:
        import cv2

        intr = self.raw_intrinsics
        shape = (intr.height, intr.width)
        rgb = read_image(self.path / self._rgb[n], "rgb", shape)
        raw = read_image(self.path / self._depth[n], "depth", shape)
        labels = None
        if self._labels_dir is not None:
            lab = read_image(self._labels_dir / (Path(self._rgb[n]).stem + ".png"), "labels", shape)
            labels = lab.astype(np.int32) - 1
        if self._maps is not None:
            mx, my = self._maps
            rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            # nearest neighbour picks source pixels, so remapping the raw units and converting
            # afterwards gives the same depths, moving half the bytes (border 0 = invalid)
            raw = cv2.remap(raw, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
            if labels is not None:
                labels = cv2.remap(
                    labels,
                    mx,
                    my,
                    cv2.INTER_NEAREST,
                    borderMode=cv2.BORDER_CONSTANT,
                    borderValue=-1,
                )
        # one float32 pass: uint16 -> float32 is exact, then the float32 division
        depth = np.divide(raw, np.float32(intr.depth_scale), dtype=np.float32)
        stamp = float(self._stamps[n])
        t = self._imu[:, 0]
        imu = self._imu[(t > prev_stamp) & (t <= stamp)]
        return RGBDFrame(
            index=index,
            stamp_s=stamp,
            rgb=rgb,
            depth_m=depth,
            intrinsics=self.intrinsics,
            T_world_camera_gt=self._poses[n],
            imu=imu,
            labels_gt=labels,
        )

    def handles(self) -> Iterator[FrameHandle]:
        """A :class:`~cans.imaging.frames.FrameHandle` per associated pair: the images are
        read only by ``load()`` (``index`` counts every pair, readable or not)."""
        prev = -math.inf
        t = self._imu[:, 0]
        for n in range(len(self._stamps)):
            stamp = float(self._stamps[n])
            imu = self._imu[(t > prev) & (t <= stamp)]
            yield FrameHandle(n, stamp, imu, functools.partial(self._read_frame, n, n, prev))
            prev = stamp

    def __iter__(self) -> Iterator[RGBDFrame]:
        prev = -math.inf
        index = 0
        for n in range(len(self._stamps)):
            try:
                frame = self._read_frame(n, index, prev)
            except DataError:
                if not self.skip_bad:
                    raise
                self.skipped += 1
                continue
            prev = frame.stamp_s
            index += 1
            yield frame


def _undistort_maps(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV remap tables taking the distorted image to a pinhole image with the same K."""
    import cv2

    K = intr.K
    D = np.asarray(intr.distortion, dtype=np.float64)
    return cv2.initUndistortRectifyMap(K, D, None, K, (intr.width, intr.height), cv2.CV_32FC1)


def _fmt(v: float) -> str:
    return "nan" if not math.isfinite(v) else repr(float(v))


def tum_pose_line(
    stamp_s: float, position_m: Any, quat_xyzw: Any, *, digits: int | None = 6
) -> str:
    """One line of a TUM trajectory file: ``timestamp tx ty tz qx qy qz qw`` (no newline).

    The one writer of TUM pose lines (run trajectories, ground truth, exported folders).

    Parameters
    ----------
    stamp_s : float
        Time, s.
    position_m : array_like
        (3,) position of the camera in the world, m.
    quat_xyzw : array_like
        (4,) orientation, unit quaternion, scalar last (TUM order).
    digits : int or None
        Decimals of every number (6: the TUM tools' precision); None writes the shortest text
        that reads back to the same float64 (``repr``), so a file round-trips exactly.
    """
    p = np.asarray(position_m, dtype=np.float64).reshape(3)
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(4)
    vals = (float(stamp_s), *p, *q)
    if digits is None:
        return " ".join(_fmt(v) for v in vals)
    return " ".join(f"{v:.{int(digits)}f}" for v in vals)


def parse_tum_pose_line(line: str) -> tuple[float, np.ndarray, np.ndarray] | None:
    """Read one TUM pose line; None for a blank line, a ``#`` comment or a malformed line.

    Returns
    -------
    tuple or None
        ``(stamp_s, position_m (3,), quat_xyzw (4,))``, all finite.
    """
    s = line.strip()
    if not s or s.startswith("#"):
        return None
    try:
        v = np.array([float(x) for x in s.split()])
    except ValueError:
        return None
    if len(v) != 8 or not np.all(np.isfinite(v)):
        return None
    return float(v[0]), v[1:4], v[4:8]


def write_tum_folder(
    source_or_frames: Source | Iterable[RGBDFrame],
    out_dir: str | Path,
    objects: list[dict[str, Any]] | None = None,
) -> int:
    """Write frames as a TUM RGB-D folder that :class:`TumSource` reads back.

    Writes ``rgb/NNNNNN.png`` (8-bit RGB), ``depth/NNNNNN.png`` (uint16, metres × depth_scale,
    rounded; depths beyond 65535 units are written as 0 = invalid), ``rgb.txt``, ``depth.txt``
    (equal timestamps, so association is exact), ``groundtruth.txt`` (frames with a pose),
    ``imu.txt`` (every frame's IMU rows, ``nan`` for a missing sensor), ``camera.json`` (the
    frames' intrinsics), ``labels/NNNNNN.png`` (uint16, label + 1) when frames carry
    ``labels_gt``, and ``objects.json`` when ``objects`` is given or the source has a
    non-empty ``objects`` attribute. Timestamps are written with full float precision.

    Parameters
    ----------
    source_or_frames : Source or iterable of RGBDFrame
        What to write; all frames must share one intrinsics.
    out_dir : str or Path
        Created if needed; existing files of the same names are overwritten.
    objects : list of dict, optional
        JSON-able ground-truth objects.

    Returns
    -------
    int
        Number of frames written.

    Raises
    ------
    InputError
        Not frames, frames with differing intrinsics or decreasing timestamps.
    DataError
        A file cannot be written.
    """
    import cv2

    out = Path(out_dir)
    if objects is None:
        objects = getattr(source_or_frames, "objects", None) or None
    if objects is not None:
        try:
            objects_text = json.dumps(list(objects), indent=1, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise InputError(f"objects: expected a JSON-able list of dicts: {exc}") from exc
    try:
        for sub in ("rgb", "depth"):
            (out / sub).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"{out}: cannot create the output folder: {exc}") from exc
    rgb_lines = ["# color images", "# written by cans", "# timestamp filename"]
    depth_lines = ["# depth maps", "# written by cans", "# timestamp filename"]
    gt_lines = [
        "# ground truth trajectory",
        "# written by cans",
        "# timestamp tx ty tz qx qy qz qw",
    ]
    imu_lines = ["# imu data", "# written by cans", "# timestamp wx wy wz ax ay az"]
    intr: Intrinsics | None = None
    any_labels = False
    any_gt = False
    last = -math.inf
    n = 0
    from scipy.spatial.transform import Rotation

    def _write(path: Path, img: np.ndarray) -> None:
        try:
            ok = cv2.imwrite(str(path), img)
        except cv2.error as exc:
            raise DataError(f"{path}: cannot write image: {exc}") from exc
        if not ok:
            raise DataError(f"{path}: cannot write image")

    for frame in source_or_frames:
        if not isinstance(frame, RGBDFrame):
            raise InputError(f"expected RGBDFrame objects, got {type(frame).__name__}")
        if intr is None:
            intr = frame.intrinsics
        elif frame.intrinsics != intr:
            raise InputError(
                f"frame {frame.index}: intrinsics differ from the first frame's; a TUM folder "
                "has one camera"
            )
        if frame.stamp_s <= last:
            raise InputError(
                f"frame {frame.index}: timestamp {frame.stamp_s} does not increase (previous {last})"
            )
        last = frame.stamp_s
        name = f"{n:06d}.png"
        stamp = _fmt(frame.stamp_s)
        _write(out / "rgb" / name, cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        raw = np.rint(frame.depth_m.astype(np.float64) * intr.depth_scale)
        raw[(raw > 65535) | (raw < 0)] = 0
        _write(out / "depth" / name, raw.astype(np.uint16))
        rgb_lines.append(f"{stamp} rgb/{name}")
        depth_lines.append(f"{stamp} depth/{name}")
        if frame.labels_gt is not None:
            if not any_labels:
                (out / "labels").mkdir(exist_ok=True)
                any_labels = True
            lab = frame.labels_gt.astype(np.int64) + 1
            if lab.min() < 0 or lab.max() > 65535:
                raise InputError(f"frame {frame.index}: labels_gt outside -1..65534")
            _write(out / "labels" / name, lab.astype(np.uint16))
        if frame.T_world_camera_gt is not None:
            any_gt = True
            T = frame.T_world_camera_gt
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            gt_lines.append(tum_pose_line(frame.stamp_s, T[:3, 3], q, digits=None))
        for row in frame.imu:
            imu_lines.append(" ".join(_fmt(v) for v in row))
        n += 1
    if intr is None:
        raise InputError("write_tum_folder: no frames to write")
    try:
        (out / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
        (out / "depth.txt").write_text("\n".join(depth_lines) + "\n")
        if any_gt:
            (out / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
        if len(imu_lines) > 3:
            (out / "imu.txt").write_text("\n".join(imu_lines) + "\n")
        cam = intr.to_dict()
        if not cam["distortion"]:
            del cam["distortion"]
        (out / "camera.json").write_text(json.dumps(cam, indent=1) + "\n")
        if objects is not None:
            (out / "objects.json").write_text(objects_text + "\n")
    except OSError as exc:
        raise DataError(f"{out}: cannot write: {exc}") from exc
    return n
