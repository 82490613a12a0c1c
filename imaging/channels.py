"""Per-pixel channels of an RGB-D frame (thesis section III.A.2; docs/gis.md).

A channel is one (H, W) map of one metric. :func:`compute_channels` produces, by name (the names
of :data:`cans.config.imaging.CHANNEL_NAMES`):

- ``X Y Z``: the point of each pixel in the camera optical frame (x right, y down, z forward),
  metres, from the depth and the pinhole intrinsics: ``X = (col − cx) Z / fx``,
  ``Y = (row − cy) Z / fy``. Valid where the depth is valid and inside the configured range.
- ``R G B``: the colour levels as float32 0..255. Valid everywhere (colour needs no depth).
- ``L u v``: CIE-Luv by OpenCV's 8-bit conversion (``cv2.cvtColor(rgb, cv2.COLOR_RGB2Luv)``,
  D65 white, sRGB gamma), scaled as OpenCV gives them: ``L = 255/100 · L*``,
  ``u = 255/354 · (u* + 134)``, ``v = 255/262 · (v* + 140)``, all 0..255. Valid everywhere.
- the fourteen GIS metrics of :mod:`cans.imaging.gis`, on the terrain ``h = −Z`` over the
  ``(X, Y)`` plane (the camera looks down on the scene like a satellite on a DEM), from the depth
  after an optional mask-normalised Gaussian smoothing, with depth edges (a jump larger than
  ``gis_max_depth_step`` × depth per pixel of offset in the raw depth) breaking the stencil.

Invalid pixels hold 0 in every channel (never NaN or inf) and are False in the channel's mask.
Per-channel saturation (clip to ``[lo, hi]``) and noise (dead band ``|v| ≤ noise → 0``) limits
come from :class:`cans.config.imaging.ChannelConfig` ``limits``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from functools import cached_property, lru_cache
from typing import Any

import cv2
import numpy as np

from cans.config.errors import InputError
from cans.config.imaging import CHANNEL_NAMES, ChannelConfig, ImagingConfig
from cans.config.metrics import COLOUR
from cans.imaging import _gis_kernels as _k
from cans.imaging.frames import Intrinsics, RGBDFrame, check_depth_image, check_rgb_image
from cans.imaging.gis import GIS_METRICS, _compute_metrics

__all__ = [
    "COLOUR_CHANNELS",
    "GEOMETRY_CHANNELS",
    "Channels",
    "compute_channels",
    "luv_from_rgb",
    "points_from_depth",
]

#: Channels computed from the depth (valid only where the depth is).
GEOMETRY_CHANNELS = ("X", "Y", "Z", *GIS_METRICS)
#: Channels computed from the colour image (valid everywhere).
COLOUR_CHANNELS = COLOUR


class Channels:
    """A stack of named per-pixel channels of one frame.

    Attributes
    ----------
    names : tuple of str
        Channel names, in stack order.
    data : numpy.ndarray
        float32 (H, W, C) values; 0 wherever a channel is invalid; never NaN or inf.
    masks : tuple of numpy.ndarray
        One read-only bool (H, W) validity mask per channel (channels computed from the same
        data share one mask object). Built on first use: the masks of the GIS channels are
        upsampled from their (decimated) grid only when asked for.
    valid : numpy.ndarray
        bool (H, W): where every channel of the stack is valid (built on first use).

    Parameters
    ----------
    names, data
        As the attributes.
    masks : sequence
        Per channel, a bool (H, W) array or a callable without arguments that returns one.
    """

    def __init__(self, names: Sequence[str], data: np.ndarray, masks: Sequence[Any]) -> None:
        self.names = tuple(names)
        self.data = data
        if len(masks) != len(self.names):
            raise InputError(f"masks: expected {len(self.names)} masks, got {len(masks)}")
        self._mask_src = list(masks)
        self._mask_done: dict[int, np.ndarray] = {}

    @property
    def shape(self) -> tuple[int, int]:
        """Image size (H, W)."""
        return (int(self.data.shape[0]), int(self.data.shape[1]))

    def _mask_at(self, i: int) -> np.ndarray:
        m = self._mask_done.get(i)
        if m is None:
            src = self._mask_src[i]
            m = src() if callable(src) else src
            m.flags.writeable = False
            self._mask_done[i] = m
        return m

    @property
    def masks(self) -> tuple[np.ndarray, ...]:
        """Per channel, the read-only bool (H, W) validity (built on first use)."""
        return tuple(self._mask_at(i) for i in range(len(self.names)))

    @cached_property
    def valid(self) -> np.ndarray:
        """bool (H, W): where every channel of the stack is valid (built on first use)."""
        distinct: dict[int, np.ndarray] = {}
        for m in self.masks:
            distinct.setdefault(id(m), m)
        ms = list(distinct.values())
        joint = ms[0].copy()
        for m in ms[1:]:
            np.logical_and(joint, m, out=joint)
        return joint

    @cached_property
    def channel_valid(self) -> np.ndarray:
        """bool (H, W, C): where each channel is valid (built on first use)."""
        return np.stack(self.masks, axis=2)

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self) -> Iterator[str]:
        return iter(self.names)

    def __contains__(self, name: object) -> bool:
        return name in self.names

    def index(self, name: str) -> int:
        """Position of channel ``name`` in the stack, or :class:`InputError`."""
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(f"channel {name!r} is not in this stack {list(self.names)}") from None

    def __getitem__(self, name: str) -> np.ndarray:
        """The float32 (H, W) values of channel ``name`` (a view)."""
        return self.data[:, :, self.index(name)]

    def mask(self, name: str) -> np.ndarray:
        """The read-only bool (H, W) validity of channel ``name``."""
        return self._mask_at(self.index(name))

    def stack(self, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Values (H, W, k) float32 and joint validity (H, W) of the channels ``names``."""
        idx = [self.index(n) for n in names]
        if not idx:
            raise InputError("names: expected at least one channel name")
        joint = self._mask_at(idx[0]).copy()
        for i in idx[1:]:
            np.logical_and(joint, self._mask_at(i), out=joint)
        return np.ascontiguousarray(self.data[:, :, idx]), joint


