"""Opening RGB-D sources by ``SRC`` string: the registry of source kinds.

``SRC`` strings (see ``docs/sources.md``):

=====================  ===============================================================
``tum:PATH``           a TUM RGB-D folder (:class:`cans.imaging.sources.tum.TumSource`)
``oni:FILE``           an OpenNI ``.oni`` recording (:class:`cans.imaging.sources.openni.OpenNISource`)
``openni[:URI]``       a live OpenNI2 device, the first one or the one at ``URI``
``mat:FILE``           MATLAB ``.mat`` frames (:class:`cans.imaging.sources.matfile.MatSource`)
``bag:FILE[?...]``     a ROS 1 ``.bag`` or ROS 2 bag (:class:`cans.imaging.sources.bag.BagSource`)
``synthetic[:SEED]``   the project's scene generator (``cans.imaging.sources.synthetic.SyntheticSource``)
=====================  ===============================================================

Every source yields :class:`~cans.imaging.frames.RGBDFrame` objects whose depth is registered to
the colour image. TUM, OpenNI and the synthetic generator are pre-registered (the driver or the
renderer already maps depth into the colour camera); for a source that is not,
:func:`cans.imaging.sources.registration.register_depth_to_color` is the pipeline step that does it.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from cans.config import CansConfig
from cans.config.errors import DataError, InputError
from cans.imaging.frames import FrameHandle, Intrinsics, RGBDFrame, Source

__all__ = [
    "SCHEMES",
    "FrameLimit",
    "SourceSpec",
    "open_source",
    "parse_src",
]

#: The source kinds an ``SRC`` string may name.
SCHEMES = ("tum", "oni", "openni", "mat", "bag", "synthetic")


@dataclass(frozen=True)
class SourceSpec:
    """A parsed ``SRC`` string: the kind of source and its argument (path, URI or seed)."""

    scheme: str
    arg: str | None


def parse_src(src: str) -> SourceSpec:
    """Split an ``SRC`` string into scheme and argument.

    Parameters
    ----------
    src : str
        ``tum:PATH``, ``oni:FILE``, ``openni``, ``openni:URI``, ``mat:FILE``, ``bag:FILE``
        (``bag:FILE?rgb=TOPIC&depth=TOPIC&info=TOPIC&imu=TOPIC``), ``synthetic`` or
        ``synthetic:SEED``. Only the first ``:`` separates, so paths and URIs may contain more.

    Returns
    -------
    SourceSpec

    Raises
    ------
    InputError
        Unknown scheme, a missing path, or a seed that is not a non-negative integer.
    """
    if not isinstance(src, str) or not src.strip():
        raise InputError(f"SRC: expected a string like 'tum:PATH' or 'synthetic:5', got {src!r}")
    scheme, sep, arg = src.strip().partition(":")
    scheme = scheme.lower()
    if scheme not in SCHEMES:
        raise InputError(
            f"SRC {src!r}: unknown source kind {scheme!r}; expected one of "
            "tum:PATH, oni:FILE, openni[:URI], mat:FILE, bag:FILE, synthetic[:SEED]"
        )
    if scheme in ("tum", "oni", "mat", "bag"):
        if not sep or not arg:
            raise InputError(f"SRC {src!r}: {scheme}: needs a path, e.g. '{scheme}:/data/x'")
        return SourceSpec(scheme, arg)
    if scheme == "synthetic":
        if not sep or arg == "":
            return SourceSpec(scheme, "0")
        if not arg.isdigit():
            raise InputError(f"SRC {src!r}: the synthetic seed must be a non-negative integer")
        return SourceSpec(scheme, str(int(arg)))
    return SourceSpec(scheme, arg if sep and arg else None)


class FrameLimit(Source):
    """Yield at most ``frames`` frames of another source (and look like it otherwise)."""

    def __init__(self, inner: Source, frames: int) -> None:
        self._inner = inner
        self.frames = frames

    @property
    def intrinsics(self) -> Intrinsics:  # type: ignore[override]
        return self._inner.intrinsics

    @property
    def skipped(self) -> int:  # type: ignore[override]
        return self._inner.skipped

    @property
    def inner(self) -> Source:
        """The wrapped source."""
        return self._inner

    def __getattr__(self, name: str) -> Any:
        # Only called for attributes not found normally: objects, registered, path...
        if name.startswith("__") or name == "_inner":
            raise AttributeError(name)
        return getattr(self._inner, name)

    def __len__(self) -> int:
        return min(len(self._inner), self.frames)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[RGBDFrame]:
        if self.frames <= 0:
            return
        for n, frame in enumerate(self._inner, start=1):
            yield frame
            if n >= self.frames:
                break

    def handles(self) -> Iterator[FrameHandle]:
        if self.frames <= 0:
            return
        for n, handle in enumerate(self._inner.handles(), start=1):
            yield handle
            if n >= self.frames:
                break

    def close(self) -> None:
        self._inner.close()


def open_source(src: str, config: CansConfig | None = None, *, frames: int | None = None) -> Source:
    """Open the RGB-D source an ``SRC`` string names.

    Parameters
    ----------
    src : str
        See :func:`parse_src`.
    config : CansConfig, optional
        Effective configuration (``imaging.sources`` tunes the readers); defaults if omitted.
    frames : int, optional
        Yield at most this many frames.

    Returns
    -------
    Source
        Iterate it for frames; close it (or use ``with``) when done.

    Raises
    ------
    InputError
        A malformed ``SRC`` or a negative ``frames``.
    DataError
        The file, folder or device cannot be opened.
    """
    spec = parse_src(src)
    if frames is not None and (isinstance(frames, bool) or int(frames) != frames or frames < 0):
        raise InputError(f"frames: expected a non-negative integer, got {frames!r}")
    cfg = config if config is not None else CansConfig()
    if not isinstance(cfg, CansConfig):
        raise InputError(f"config: expected a CansConfig, got {type(cfg).__name__}")
    source: Source
    if spec.scheme == "tum":
        from cans.imaging.sources.tum import TumSource

        source = TumSource(spec.arg, cfg)
    elif spec.scheme == "oni":
        from cans.imaging.sources.openni import OpenNISource

        source = OpenNISource(spec.arg, cfg, is_file=True)
    elif spec.scheme == "openni":
        from cans.imaging.sources.openni import OpenNISource

        source = OpenNISource(spec.arg, cfg, is_file=False)
    elif spec.scheme == "mat":
        from cans.imaging.sources.matfile import MatSource

        source = MatSource(spec.arg, cfg)
    elif spec.scheme == "bag":
        from cans.imaging.sources.bag import BagSource

        source = BagSource(spec.arg, cfg)
    else:
        try:
            from cans.imaging.sources.synthetic import SyntheticSource
        except ImportError as exc:  # pragma: no cover - only before the generator exists
            raise DataError(f"synthetic source unavailable: {exc}") from exc
        if frames:
            return SyntheticSource(int(spec.arg or 0), cfg, frames=int(frames))
        source = SyntheticSource(int(spec.arg or 0), cfg)
    if frames is not None:
        source = FrameLimit(source, int(frames))
    return source
