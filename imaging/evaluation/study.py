"""The segmentation trade study of thesis section III.C on frames with ground-truth labels.

For every method (``graph``, ``kmeans``, ``watershed``, ``olt``), without and with the four GIS
channels of Table III.4 (slope azimuth divergence, convergence and homogeneity indices and the
surface roughness factor), the whole imaging pipeline runs on the same frames and is scored by
:mod:`cans.imaging.evaluation`: the mean and standard deviation of the time per frame
(Table III.3, Figure III.12; segmentation alone and the whole frame), the likelihood that an
object found once is found again where it qualifies (Table III.4, Figure III.13) and the
whole / partial / none percentages (Table III.5, Figure III.15).

Variants (:func:`study_variants`) change only the segmentation and the GIS channels computed:

- without GIS: ``gis_metrics = []``; graph, k-means and OLT compare the configured
  ``segmentation.channels`` (Table V.1: X Y Z R G B); the watershed floods
  ``segmentation.watershed_channel`` (Z);
- with GIS: the four metrics are computed and appended to the compared channels (weight 1 each,
  sigmoid levels :data:`GIS_SIGMOID_LEVELS` for the graph method); the watershed, a
  one-channel method, floods the slope azimuth convergence index instead.

:data:`GIS_SIGMOID_LEVELS` are this project's choice (the thesis gives none): the noise level is
about the 90th percentile of the 8-neighbour differences of each metric on the synthetic scene
(flat and smoothly curved surfaces) and the saturation level a jump seen only across object
boundaries, in each metric's own units.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cans.config import CansConfig, ImagingConfig, InputError
from cans.config.imaging import SegmentationConfig, SigmoidLevels
from cans.imaging.evaluation import EvaluationSummary, evaluate_result, summarize
from cans.imaging.frames import Intrinsics, RGBDFrame
from cans.imaging.pipeline import imaging_config

__all__ = [
    "GIS_CHANNELS",
    "GIS_SIGMOID_LEVELS",
    "STUDY_METHODS",
    "StudyRow",
    "downscale_frame",
    "run_study",
    "study_variants",
]

#: Segmentation methods of the study, in table order.
STUDY_METHODS = ("graph", "kmeans", "watershed", "olt")

#: The GIS metrics of Table III.4.
GIS_CHANNELS = (
    "slope_azimuth_divergence",
    "slope_azimuth_convergence",
    "slope_azimuth_homogeneity",
    "surface_roughness",
)

#: Sigmoid levels (noise, saturation, range L) of the GIS channels for the graph method.
GIS_SIGMOID_LEVELS = {
    "slope_azimuth_divergence": SigmoidLevels(noise=10.0, saturation=60.0, range_L=100.0),
    "slope_azimuth_convergence": SigmoidLevels(noise=5.0, saturation=30.0, range_L=50.0),
    "slope_azimuth_homogeneity": SigmoidLevels(noise=0.02, saturation=0.2, range_L=0.3),
    "surface_roughness": SigmoidLevels(noise=0.2, saturation=1.0, range_L=1.5),
}


@dataclass(frozen=True)
class StudyRow:
    """The figures of one variant (method, with or without GIS).

    Attributes
    ----------
    method : str
        Segmentation method.
    gis : bool
        The four GIS channels were used.
    frames : int
        Frames processed.
    segment_ms_mean, segment_ms_std : float
        Segmentation time per frame, milliseconds (population standard deviation).
    total_ms_mean, total_ms_std : float
        Whole pipeline time per frame (channels, segmentation, extraction), milliseconds.
    segments_mean : float
        Segments per frame.
    ellipsoids_mean : float
        Ellipsoids (labels of interest passing P1–P9) per frame.
    summary : EvaluationSummary
        Whole / partial / none and repeatability.
    """

    method: str
    gis: bool
    frames: int
    segment_ms_mean: float
    segment_ms_std: float
    total_ms_mean: float
    total_ms_std: float
    segments_mean: float
    ellipsoids_mean: float
    summary: EvaluationSummary

    def as_dict(self) -> dict[str, Any]:
        """Flat record of plain numbers (the CSV columns)."""
        s = self.summary.as_dict()
        return {
            "method": self.method,
            "gis": "GIS" if self.gis else "NO GIS",
            "frames": self.frames,
            "segment_ms_mean": self.segment_ms_mean,
            "segment_ms_std": self.segment_ms_std,
            "total_ms_mean": self.total_ms_mean,
            "total_ms_std": self.total_ms_std,
            "segments_mean": self.segments_mean,
            "ellipsoids_mean": self.ellipsoids_mean,
            "views": s["views"],
            "repeat_pct": s["repeat_pct"],
            "repeat_whole_pct": s["repeat_whole_pct"],
            "whole_pct": s["whole_pct"],
            "partial_pct": s["partial_pct"],
            "none_pct": s["none_pct"],
            "objects_found": s["objects_found"],
            "objects_qualifying": s["objects_qualifying"],
        }


def study_variants(
    config: CansConfig | ImagingConfig | None = None,
    methods: Sequence[str] = STUDY_METHODS,
) -> list[tuple[str, bool, ImagingConfig]]:
    """The (method, gis, imaging config) variants of the study, without GIS first per method.

    Parameters
    ----------
    config : CansConfig or ImagingConfig, optional
        The base settings (every other setting is kept).
    methods : sequence of str
        Some of :data:`STUDY_METHODS`.
    """
    base = imaging_config(config)
    if isinstance(methods, str):
        raise InputError(f"methods: expected a sequence of method names, got {methods!r}")
    unknown = [m for m in methods if m not in STUDY_METHODS]
    if unknown or not methods:
        raise InputError(f"methods: expected some of {list(STUDY_METHODS)}, got {list(methods)}")
    seg = base.segmentation.model_dump()
    plain = [c for c in seg["channels"] if c not in GIS_CHANNELS]
    plain_w = [w for c, w in zip(seg["channels"], seg["weights"], strict=True) if c in plain]
    if not plain:
        raise InputError("segmentation.channels: the study needs at least one non-GIS channel")
    out = []
    for method in methods:
        for gis in (False, True):
            s = dict(seg, method=method, channels=list(plain), weights=list(plain_w))
            if gis:
                s["channels"] = [*plain, *GIS_CHANNELS]
                s["weights"] = [*plain_w, *([1.0] * len(GIS_CHANNELS))]
                sig = dict(s["sigmoid"])
                for name, lv in GIS_SIGMOID_LEVELS.items():
                    sig.setdefault(name, lv.model_dump())
                s["sigmoid"] = sig
                if method == "watershed":
                    s["watershed_channel"] = "slope_azimuth_convergence"
            dump = base.model_dump()
            dump["segmentation"] = SegmentationConfig(**s).model_dump()
            dump["gis_metrics"] = list(GIS_CHANNELS) if gis else []
            out.append((method, gis, ImagingConfig(**dump)))
    return out


def downscale_frame(frame: RGBDFrame, factor: int) -> RGBDFrame:
    """Keep every ``factor``-th row and column of a frame (images, labels and intrinsics).

    Pixel ``(r, c)`` of the result is pixel ``(factor r, factor c)`` of the input, so the
    intrinsics become ``fx/factor, fy/factor, cx/factor, cy/factor`` exactly. Depth, colour and
    ground-truth labels are sampled, never averaged (no mixed labels, no invented depth).
    """
    if not isinstance(frame, RGBDFrame):
        raise InputError(f"frame: expected an RGBDFrame, got {type(frame).__name__}")
    if isinstance(factor, bool) or not isinstance(factor, int | np.integer) or factor < 1:
        raise InputError(f"factor: expected a positive integer, got {factor!r}")
    n = int(factor)
    if n == 1:
        return frame
    i = frame.intrinsics
    rgb = np.ascontiguousarray(frame.rgb[::n, ::n])
    intr = Intrinsics(
        fx=i.fx / n,
        fy=i.fy / n,
        cx=i.cx / n,
        cy=i.cy / n,
        width=rgb.shape[1],
        height=rgb.shape[0],
        depth_scale=i.depth_scale,
        distortion=i.distortion,
    )
    lab = None if frame.labels_gt is None else np.ascontiguousarray(frame.labels_gt[::n, ::n])
    return RGBDFrame(
        index=frame.index,
        stamp_s=frame.stamp_s,
        rgb=rgb,
        depth_m=np.ascontiguousarray(frame.depth_m[::n, ::n]),
        intrinsics=intr,
        T_world_camera_gt=frame.T_world_camera_gt,
        imu=frame.imu,
        labels_gt=lab,
    )


def run_study(
    frames: Iterable[RGBDFrame],
    *,
    objects: Any = None,
    config: CansConfig | ImagingConfig | None = None,
    methods: Sequence[str] = STUDY_METHODS,
    progress: Callable[[str, bool, int], None] | None = None,
) -> list[StudyRow]:
    """Run every variant of :func:`study_variants` on the same frames and score it.

    Parameters
    ----------
    frames : iterable of RGBDFrame
        Frames carrying ``labels_gt`` (read once and kept in memory).
    objects : sequence of SceneObject or dicts, optional
        Ground-truth object geometry (world frame) for the *inside* test; the frames then need
        ``T_world_camera_gt``. Without it the projected centroid's label decides.
    config : CansConfig or ImagingConfig, optional
        Base settings (predicates, extraction, channels, segmentation parameters).
    methods : sequence of str
        Methods to compare.
    progress : callable, optional
        Called as ``progress(method, gis, frame_number)`` after every frame.

    Returns
    -------
    list of StudyRow
        One per variant, in :func:`study_variants` order.

    Raises
    ------
    InputError
        No frames, or a frame without ground-truth labels.
    """
    from cans.imaging.pipeline import ImagingPipeline

    frs = list(frames)
    if not frs:
        raise InputError("frames: expected at least one frame, got none")
    for f in frs:
        if not isinstance(f, RGBDFrame):
            raise InputError(f"frames: expected RGBDFrame records, got {type(f).__name__}")
        if f.labels_gt is None:
            raise InputError(
                f"frame {f.index}: has no ground-truth labels; the study needs a source with "
                "labels (e.g. synthetic[:SEED])"
            )
    rows = []
    for method, gis, icfg in study_variants(config, methods):
        pipe = ImagingPipeline(icfg)
        pipe.process(downscale_frame(frs[0], 4))  # warm-up (compilation), not timed
        seg_ms, tot_ms, nseg, nell, evals = [], [], [], [], []
        for k, f in enumerate(frs):
            res = pipe.process(f)
            seg_ms.append(res.timings_ms["segment"])
            tot_ms.append(res.timings_ms["total"])
            nseg.append(int(res.labels.max()) + 1)
            nell.append(sum(x.kind == "ellipsoid" for x in res.features))
            evals.append(evaluate_result(f, res.labels, res.features, objects=objects, config=icfg))
            if progress is not None:
                progress(method, gis, k + 1)
        rows.append(
            StudyRow(
                method=method,
                gis=gis,
                frames=len(frs),
                segment_ms_mean=float(np.mean(seg_ms)),
                segment_ms_std=float(np.std(seg_ms)),
                total_ms_mean=float(np.mean(tot_ms)),
                total_ms_std=float(np.std(tot_ms)),
                segments_mean=float(np.mean(nseg)),
                ellipsoids_mean=float(np.mean(nell)),
                summary=summarize(evals),
            )
        )
    return rows