def points_from_depth(depth_m: Any, intrinsics: Intrinsics) -> np.ndarray:
    """The organised point cloud (H, W, 3) float32 of a depth image, camera optical frame, metres.

    Parameters
    ----------
    depth_m : array_like
        Float (H, W) depth along the optical axis, metres; 0, NaN, inf or negative = invalid.
    intrinsics : Intrinsics
        Pinhole intrinsics of the depth image (its width and height must match).

    Returns
    -------
    numpy.ndarray
        float32 (H, W, 3) ``X, Y, Z``; (0, 0, 0) at invalid pixels.
    """
    if not isinstance(intrinsics, Intrinsics):
        raise InputError(f"intrinsics: expected an Intrinsics, got {type(intrinsics).__name__}")
    depth = check_depth_image(depth_m, "depth_m", (intrinsics.height, intrinsics.width))
    out = np.empty(depth.shape + (3,), dtype=np.float32)
    xn, yn = _normalised_coords(intrinsics)
    np.multiply(xn, depth, out=out[:, :, 0])
    np.multiply(yn, depth, out=out[:, :, 1])
    out[:, :, 2] = depth
    return out


def luv_from_rgb(rgb: Any) -> np.ndarray:
    """CIE-Luv of an 8-bit RGB image by OpenCV, float32 (H, W, 3) L u v levels 0..255."""
    arr = check_rgb_image(rgb)
    return cv2.cvtColor(arr, cv2.COLOR_RGB2Luv).astype(np.float32)


