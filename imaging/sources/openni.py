"""OpenNI2 sources: ``.oni`` recordings (``oni:FILE``) and live devices (``openni[:URI]``).

Uses the PyPI ``openni`` bindings (``from openni import openni2``) on top of Debian's
``libopenni2-0``. ``openni2.initialize(dir)`` wants a directory holding a file named
``libOpenNI2.so`` and an ``OpenNI2/Drivers`` folder beside it; Debian installs only
``libOpenNI2.so.0`` and ``OpenNI2/Drivers/lib*.so.0`` under the multiarch library folder, so
:func:`openni_redist_dir` builds such a directory of symbolic links in the user's cache folder
(``$XDG_CACHE_HOME/cans/openni2``, by default ``~/.cache/cans/openni2``). Debian's loader looks
for drivers named ``lib*.so.0`` (measured: with ``.so`` names it finds none), so the links keep
the installed names.

Frames: depth (``DEPTH_1_MM``, or ``DEPTH_100_UM``) and colour (``RGB888``) are paired by
timestamp, at most ``imaging.sources.max_association_dt_s`` apart; an unpaired frame is dropped.
Recordings are played in OpenNI's manual mode (speed -1: the next frame is decoded when the
previous one was read, so none is dropped and the result does not depend on machine load), with
repeat off; reading stops when every stream has delivered the frame count the file reports, or
when no frame arrives within ``imaging.sources.oni_timeout_s`` — it never blocks at the end.
OpenNI files store no intrinsics: the Kinect v1 defaults (fx = fy = 525, cx = 319.5, cy = 239.5
at 640×480, scaled to the stream's resolution) are used unless a ``camera.json`` lies beside the
file. Depth is pre-registered to colour in a recording; a live device is asked for depth-to-colour
registration and depth/colour frame sync where it offers them.
"""

from __future__ import annotations

import glob
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cans.config import CansConfig
from cans.config.errors import DataError
from cans.imaging.frames import Intrinsics, RGBDFrame, Source
from cans.imaging.sources.intrinsics import KINECT_V1_DEFAULT, intrinsics_from_json

__all__ = ["OpenNISource", "find_libopenni2", "openni_redist_dir"]

_LIB = "libOpenNI2.so.0"
_APT_HINT = "install it with: apt-get install libopenni2-0"


def find_libopenni2(search: list[str] | None = None) -> Path:
    """Locate Debian's ``libOpenNI2.so.0`` that has an ``OpenNI2/Drivers`` folder beside it.

    Parameters
    ----------
    search : list of str, optional
        Glob patterns of candidate library files; by default the multiarch and plain library
        folders and what ``ldconfig -p`` lists.

    Raises
    ------
    DataError
        The library is not installed (the message says how to install it).
    """
    if search is None:
        search = [
            f"/usr/lib/*/{_LIB}",
            f"/lib/*/{_LIB}",
            f"/usr/lib/{_LIB}",
            f"/usr/lib64/{_LIB}",
            f"/usr/local/lib/{_LIB}",
        ]
        try:
            listing = subprocess.run(
                ["ldconfig", "-p"], capture_output=True, text=True, timeout=10, check=False
            ).stdout
        except (OSError, subprocess.SubprocessError):
            listing = ""
        for line in listing.splitlines():
            if _LIB in line and "=>" in line:
                search.append(line.split("=>", 1)[1].strip())
    for pattern in search:
        for hit in sorted(glob.glob(pattern)):
            lib = Path(hit).resolve()
            for libdir in (Path(hit).parent, lib.parent):
                if (libdir / "OpenNI2" / "Drivers").is_dir():
                    return Path(hit)
    raise DataError(
        f"OpenNI2 runtime library {_LIB} with its OpenNI2/Drivers not found; {_APT_HINT}"
    )


def _cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "cans" / "openni2"


def _link(target: Path, link: Path) -> None:
    """Point ``link`` at ``target``; atomic (a new link renamed over the old one), so
    processes building the same cache at once do not trip over each other."""
    if link.is_symlink() and Path(os.readlink(link)) == target:
        return
    tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(target)
    os.replace(tmp, link)


