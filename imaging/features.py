"""Feature records: what the imaging pipeline hands to matching, the map and the planner."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from cans.config.errors import InputError
from cans.config.validation import check_array

__all__ = ["FEATURE_KINDS", "Feature", "FeatureKind"]

FeatureKind = Literal["ellipsoid", "prism", "area"]
#: Every feature kind: ellipsoids (labels of interest), prisms (patches, the planner's
#: obstacles) and areas of interest (classified surface regions, :mod:`cans.imaging.areas`).
FEATURE_KINDS: tuple[str, ...] = ("ellipsoid", "prism", "area")


@dataclass(frozen=True)
class Feature:
    """One observed feature in the camera optical frame (or, once globalised, the world frame).

    Attributes
    ----------
    kind : {"ellipsoid", "prism", "area"}
        Ellipsoid for labels of interest; prism (oriented box) for patches; area for an area
        of interest (a surface region: half extents ``a >= b`` in its plane, ``c`` its half
        thickness, the third axis its normal; its class code is ``means["area_class"]`` once
        classified in the world frame, :func:`cans.imaging.areas.classify_areas`).
    centroid_m : numpy.ndarray
        (3,) centroid, metres.
    axes_m : numpy.ndarray
        (3,) semi-axis magnitudes (ellipsoid) or half extents (prism), metres, ordered as the
        primary, secondary and tertiary axes.
    quat_xyzw : numpy.ndarray
        (4,) unit quaternion, scalar last: the rotation whose matrix has the primary, secondary
        and tertiary axis directions as columns (a right-handed set), in the same frame as
        ``centroid_m``.
    means : dict of str to float
        Mean of every channel over the feature's valid pixels (``R G B L u v`` and GIS names).
    spreads : dict of str to float
        Standard deviation of the same channels.
    sigmas : dict of str to float
        Uncertainty (one standard deviation) of every store metric (``x y z a b c qx qy qz qw``
        and the channel means), in that metric's units.
    n_pixels : int
        Pixels of the segment.
    n_invalid : int
        Pixels of the segment without valid depth.
    label : int
        Segment label in the frame's label map (-1 when not from a label map).
    """

    kind: FeatureKind
    centroid_m: np.ndarray
    axes_m: np.ndarray
    quat_xyzw: np.ndarray
    means: dict[str, float] = field(default_factory=dict)
    spreads: dict[str, float] = field(default_factory=dict)
    sigmas: dict[str, float] = field(default_factory=dict)
    n_pixels: int = 0
    n_invalid: int = 0
    label: int = -1

    def __post_init__(self) -> None:
        if self.kind not in FEATURE_KINDS:
            raise InputError(
                f"Feature.kind: expected one of {', '.join(FEATURE_KINDS)}, got {self.kind!r}"
            )
        c = check_array(self.centroid_m, "Feature.centroid_m", shape=(3,), finite=True)
        a = check_array(self.axes_m, "Feature.axes_m", shape=(3,), finite=True)
        if (a < 0).any():
            raise InputError(f"Feature.axes_m: expected non-negative magnitudes, got {a.tolist()}")
        q = check_array(self.quat_xyzw, "Feature.quat_xyzw", shape=(4,), finite=True)
        n = float(np.linalg.norm(q))
        if not 0.99 < n < 1.01:
            raise InputError(f"Feature.quat_xyzw: expected a unit quaternion, got norm {n:.4f}")
        object.__setattr__(self, "centroid_m", c)
        object.__setattr__(self, "axes_m", a)
        object.__setattr__(self, "quat_xyzw", q / n)

    def metric_values(self, names: list[str] | tuple[str, ...]) -> np.ndarray:
        """Return the store metrics ``names`` of this feature as a float64 (m,) array.

        ``x y z`` are the centroid, ``a b c`` the axes, ``qx qy qz qw`` the quaternion, any other
        name a channel mean; a channel the feature lacks is NaN. ``area_class`` is -1 for an
        ellipsoid or a prism (no class).
        """
        fixed = {
            "x": self.centroid_m[0],
            "y": self.centroid_m[1],
            "z": self.centroid_m[2],
            "a": self.axes_m[0],
            "b": self.axes_m[1],
            "c": self.axes_m[2],
            "qx": self.quat_xyzw[0],
            "qy": self.quat_xyzw[1],
            "qz": self.quat_xyzw[2],
            "qw": self.quat_xyzw[3],
        }
        if self.kind != "area":
            fixed["area_class"] = -1.0
        return np.array([fixed.get(n, self.means.get(n, np.nan)) for n in names], dtype=np.float64)


def _feature_unchecked(
    kind: FeatureKind,
    centroid_m: np.ndarray,
    axes_m: np.ndarray,
    quat_xyzw: np.ndarray,
    means: dict[str, float],
    spreads: dict[str, float],
    sigmas: dict[str, float],
    n_pixels: int,
    n_invalid: int,
    label: int,
) -> Feature:
    """A :class:`Feature` built without ``__post_init__``'s checks (private fast path).

    For producers that have already checked, for all their features at once, what
    ``__post_init__`` checks one by one: ``kind`` valid, float64 (3,) finite centroid and
    non-negative axes, float64 (4,) finite unit quaternion. It skips the per-feature checks of
    the checked constructor, which matter at tens of features per frame.
    """
    f = object.__new__(Feature)
    f.__dict__.update(
        kind=kind,
        centroid_m=centroid_m,
        axes_m=axes_m,
        quat_xyzw=quat_xyzw,
        means=means,
        spreads=spreads,
        sigmas=sigmas,
        n_pixels=n_pixels,
        n_invalid=n_invalid,
        label=label,
    )
    return f