@lru_cache(maxsize=16)
def _rays(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> tuple:
    """Read-only float32 normalised ray coordinates ``(col − cx)/fx`` (W,) and ``(row − cy)/fy``
    (H,) of an image size and intrinsics (cached: they depend on nothing else)."""
    xn = (np.arange(width, dtype=np.float32) - np.float32(cx)) / np.float32(fx)
    yn = (np.arange(height, dtype=np.float32) - np.float32(cy)) / np.float32(fy)
    xn.flags.writeable = False
    yn.flags.writeable = False
    return xn, yn


@lru_cache(maxsize=16)
def _grid(fx: float, fy: float, cx: float, cy: float, width: int, height: int, n: int) -> tuple:
    """The decimated grid of block size ``n`` (cached; read-only arrays).

    Returns the rays through the block centres, float32 (wd,) and (hd,); the maps pixel →
    block, uint64 (H,) and (W,) (unsigned: numba then emits no negative-index wraparound in the
    gathers), clamped to the last block; and whether a row / column lies in a whole block, bool
    (H,) and (W,) (False for the last ``H mod n`` rows and ``W mod n`` columns).
    """
    hd, wd = height // n, width // n
    c0 = (n - 1) / 2.0
    xd = ((np.arange(wd, dtype=np.float64) * n + c0 - cx) / fx).astype(np.float32)
    yd = ((np.arange(hd, dtype=np.float64) * n + c0 - cy) / fy).astype(np.float32)
    rows = np.arange(height) // n
    cols = np.arange(width) // n
    rowmap = np.minimum(rows, max(hd - 1, 0)).astype(np.uint64)
    colmap = np.minimum(cols, max(wd - 1, 0)).astype(np.uint64)
    rowin = rows < hd
    colin = cols < wd
    out = (xd, yd, rowmap, colmap, rowin, colin)
    for a in out:
        a.flags.writeable = False
    return out


def _normalised_coords(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    xn, yn = _rays(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
    return xn[None, :], yn[:, None]


def _resolve_config(config: Any) -> ChannelConfig:
    if config is None:
        return ChannelConfig()
    if isinstance(config, ChannelConfig):
        return config
    if isinstance(config, ImagingConfig):
        return config.channels
    imaging = getattr(config, "imaging", None)
    if isinstance(imaging, ImagingConfig):
        return imaging.channels
    raise InputError(
        f"config: expected a ChannelConfig, ImagingConfig or CansConfig, got {type(config).__name__}"
    )


def _check_names(names: Any) -> tuple[str, ...]:
    if isinstance(names, str) or not isinstance(names, Sequence):
        raise InputError(f"names: expected a sequence of channel names, got {names!r}")
    out = tuple(names)
    if not out:
        raise InputError("names: expected at least one channel name, got none")
    unknown = [n for n in out if n not in CHANNEL_NAMES]
    if unknown:
        raise InputError(f"names: unknown channels {unknown}; expected some of {CHANNEL_NAMES}")
    if len(set(out)) != len(out):
        raise InputError(f"names: duplicate entries in {list(out)}")
    return out


def _unpack(frame: Any, need_rgb: bool, need_depth: bool) -> tuple[Any, Any, Intrinsics]:
    if isinstance(frame, RGBDFrame):
        return frame.rgb, frame.depth_m, frame.intrinsics
    if isinstance(frame, Mapping):
        unknown = sorted(set(frame) - {"rgb", "depth_m", "intrinsics"})
        if unknown:
            raise InputError(
                f"frame: unknown keys {unknown}; expected 'rgb', 'depth_m' and 'intrinsics'"
            )
        rgb, depth, intr = frame.get("rgb"), frame.get("depth_m"), frame.get("intrinsics")
    elif isinstance(frame, tuple) and len(frame) == 3:
        rgb, depth, intr = frame
    else:
        raise InputError(
            "frame: expected an RGBDFrame, a mapping with 'rgb', 'depth_m', 'intrinsics' or a "
            f"tuple (rgb, depth_m, intrinsics), got {type(frame).__name__}"
        )
    if not isinstance(intr, Intrinsics):
        raise InputError(f"intrinsics: expected an Intrinsics, got {type(intr).__name__}")
    shape = (intr.height, intr.width)
    if need_rgb and rgb is None:
        raise InputError("rgb: colour channels need an rgb image, got None")
    rgb_out = check_rgb_image(rgb, "rgb", shape) if rgb is not None else None
    if need_depth or depth is not None:
        if depth is None:
            raise InputError("depth_m: geometry channels need a depth image, got None")
        depth = check_depth_image(depth, "depth_m", shape)
    return rgb_out, depth, intr


#: Stack sources of the fill kernel before the GIS planes (its ``pos[0..8]``).
_BASE_SOURCES = ("X", "Y", "Z", "R", "G", "B", "L", "u", "v")


def _depth_valid(depth: np.ndarray, cfg: ChannelConfig, dvalid: np.ndarray) -> None:
    """``dvalid`` = depth > 0 and inside the configured range (in place)."""
    lo, hi = np.float32(cfg.depth_min_m), np.float32(cfg.depth_max_m)
    np.logical_and(depth > 0, (depth >= lo) & (depth <= hi), out=dvalid)


def _gis_grid(
    depth: np.ndarray,
    dvalid: np.ndarray,
    intr: Intrinsics,
    names: list[str],
    cfg: ChannelConfig,
) -> tuple[np.ndarray, np.ndarray, tuple]:
    """GIS metrics of the terrain h = −Z over (X, Y) on the decimated grid, with limits applied.

    With decimation n, each whole n×n block becomes one point: its mean depth (a block with an
    invalid pixel is invalid) on the ray through the block centre, smoothed by the
    mask-normalised Gaussian of ``gis_smoothing_px`` (only valid points contribute; invalid stay
    invalid). Depth edges are tested on the unsmoothed block depths, the limit scaled by n.

    Fills ``dvalid`` (bool (H, W), the depth validity) in the same pass over the depth. Returns
    ``values`` float32 (G, hd, wd) (0 where invalid, limits applied), ``valid`` bool of the same
    shape and the grid maps of :func:`_grid` (rowmap, colmap, rowin, colin).
    """
    n = cfg.gis_decimation
    H, W = depth.shape
    hd, wd = H // n, W // n
    xd, yd, *maps = _grid(intr.fx, intr.fy, intr.cx, intr.cy, W, H, n)
    if hd == 0 or wd == 0:
        # No whole block: every GIS pixel is invalid (rowin or colin is all False). The planes
        # still cover every index the clamped maps give, so the kernels read inside them.
        _depth_valid(depth, cfg, dvalid)
        shape = (len(names), max(hd, 1), max(wd, 1))
        return np.zeros(shape, dtype=np.float32), np.zeros(shape, dtype=np.bool_), tuple(maps)
    vals = np.zeros((len(names), hd, wd), dtype=np.float32)
    oks = np.zeros((len(names), hd, wd), dtype=np.bool_)
    dd = np.empty((hd, wd), dtype=np.float32)
    vd = np.empty((hd, wd), dtype=np.bool_)
    blur = np.empty((hd, wd, 2), dtype=np.float32)
    dmin, dmax = np.float32(cfg.depth_min_m), np.float32(cfg.depth_max_m)
    _k.decimate(depth, dmin, dmax, n, dvalid, dd, vd, blur)
    if cfg.gis_smoothing_px > 0:
        # Both planes (depth · valid, valid) in one call; their ratio is the normalised mean.
        blur = cv2.GaussianBlur(
            blur, (0, 0), cfg.gis_smoothing_px, borderType=cv2.BORDER_REPLICATE
        ).reshape(hd, wd, 2)
    x = np.empty((hd, wd), dtype=np.float32)
    y = np.empty((hd, wd), dtype=np.float32)
    h = np.empty((hd, wd), dtype=np.float32)
    tol = np.empty((hd, wd), dtype=np.float32)
    _k.terrain(blur, vd, dd, xd, yd, np.float32(cfg.gis_max_depth_step * n), x, y, h, tol)
    # The edge test reads the unsmoothed block depth: |(−a) − (−b)| = |a − b|, so dd itself.
    _compute_metrics(x, y, h, vd, dd, tol, cfg.gis_step_px, names, out=(vals, oks))
    for g, name in enumerate(names):
        lim = cfg.limits.get(name)
        if lim is not None:
            _k.apply_limits(vals[g], oks[g], lim.lo, lim.hi, lim.noise)
    return vals, oks, tuple(maps)


def _upsampled_mask(okd: np.ndarray, dvalid: np.ndarray, maps: tuple) -> Callable[[], np.ndarray]:
    def build() -> np.ndarray:
        out = np.empty(dvalid.shape, dtype=np.bool_)
        _k.upsample_mask(okd, dvalid, *maps, out)
        return out

    return build


def compute_channels(
    frame: Any,
    names: Sequence[str] | None = None,
    config: Any = None,
) -> Channels:
    """Compute the named channels of one RGB-D frame.

    Parameters
    ----------
    frame : RGBDFrame or mapping or tuple
        An :class:`~cans.imaging.frames.RGBDFrame`, or ``{"rgb", "depth_m", "intrinsics"}``
        (a mapping) or ``(rgb, depth_m, intrinsics)``: uint8 (H, W, 3) RGB, float (H, W) depth in
        metres (0, NaN, inf = invalid) and :class:`~cans.imaging.frames.Intrinsics` of size
        (W, H). ``rgb`` may be None when no colour channel is asked for, ``depth_m`` when no
        geometry channel is.
    names : sequence of str, optional
        Channel names (some of :data:`~cans.config.imaging.CHANNEL_NAMES`), in the order of the
        stack. Default: all of them (``X Y Z R G B L u v`` and the fourteen GIS metrics).
    config : ChannelConfig or ImagingConfig or CansConfig, optional
        Depth range, GIS stencil and smoothing, channel limits (default: the defaults).

    Returns
    -------
    Channels
        float32 (H, W, C) values, per-channel and joint validity masks.

    Raises
    ------
    InputError
        On unknown or duplicate names, a malformed frame (dtype, shape), or a wrong config type.

    Examples
    --------
    >>> import numpy as np
    >>> from cans.imaging.frames import Intrinsics
    >>> intr = Intrinsics(fx=100.0, fy=100.0, cx=4.0, cy=3.0, width=8, height=6)
    >>> ch = compute_channels(
    ...     (np.zeros((6, 8, 3), np.uint8), np.ones((6, 8), np.float32), intr), ["Z", "R"]
    ... )
    >>> ch.data.shape, float(ch["Z"][0, 0]), bool(ch.valid.all())
    ((6, 8, 2), 1.0, True)
    """
    cfg = _resolve_config(config)
    want = CHANNEL_NAMES if names is None else _check_names(names)
    need_rgb = any(n in COLOUR_CHANNELS for n in want)
    need_depth = any(n in GEOMETRY_CHANNELS for n in want)
    rgb, depth, intr = _unpack(frame, need_rgb, need_depth)
    H, W = intr.height, intr.width
    gis = [n for n in want if n in GIS_METRICS]
    pos = np.full(len(_BASE_SOURCES) + len(gis), -1, dtype=np.int64)
    for c, n in enumerate(want):
        if n in _BASE_SOURCES:
            pos[_BASE_SOURCES.index(n)] = c
    for g, n in enumerate(gis):
        pos[len(_BASE_SOURCES) + g] = want.index(n)

    ones: list[np.ndarray] = []

    def everywhere() -> np.ndarray:
        if not ones:
            ones.append(np.ones((H, W), dtype=np.bool_))
        return ones[0]

    masks: list[Any] = [everywhere] * len(want)
    if need_depth:
        depth = np.ascontiguousarray(depth)
        dvalid = np.empty((H, W), dtype=np.bool_)
        if gis:
            # The depth validity is computed by the decimation kernel, in the same pass.
            gvals, goks, maps = _gis_grid(depth, dvalid, intr, gis, cfg)
        else:
            _depth_valid(depth, cfg, dvalid)
        for c, n in enumerate(want):
            if n in ("X", "Y", "Z"):
                masks[c] = dvalid
    else:
        depth = np.zeros((H, W), dtype=np.float32)
        dvalid = np.zeros((H, W), dtype=np.bool_)
    if gis:
        for g, n in enumerate(gis):
            masks[want.index(n)] = _upsampled_mask(goks[g], dvalid, maps)
    else:
        gvals = np.zeros((0, 1, 1), dtype=np.float32)
        maps = (
            np.zeros(H, dtype=np.uint64),
            np.zeros(W, dtype=np.uint64),
            np.zeros(H, dtype=np.bool_),
            np.zeros(W, dtype=np.bool_),
        )
    if need_rgb:
        rgb = np.ascontiguousarray(rgb)
        luv = rgb
        if any(n in want for n in ("L", "u", "v")):
            luv = cv2.cvtColor(rgb, cv2.COLOR_RGB2Luv)
    else:
        rgb = luv = np.zeros((1, 1, 3), dtype=np.uint8)
    xn, yn = _rays(intr.fx, intr.fy, intr.cx, intr.cy, W, H)
    data = np.empty((H, W, len(want)), dtype=np.float32)
    if len(gis) == 4 and want == _BASE_SOURCES + tuple(gis):
        _k.fill_stack_canonical(data, depth, dvalid, rgb, luv, xn, yn, gvals, *maps)
    else:
        _k.fill_stack(data, pos, depth, dvalid, rgb, luv, xn, yn, gvals, *maps)

    # Limits of the GIS channels were applied on their grid; the others apply here (in place).
    for n, lim in cfg.limits.items():
        if n in want and n not in GIS_METRICS:
            c = want.index(n)
            ok = dvalid if n in ("X", "Y", "Z") else everywhere()
            _k.apply_limits(data[:, :, c], ok, lim.lo, lim.hi, lim.noise)
    return Channels(names=want, data=data, masks=masks)