def openni_redist_dir(cache: Path | None = None, lib: Path | None = None) -> Path:
    """Build (or refresh) a directory ``openni2.initialize()`` accepts; return its path.

    The directory holds ``libOpenNI2.so`` → the installed ``libOpenNI2.so.0`` and
    ``OpenNI2/Drivers/<each installed driver>`` → the installed driver files (same names).

    Parameters
    ----------
    cache : Path, optional
        Where to build it; ``$XDG_CACHE_HOME/cans/openni2`` (``~/.cache/cans/openni2``) by default.
    lib : Path, optional
        The installed library; found by :func:`find_libopenni2` by default.

    Raises
    ------
    DataError
        The library is missing, or the directory cannot be created.
    """
    lib = Path(lib) if lib is not None else find_libopenni2()
    drivers_src = lib.parent / "OpenNI2" / "Drivers"
    if not drivers_src.is_dir():
        drivers_src = lib.resolve().parent / "OpenNI2" / "Drivers"
    drivers = sorted(p for p in drivers_src.glob("lib*.so*") if p.is_file())
    if not drivers:
        raise DataError(f"{drivers_src}: no OpenNI2 drivers found; {_APT_HINT}")
    root = Path(cache) if cache is not None else _cache_root()
    try:
        (root / "OpenNI2" / "Drivers").mkdir(parents=True, exist_ok=True)
        _link(lib.resolve(), root / "libOpenNI2.so")
        wanted = {d.name for d in drivers}
        for old in (root / "OpenNI2" / "Drivers").iterdir():
            if old.name not in wanted and not old.name.startswith("."):
                old.unlink(missing_ok=True)
        for d in drivers:
            _link(d.resolve(), root / "OpenNI2" / "Drivers" / d.name)
    except OSError as exc:
        raise DataError(f"{root}: cannot build the OpenNI2 library folder: {exc}") from exc
    return root


def _openni2() -> Any:
    """Import and initialise the bindings once per process."""
    try:
        from openni import openni2
    except ImportError as exc:
        raise DataError(
            f"the Python package 'openni' is missing: pip install openni ({exc})"
        ) from exc
    if not openni2.is_initialized():
        redist = openni_redist_dir()
        try:
            openni2.initialize(str(redist))
        except Exception as exc:  # InitializationError or an OSError from ctypes
            raise DataError(
                f"OpenNI2 could not be initialised from {redist}: {exc}; {_APT_HINT}"
            ) from exc
    return openni2


