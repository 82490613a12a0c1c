"""The image-processing module (thesis Fig. III.1): frame → channels → segments → features.

:class:`ImagingPipeline` runs, for one :class:`~cans.imaging.frames.RGBDFrame`:

1. channels (:func:`cans.imaging.channels.compute_channels`): ``X Y Z``, the segmentation
   channels, the colour channels ``R G B L u v`` and the configured GIS metrics;
2. segmentation (:func:`cans.imaging.segmentation.segment`) on the depth-valid pixels, then,
   with ``merge.enabled``, :func:`cans.imaging.merge.merge_by_chromaticity` (timed with it);
3. invalid-depth pixels near a segment (``invalid_radius_px``) are counted to it, so that
   predicate P3 sees how much of the segment's area lacks depth;
4. predicates P1–P5, ellipsoid extraction and P6–P9, prisms for the patches
   (:func:`cans.imaging.extraction.extract_features`);
5. with ``areas.enabled``, the areas of interest (:func:`cans.imaging.areas.extract_areas`:
   regions of one surface on a block grid of the points, with their GIS means; classified
   later, in the world frame).

Features are in the camera optical frame, carrying the mean and spread of every non-geometry
channel. Stage times are measured with ``time.perf_counter`` and returned in milliseconds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cans.config import CansConfig, ImagingConfig, InputError
from cans.config.metrics import COLOUR
from cans.imaging._extraction_kernels import count_nearby_invalid
from cans.imaging.areas import extract_areas
from cans.imaging.channels import compute_channels
from cans.imaging.extraction import extract_features
from cans.imaging.features import Feature
from cans.imaging.frames import RGBDFrame
from cans.imaging.merge import merge_by_chromaticity
from cans.imaging.segmentation import segment

__all__ = ["ImagingPipeline", "ImagingResult", "imaging_config"]

_COLOUR = COLOUR
_XYZ = ("X", "Y", "Z")


@dataclass(frozen=True)
class ImagingResult:
    """The outcome of one frame.

    Attributes
    ----------
    features : list of Feature
        Ellipsoids, prisms, then areas, camera optical frame.
    labels : numpy.ndarray
        int32 (H, W) segment labels, -1 = unlabelled.
    timings_ms : dict of str to float
        ``channels``, ``segment``, ``extract``, ``areas`` and ``total``, milliseconds.
    """

    features: list[Feature]
    labels: np.ndarray
    timings_ms: dict[str, float]


def imaging_config(config: CansConfig | ImagingConfig | None) -> ImagingConfig:
    """The imaging section of ``config`` (defaults for None); :class:`InputError` otherwise."""
    if config is None:
        return ImagingConfig()
    if isinstance(config, CansConfig):
        return config.imaging
    if isinstance(config, ImagingConfig):
        return config
    raise InputError(f"config: expected CansConfig or ImagingConfig, got {type(config).__name__}")


def _count_nearby_invalid(labels: np.ndarray, valid: np.ndarray, radius: int) -> np.ndarray:
    """Labels with invalid pixels within ``radius`` of a segment given that segment's label.

    An invalid unlabelled pixel takes the largest label in the (2 radius + 1)² window around it
    (a grey dilation of the label map), in one compiled pass.
    """
    if radius <= 0 or valid.all():
        return labels
    return count_nearby_invalid(
        np.ascontiguousarray(labels), np.ascontiguousarray(valid), int(radius)
    )


def _channel_block(data: np.ndarray, idx: list[int]) -> np.ndarray:
    """Channels ``idx`` of an (H, W, C) stack: a view when they are consecutive, else a copy."""
    if idx and idx == list(range(idx[0], idx[0] + len(idx))):
        return data[:, :, idx[0] : idx[0] + len(idx)]
    return data[:, :, idx]


class ImagingPipeline:
    """Frame → features, with the settings of ``config.imaging`` (thesis Table V.1 defaults).

    Parameters
    ----------
    config : CansConfig or ImagingConfig, optional
    patches : bool
        Also return prisms for the segments that fail P1–P5 (the planner's obstacles).
    """

    def __init__(self, config: CansConfig | ImagingConfig | None = None, *, patches: bool = True):
        self.config = imaging_config(config)
        self.patches = bool(patches)
        seg = self.config.segmentation
        names: list[str] = list(_XYZ)
        for n in [*seg.channels, seg.watershed_channel, *_COLOUR, *self.config.gis_metrics]:
            if n not in names:
                names.append(n)
        self.channel_names = tuple(names)
        self.feature_channels = tuple(n for n in names if n not in _XYZ)

    def process(self, frame: RGBDFrame) -> ImagingResult:
        """Run the module on one frame (see the module docstring)."""
        if not isinstance(frame, RGBDFrame):
            raise InputError(f"frame: expected an RGBDFrame, got {type(frame).__name__}")
        t0 = time.perf_counter()
        ch = compute_channels(frame, self.channel_names, self.config.channels)
        xyz_valid = ch.mask("Z")
        t1 = time.perf_counter()
        labels = segment(ch.data, xyz_valid, self.config.segmentation, channel_names=ch.names)
        mc = self.config.merge
        if mc.enabled:
            labels = merge_by_chromaticity(
                labels,
                frame.rgb,
                frame.depth_m,
                max_chroma_distance=mc.max_chroma_distance,
                max_depth_step_m=mc.max_depth_step_m,
                min_contact=mc.min_contact,
                min_level=mc.min_level,
            )
        t2 = time.perf_counter()
        counted = _count_nearby_invalid(labels, xyz_valid, self.config.extraction.invalid_radius_px)
        pts = _channel_block(ch.data, [ch.index(n) for n in _XYZ])
        feat_idx = [ch.index(n) for n in self.feature_channels]
        features = extract_features(
            counted,
            xyz_valid,
            pts,
            _channel_block(ch.data, feat_idx),
            self.feature_channels,
            predicates=self.config.predicates,
            extraction=self.config.extraction,
            patches=self.patches,
        )
        t3 = time.perf_counter()
        ac = self.config.areas
        if ac.enabled:
            features = features + extract_areas(
                ch, self.feature_channels, ac, focal_px=float(frame.intrinsics.fx)
            )
        t4 = time.perf_counter()
        ms = {
            "channels": (t1 - t0) * 1e3,
            "segment": (t2 - t1) * 1e3,
            "extract": (t3 - t2) * 1e3,
            "areas": (t4 - t3) * 1e3,
            "total": (t4 - t0) * 1e3,
        }
        return ImagingResult(features=features, labels=labels, timings_ms=ms)
