"""RGB-D frames, camera intrinsics and their validators.

Conventions (docs/conventions.md): images are (row, col[, channel]); ``rgb`` is uint8 H×W×3 in
R, G, B order; ``depth_m`` is float32 H×W in metres along the optical axis with invalid pixels
set to 0 (never NaN inside a frame, so sums and masks stay simple); the camera optical frame has
x right, y down, z forward; poses are ``T_world_camera`` 4×4 (maps camera coordinates to world).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cans.config.errors import InputError
from cans.config.validation import check_array

__all__ = [
    "IMU_COLUMNS",
    "FrameHandle",
    "Intrinsics",
    "RGBDFrame",
    "Source",
    "check_depth_image",
    "check_pose",
    "check_rgb_image",
]

#: Columns of an IMU block: time (s), angular rate (rad/s, camera frame), specific force (m/s^2).
IMU_COLUMNS = ("stamp_s", "wx", "wy", "wz", "ax", "ay", "az")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a (registered) RGB-D camera.

    Attributes
    ----------
    fx, fy : float
        Focal lengths, pixels.
    cx, cy : float
        Principal point, pixels (column, row).
    width, height : int
        Image size, pixels.
    depth_scale : float
        Raw depth units per metre of the source's 16-bit depth images (5000 for TUM, 1000 for
        OpenNI millimetres).
    distortion : tuple of float
        OpenCV distortion coefficients (k1, k2, p1, p2, k3), empty if none.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    depth_scale: float = 5000.0
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "depth_scale"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"Intrinsics.{name}: expected a finite number > 0, got {v!r}")
        for name in ("cx", "cy"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise InputError(f"Intrinsics.{name}: expected a finite number, got {v!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or v <= 0:
                raise InputError(f"Intrinsics.{name}: expected a positive integer, got {v!r}")
        if len(self.distortion) not in (0, 4, 5, 8):
            raise InputError(
                f"Intrinsics.distortion: expected 0, 4, 5 or 8 coefficients, got {len(self.distortion)}"
            )

    @property
    def K(self) -> np.ndarray:
        """The 3×3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict[str, Any]:
        """Plain-type dictionary (for JSON and messages)."""
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
            "depth_scale": self.depth_scale,
            "distortion": list(self.distortion),
        }


def check_rgb_image(
    rgb: Any, name: str = "rgb", shape: tuple[int, int] | None = None
) -> np.ndarray:
    """Return ``rgb`` as a C-contiguous uint8 H×W×3 array, or raise :class:`InputError`."""
    arr = np.asarray(rgb)
    if arr.dtype != np.uint8:
        raise InputError(f"{name}: expected dtype uint8, got {arr.dtype}")
    want = (None, None, 3) if shape is None else (shape[0], shape[1], 3)
    return check_array(arr, name, dtype=np.uint8, shape=want)


def check_depth_image(
    depth: Any, name: str = "depth_m", shape: tuple[int, int] | None = None
) -> np.ndarray:
    """Return ``depth`` as float32 H×W metres with invalid pixels (NaN, inf, ≤ 0) set to 0."""
    arr = np.asarray(depth)
    if arr.dtype.kind != "f":
        raise InputError(
            f"{name}: expected floating-point depth in metres, got dtype {arr.dtype} "
            "(convert raw units with the source's depth_scale first)"
        )
    out = check_array(arr, name, dtype=np.float32, shape=(None, None) if shape is None else shape)
    bad = ~np.isfinite(out) | (out <= 0)
    if bad.any():
        out = np.where(bad, np.float32(0.0), out)  # a new array: the input stays untouched
    return out