class OpenNISource(Source):
    """RGB-D frames from an OpenNI2 recording or device (see the module docstring).

    Parameters
    ----------
    target : str or None
        The ``.oni`` file (``is_file``), or a device URI (None = the first device).
    config : CansConfig, optional
        ``imaging.sources``: ``max_association_dt_s``, ``oni_timeout_s``, ``skip_bad``.
    is_file : bool
        Whether ``target`` is a recording.

    Attributes
    ----------
    intrinsics : Intrinsics
        ``camera.json`` beside the file, else (live devices) from the colour stream's field of
        view, else the Kinect v1 defaults; depth_scale from the depth pixel format.
    intrinsics_origin : str
        Which of these it is.
    registered : bool
        True: recordings are pre-registered; devices are set to depth-to-colour registration
        where supported (``device_registration`` tells whether that succeeded).
    frame_counts : tuple of int or None
        (depth, colour) frame counts the recording reports; None for devices.
    dropped : int
        Frames dropped because no partner was within the association window.

    Raises
    ------
    DataError
        The file is missing or not an OpenNI recording, no device, no depth or colour stream,
        or the OpenNI2 runtime is missing.
    """

    registered = True

    def __init__(
        self, target: str | None, config: CansConfig | None = None, *, is_file: bool
    ) -> None:
        cfg = (config if config is not None else CansConfig()).imaging.sources
        self.max_dt_s = float(cfg.max_association_dt_s)
        self.timeout_s = float(cfg.oni_timeout_s)
        self.skip_bad = bool(cfg.skip_bad)
        self.skipped = 0
        self.dropped = 0
        self.is_file = is_file
        self.device_registration = False
        self.frame_counts: tuple[int, int] | None = None
        self.objects: list[dict[str, Any]] = []
        self._dev = self._depth = self._color = None
        self._started = False
        if is_file:
            if target is None:
                raise DataError("oni: needs a file path")
            self.path: Path | None = Path(target).expanduser()
            if not self.path.is_file():
                raise DataError(f"{self.path}: OpenNI recording not found")
            with open(self.path, "rb") as fh:
                magic = fh.read(4)
            if magic[:2] != b"NI":
                raise DataError(f"{self.path}: not an OpenNI recording (file magic {magic!r})")
        else:
            self.path = None
        openni2 = _openni2()
        self._ni = openni2
        try:
            if is_file:
                self._dev = openni2.Device.open_file(str(self.path.resolve()).encode())
            elif target:
                self._dev = openni2.Device(target.encode())
            else:
                self._dev = openni2.Device.open_any()
        except Exception as exc:
            what = str(self.path) if is_file else f"OpenNI device {target or '(any)'}"
            raise DataError(f"{what}: cannot open: {exc}") from exc
        if not is_file and target and self._dev.is_file():
            # openni:URI naming a recording: play it as a file (manual, bounded).
            self.is_file, self.path = True, Path(target).expanduser()
        try:
            self._depth = self._dev.create_depth_stream()
            self._color = self._dev.create_color_stream()
        except Exception as exc:
            self.close()
            raise DataError(f"{self._what()}: needs a depth and a colour stream: {exc}") from exc
        if self._depth is None or self._color is None:
            self.close()
            raise DataError(f"{self._what()}: needs a depth and a colour stream")
        self._configure()

    def _what(self) -> str:
        return str(self.path) if self.path is not None else "OpenNI device"

    def _configure(self) -> None:
        ni = self._ni
        c_api = __import__("openni._openni2", fromlist=["OniPixelFormat"])
        dmode = self._depth.get_video_mode()
        cmode = self._color.get_video_mode()
        fmt = c_api.OniPixelFormat
        if dmode.pixelFormat == fmt.ONI_PIXEL_FORMAT_DEPTH_1_MM:
            scale = 1000.0
        elif dmode.pixelFormat == fmt.ONI_PIXEL_FORMAT_DEPTH_100_UM:
            scale = 10000.0
        else:
            self.close()
            raise DataError(f"{self._what()}: unsupported depth pixel format {dmode.pixelFormat}")
        if cmode.pixelFormat != fmt.ONI_PIXEL_FORMAT_RGB888:
            if self.is_file:
                self.close()
                raise DataError(
                    f"{self._what()}: colour pixel format {cmode.pixelFormat}, expected RGB888"
                )
            try:
                cmode.pixelFormat = fmt.ONI_PIXEL_FORMAT_RGB888
                self._color.set_video_mode(cmode)
            except Exception as exc:
                self.close()
                raise DataError(f"{self._what()}: cannot set RGB888 colour: {exc}") from exc
        if (dmode.resolutionX, dmode.resolutionY) != (cmode.resolutionX, cmode.resolutionY):
            self.close()
            raise DataError(
                f"{self._what()}: depth {dmode.resolutionX}x{dmode.resolutionY} and colour "
                f"{cmode.resolutionX}x{cmode.resolutionY} differ; registered streams need one size"
            )
        w, h = int(cmode.resolutionX), int(cmode.resolutionY)
        cam = self.path.parent / "camera.json" if self.path is not None else None
        if cam is not None and cam.is_file():
            intr = intrinsics_from_json(cam, default_scale=scale)
            if (intr.width, intr.height) != (w, h):
                self.close()
                raise DataError(
                    f"{cam}: is for {intr.width}x{intr.height}, the streams are {w}x{h}"
                )
            self.intrinsics = Intrinsics(
                intr.fx, intr.fy, intr.cx, intr.cy, w, h, scale, intr.distortion
            )
            self.intrinsics_origin = "camera.json"
        elif not self.is_file and (fov := self._color_fov()) is not None:
            # A live device reports its colour field of view: f = (size / 2) / tan(fov / 2).
            hfov, vfov = fov
            self.intrinsics = Intrinsics(
                (w / 2) / np.tan(hfov / 2),
                (h / 2) / np.tan(vfov / 2),
                (w - 1) / 2,
                (h - 1) / 2,
                w,
                h,
                scale,
            )
            self.intrinsics_origin = "device field of view"
        else:
            k = KINECT_V1_DEFAULT
            sx, sy = w / k["width"], h / k["height"]
            self.intrinsics = Intrinsics(
                k["fx"] * sx,
                k["fy"] * sy,
                (k["cx"] + 0.5) * sx - 0.5,
                (k["cy"] + 0.5) * sy - 0.5,
                w,
                h,
                scale,
            )
            self.intrinsics_origin = "Kinect v1 defaults"
        if self.is_file:
            pb = self._dev.playback
            self.frame_counts = (
                int(pb.get_number_of_frames(self._depth)),
                int(pb.get_number_of_frames(self._color)),
            )
            # Repeat stays on: with repeat off, closing the device after the player hit the
            # end of the file crashed libOpenNI2 in 1 of 30 runs; with repeat on, 0 of 60. The
            # end is found by frame counts and by the frame index going back (a wrap).
            pb.set_repeat_enabled(True)
            pb.set_speed(-1.0)  # manual: advance when a frame was read
        else:
            mode = ni.IMAGE_REGISTRATION_DEPTH_TO_COLOR
            try:
                if self._dev.is_image_registration_mode_supported(mode):
                    self._dev.set_image_registration_mode(mode)
                    self.device_registration = True
            except Exception:
                self.device_registration = False
            try:
                self._dev.set_depth_color_sync_enabled(True)
            except Exception:
                pass

    def _color_fov(self) -> tuple[float, float] | None:
        """(horizontal, vertical) colour field of view, radians, if the device reports it."""
        import ctypes

        from openni import _openni2 as c_api

        try:
            h = self._color.get_property(c_api.ONI_STREAM_PROPERTY_HORIZONTAL_FOV, ctypes.c_float)
            v = self._color.get_property(c_api.ONI_STREAM_PROPERTY_VERTICAL_FOV, ctypes.c_float)
        except Exception:
            return None
        hv, vv = float(h.value), float(v.value)
        ok = all(np.isfinite(x) and 0.1 < x < 3.0 for x in (hv, vv))
        return (hv, vv) if ok else None

    def __len__(self) -> int:
        if self.frame_counts is None:
            raise TypeError("a live OpenNI device has no length")
        return min(self.frame_counts)

    def _raw_frames(self) -> Iterator[tuple[str, float, np.ndarray]]:
        """Yield ("depth"|"color", stamp_s, array) as the streams deliver them."""
        ni = self._ni
        self._depth.start()
        self._color.start()
        self._started = True
        got = {"depth": 0, "color": 0}
        last_index = {"depth": -1, "color": -1}
        done = {"depth": False, "color": False}
        streams = [self._depth, self._color]
        while True:
            if self.frame_counts is not None:
                done["depth"] |= got["depth"] >= self.frame_counts[0]
                done["color"] |= got["color"] >= self.frame_counts[1]
            if done["depth"] and done["color"]:
                return
            ready = ni.wait_for_any_stream(streams, timeout=self.timeout_s)
            if ready is None:
                if self.is_file:
                    return
                raise DataError(f"{self._what()}: no frame within {self.timeout_s} s")
            kind = "depth" if ready is self._depth else "color"
            frame = ready.read_frame()
            if self.is_file and (done[kind] or frame.frameIndex <= last_index[kind]):
                done[kind] = True  # the recording wrapped around on this stream
                frame.close()
                continue
            last_index[kind] = frame.frameIndex
            got[kind] += 1
            stamp = frame.timestamp * 1e-6
            try:
                if kind == "depth":
                    data = np.frombuffer(frame.get_buffer_as_uint16(), dtype=np.uint16)
                    arr = data.reshape(frame.height, frame.width).copy()
                else:
                    data = np.frombuffer(frame.get_buffer_as_uint8(), dtype=np.uint8)
                    arr = data.reshape(frame.height, frame.width, 3).copy()
                index = frame.frameIndex
            except ValueError as exc:
                index = frame.frameIndex
                frame.close()
                if not self.skip_bad:
                    raise DataError(f"{self._what()}: bad {kind} frame {index}: {exc}") from exc
                self.skipped += 1
                continue
            frame.close()  # release the driver's buffer now, not at garbage collection
            yield kind, stamp, arr

    def __iter__(self) -> Iterator[RGBDFrame]:
        if self._dev is None:
            raise DataError(f"{self._what()}: the source is closed")
        if self._started:
            raise DataError(f"{self._what()}: an OpenNI source can be iterated only once")
        pending: dict[str, tuple[float, np.ndarray] | None] = {"depth": None, "color": None}
        index = 0
        intr = self.intrinsics
        for kind, stamp, arr in self._raw_frames():
            other = "color" if kind == "depth" else "depth"
            pending[kind] = (stamp, arr) if pending[kind] is None else self._drop(stamp, arr)
            mate = pending[other]
            if mate is None:
                continue
            if abs(mate[0] - stamp) > self.max_dt_s:
                # The older one can never be paired with anything later.
                older = other if mate[0] < stamp else kind
                pending[older] = None
                self.dropped += 1
                continue
            (_td, depth), (tc, rgb) = pending["depth"], pending["color"]
            pending = {"depth": None, "color": None}
            yield RGBDFrame(
                index=index,
                stamp_s=tc,
                rgb=rgb,
                depth_m=depth.astype(np.float32) / np.float32(intr.depth_scale),
                intrinsics=intr,
            )
            index += 1

    def _drop(self, stamp: float, arr: np.ndarray) -> tuple[float, np.ndarray]:
        # A second frame of the same stream before a partner: keep the newer one.
        self.dropped += 1
        return stamp, arr

    def close(self) -> None:
        # Order matters: stopping and destroying one stream while the player still feeds the
        # other crashes libOpenNI2 now and then (in oniDeviceClose); stopping every stream
        # first, then closing them, does not (docs/decisions.md)
        streams = [s for s in (self._depth, self._color) if s is not None]
        for s in streams:
            try:
                s.stop()
            except Exception:
                pass
        for s in streams:
            try:
                s.close()
            except Exception:
                pass
        self._depth = self._color = None
        if self._dev is not None:
            try:
                self._dev.close()
            except Exception:
                pass
            self._dev = None