def check_pose(T: Any, name: str = "T_world_camera") -> np.ndarray:
    """Return ``T`` as a float64 4×4 rigid transform, or raise :class:`InputError`."""
    arr = check_array(T, name, shape=(4, 4), finite=True)
    R = arr[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise InputError(f"{name}: the rotation block is not a proper rotation matrix")
    if not np.allclose(arr[3], [0, 0, 0, 1]):
        raise InputError(f"{name}: expected last row [0, 0, 0, 1], got {arr[3].tolist()}")
    return arr


@dataclass(frozen=True)
class RGBDFrame:
    """One registered RGB-D frame and what arrived with it.

    Attributes
    ----------
    index : int
        Frame number within its source, from 0.
    stamp_s : float
        Capture time, seconds (the source's clock).
    rgb : numpy.ndarray
        uint8 (H, W, 3), R G B.
    depth_m : numpy.ndarray
        float32 (H, W), metres along the optical axis, 0 = invalid.
    intrinsics : Intrinsics
        Of the (undistorted, registered) images.
    T_world_camera_gt : numpy.ndarray or None
        Ground-truth pose (4, 4) when the source has one; never used by estimators.
    imu : numpy.ndarray
        float64 (n, 7) IMU samples since the previous frame, columns :data:`IMU_COLUMNS`
        (``ax ay az`` NaN where the source has only an accelerometer or only a gyro,
        likewise ``wx wy wz``); (0, 7) when there are none.
    labels_gt : numpy.ndarray or None
        int32 (H, W) ground-truth object label per pixel (synthetic sources), -1 = background.
    """

    index: int
    stamp_s: float
    rgb: np.ndarray
    depth_m: np.ndarray
    intrinsics: Intrinsics
    T_world_camera_gt: np.ndarray | None = None
    imu: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    labels_gt: np.ndarray | None = None

    def __post_init__(self) -> None:
        shape = (self.intrinsics.height, self.intrinsics.width)
        object.__setattr__(self, "rgb", check_rgb_image(self.rgb, "rgb", shape))
        object.__setattr__(self, "depth_m", check_depth_image(self.depth_m, "depth_m", shape))
        if not np.isfinite(self.stamp_s):
            raise InputError(f"stamp_s: expected a finite time, got {self.stamp_s!r}")
        if self.T_world_camera_gt is not None:
            object.__setattr__(self, "T_world_camera_gt", check_pose(self.T_world_camera_gt))
        imu = check_array(self.imu, "imu", shape=(None, 7))
        object.__setattr__(self, "imu", imu)
        if self.labels_gt is not None:
            object.__setattr__(
                self,
                "labels_gt",
                check_array(self.labels_gt, "labels_gt", dtype=np.int32, shape=shape),
            )

    @property
    def valid_depth_fraction(self) -> float:
        """Fraction of pixels with valid depth, 0..1."""
        return float(np.count_nonzero(self.depth_m) / self.depth_m.size)


@dataclass(frozen=True)
class FrameHandle:
    """A recorded frame before its images are read: its time, its IMU samples and a way to read
    it. A consumer that cannot keep up skips handles without paying for the decoding.

    Attributes
    ----------
    index : int
        Position in the recording (0-based, counting every frame of it); the ``index`` of the
        frame :meth:`load` returns.
    stamp_s : float
        Frame time, seconds.
    imu : numpy.ndarray
        float64 (K, 7) IMU samples after the previous handle's time up to this one's
        (:data:`IMU_COLUMNS`; K = 0 without an IMU): a consumer that skips the frame still
        has them.
    reader : callable
        ``reader()`` reads the frame; use :meth:`load`.
    """

    index: int
    stamp_s: float
    imu: np.ndarray
    reader: Callable[[], RGBDFrame] = field(repr=False)

    def load(self) -> RGBDFrame:
        """Read the frame (decode its images).

        Raises
        ------
        DataError
            The frame's files cannot be read (the source's ``skip_bad`` does not apply here:
            the caller decides).
        """
        return self.reader()


class Source(abc.ABC):
    """A stream of :class:`RGBDFrame` objects from a recording, a device or a generator.

    Use as an iterator inside a ``with`` block; ``close()`` releases files and devices.
    Recorded sources know their length (``len(source)``); live devices raise ``TypeError``.

    Attributes
    ----------
    intrinsics : Intrinsics
        Of the frames the source yields.
    skipped : int
        Frames skipped as unreadable so far (with ``skip_bad``).
    """

    intrinsics: Intrinsics
    skipped: int = 0

    @abc.abstractmethod
    def __iter__(self) -> Iterator[RGBDFrame]:
        """Yield frames in time order."""

    def handles(self) -> Iterator[FrameHandle]:
        """Yield a :class:`FrameHandle` per frame, in time order, reading nothing until
        :meth:`FrameHandle.load` is called.

        Recordings with random access (TUM folders, the synthetic sequence) override this so
        that a skipped handle costs no decoding; this default reads every frame as it is
        yielded (a stream such as a live device or an ``.oni`` file cannot skip ahead).
        """
        for frame in self:
            yield FrameHandle(frame.index, frame.stamp_s, frame.imu, lambda f=frame: f)

    def close(self) -> None:  # noqa: B027 - optional hook, most sources hold nothing open
        """Release what the source holds open."""

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
