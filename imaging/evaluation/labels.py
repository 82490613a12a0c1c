"""Evaluation of the imaging module against ground-truth object labels (thesis section III.C).

The thesis's trade study (III.C.2–III.C.4) measures *repeatable* labels of interest (an object
extracted once is extracted again in the following frames, Table III.4) and *whole* labels of
interest (an extracted region encompasses a whole predefined object rather than a part of it,
Table III.5). With the synthetic source's per-pixel ground truth (``labels_gt``) both become
exact counts:

Object view
    One ground-truth object in one frame. Its *true segment* is every pixel whose ``labels_gt``
    is the object's id (valid depth or not), its *valid pixels* those of them with valid depth.
Qualifies
    The true segment passes predicates P1–P5 (eqs. 3.1–3.5, :func:`classify_regions`): the view
    is one the pipeline is meant to turn into a label of interest.
Inside
    An ellipsoid's centroid lies inside the object: with the object geometry
    (:class:`~cans.imaging.sources.synthetic.SceneObject` and the frame's ground-truth pose), the
    centroid mapped to the world lies in the object grown by ``margin_m`` (sensor noise moves
    surface points by millimetres; the trimmed mean of the points of a convex surface lies inside
    the convex body); without it, the ground-truth label at the pixel the centroid projects to is
    the object's id.
Coverage
    Of the object's valid pixels, the fraction that carry the ellipsoid's segment label.
Outcome (Table III.5)
    ``whole``: some ellipsoid is inside and covers at least ``min_coverage`` (70 %) of the
    object; ``partial``: some ellipsoid is inside but none covers enough; ``none``: no ellipsoid
    is inside (the object was missed, or only merged into a region centred elsewhere).
Found
    The outcome is ``whole`` or ``partial`` (the object was extracted, III.C.3.b).
Repeatability (Table III.4)
    For every object found in at least one frame where it qualifies, the fraction of the frames
    where it qualifies in which it is found; :attr:`EvaluationSummary.repeat` is the mean over
    those objects (the thesis's "likelihood of repeated object"), ``repeat_whole`` the same with
    found meaning ``whole``.

Every function here is pure: arrays and records in, records out.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from cans.config.errors import InputError
from cans.config.imaging import ImagingConfig, PredicateConfig
from cans.config.validation import check_array
from cans.imaging.extraction import classify_regions, region_stats
from cans.imaging.features import Feature
from cans.imaging.frames import Intrinsics, RGBDFrame, check_pose

__all__ = [
    "EvaluationSummary",
    "FrameEvaluation",
    "ObjectView",
    "Outcome",
    "evaluate_frame",
    "evaluate_result",
    "summarize",
]

Outcome = Literal["whole", "partial", "none"]


@dataclass(frozen=True)
class ObjectView:
    """One ground-truth object seen in one frame.

    Attributes
    ----------
    object_id : int
        The object's id (its value in ``labels_gt``).
    n_pixels : int
        Pixels of the true segment (valid depth or not).
    n_valid : int
        Of those, pixels with valid depth.
    qualifies : bool
        The true segment passes P1–P5.
    outcome : {"whole", "partial", "none"}
        See the module docstring.
    coverage : float
        Largest coverage (0..1) of the object's valid pixels by an ellipsoid inside it; 0 if none.
    n_inside : int
        Ellipsoids whose centroid lies inside the object (more than one: a fragmented object).
    feature_label : int
        Segment label of the ellipsoid that gave ``coverage``, -1 if none.
    """

    object_id: int
    n_pixels: int
    n_valid: int
    qualifies: bool
    outcome: Outcome
    coverage: float
    n_inside: int
    feature_label: int

    @property
    def found(self) -> bool:
        """The object was extracted (``whole`` or ``partial``)."""
        return self.outcome != "none"


@dataclass(frozen=True)
class FrameEvaluation:
    """The object views of one frame.

    Attributes
    ----------
    index : int
        Frame index.
    views : tuple of ObjectView
        One per object present in ``labels_gt``, by increasing id.
    n_ellipsoids : int
        Ellipsoids the pipeline returned.
    n_unmatched : int
        Ellipsoids inside no object (background regions such as the table or walls).
    """

    index: int
    views: tuple[ObjectView, ...]
    n_ellipsoids: int = 0
    n_unmatched: int = 0

    @property
    def qualifying(self) -> tuple[ObjectView, ...]:
        """The views that pass P1–P5 on their true pixels."""
        return tuple(v for v in self.views if v.qualifies)

    def counts(self) -> dict[str, int]:
        """``{"whole", "partial", "none"}`` counts over the qualifying views."""
        out = {"whole": 0, "partial": 0, "none": 0}
        for v in self.qualifying:
            out[v.outcome] += 1
        return out


@dataclass(frozen=True)
class EvaluationSummary:
    """Whole/partial/none fractions and repeatability over a sequence of frames.

    Attributes
    ----------
    frames : int
        Frames evaluated.
    views : int
        Qualifying object views (over all frames).
    whole, partial, none : int
        Qualifying views by outcome.
    repeat : float
        Mean over objects found at least once of (frames found / frames qualifying), 0..1; NaN
        when no object was found.
    repeat_whole : float
        The same with found meaning ``whole``; NaN when no view was whole.
    objects_qualifying : int
        Objects that qualify in at least one frame.
    objects_found : int
        Of those, objects found in at least one frame where they qualify.
    per_object : dict
        ``{id: (frames qualifying, frames found, frames whole)}``.
    ellipsoids : int
        Ellipsoids returned over all frames.
    unmatched : int
        Of those, ellipsoids inside no object.
    """

    frames: int
    views: int
    whole: int
    partial: int
    none: int
    repeat: float
    repeat_whole: float
    objects_qualifying: int
    objects_found: int
    per_object: dict[int, tuple[int, int, int]] = field(default_factory=dict)
    ellipsoids: int = 0
    unmatched: int = 0

    def _pct(self, n: int) -> float:
        return 100.0 * n / self.views if self.views else float("nan")

    @property
    def whole_pct(self) -> float:
        """Whole qualifying views, percent (NaN without qualifying views)."""
        return self._pct(self.whole)

    @property
    def partial_pct(self) -> float:
        """Partial qualifying views, percent."""
        return self._pct(self.partial)

    @property
    def none_pct(self) -> float:
        """Qualifying views with no ellipsoid inside, percent."""
        return self._pct(self.none)

    def as_dict(self) -> dict[str, Any]:
        """Plain numbers (percentages and repeat likelihoods in percent)."""
        return {
            "frames": self.frames,
            "views": self.views,
            "whole_pct": self.whole_pct,
            "partial_pct": self.partial_pct,
            "none_pct": self.none_pct,
            "repeat_pct": 100.0 * self.repeat,
            "repeat_whole_pct": 100.0 * self.repeat_whole,
            "objects_qualifying": self.objects_qualifying,
            "objects_found": self.objects_found,
            "ellipsoids": self.ellipsoids,
            "unmatched": self.unmatched,
        }


def _object_map(objects: Any) -> dict[int, Any]:
    from cans.imaging.sources.synthetic import SceneObject

    if isinstance(objects, Mapping):
        items = list(objects.values())
    else:
        items = list(objects)
    out: dict[int, Any] = {}
    for o in items:
        if isinstance(o, Mapping):
            try:
                o = SceneObject(**o)
            except TypeError as exc:
                raise InputError(f"objects: not a SceneObject description: {exc}") from None
        if not isinstance(o, SceneObject):
            raise InputError(
                f"objects: expected SceneObject records or their dicts, got {type(o).__name__}"
            )
        out[o.id] = o
    return out


def evaluate_frame(
    labels_gt: np.ndarray,
    valid: np.ndarray,
    points_m: np.ndarray,
    labels: np.ndarray,
    features: Sequence[Feature],
    *,
    predicates: PredicateConfig | None = None,
    objects: Any = None,
    T_world_camera: np.ndarray | None = None,
    intrinsics: Intrinsics | None = None,
    min_coverage: float = 0.7,
    margin_m: float = 0.01,
    index: int = 0,
) -> FrameEvaluation:
    """Score one frame's ellipsoids against its ground-truth labels (module docstring).

    Parameters
    ----------
    labels_gt : numpy.ndarray
        int (H, W) ground-truth object id per pixel, -1 = background.
    valid : numpy.ndarray
        bool (H, W) valid-depth mask.
    points_m : numpy.ndarray
        (H, W, 3) X Y Z, camera optical frame, metres (ignored where not valid).
    labels : numpy.ndarray
        int (H, W) the pipeline's segment labels, -1 = unlabelled.
    features : sequence of Feature
        The pipeline's features (camera frame); only ellipsoids are scored, by their ``label``.
    predicates : PredicateConfig, optional
        P1–P5 thresholds applied to the true segments (Table V.1 defaults).
    objects : sequence of SceneObject or of their dicts, optional
        Object geometry (world frame) for the *inside* test; needs ``T_world_camera``.
    T_world_camera : numpy.ndarray, optional
        (4, 4) ground-truth pose of the camera optical frame.
    intrinsics : Intrinsics, optional
        Used for the *inside* test by projection when ``objects`` is not given.
    min_coverage : float
        Coverage of a whole feature, 0..1 (0.7).
    margin_m : float
        Growth of the objects for the *inside* test, metres (≥ 0).
    index : int
        Frame index recorded in the result.

    Returns
    -------
    FrameEvaluation
    """
    gt = np.asarray(labels_gt)
    if gt.ndim != 2 or gt.dtype.kind not in "iu":
        raise InputError(f"labels_gt: expected a 2-D integer map, got {gt.dtype} {gt.shape}")
    shape = gt.shape
    gt = gt.astype(np.int64)
    lab = np.asarray(labels)
    if lab.shape != shape or lab.dtype.kind not in "iu":
        raise InputError(
            f"labels: expected an integer map of shape {shape}, got {lab.dtype} {lab.shape}"
        )
    lab = lab.astype(np.int64)
    val = np.asarray(valid)
    if val.dtype != bool or val.shape != shape:
        raise InputError(f"valid: expected a bool {shape} mask, got {val.dtype} {val.shape}")
    pts = check_array(points_m, "points_m", shape=(shape[0], shape[1], 3))
    if not 0.0 < float(min_coverage) <= 1.0:
        raise InputError(f"min_coverage: expected a fraction in (0, 1], got {min_coverage!r}")
    if not (np.isfinite(margin_m) and margin_m >= 0):
        raise InputError(f"margin_m: expected a distance >= 0 in metres, got {margin_m!r}")
    feats = list(features)
    for f in feats:
        if not isinstance(f, Feature):
            raise InputError(f"features: expected Feature records, got {type(f).__name__}")
    pcfg = predicates or PredicateConfig()
    obj_map: dict[int, Any] | None = None
    T = None
    if objects is not None:
        obj_map = _object_map(objects)
        if T_world_camera is None:
            raise InputError("T_world_camera: needed with objects (to map centroids to the world)")
        T = check_pose(T_world_camera)
    elif not isinstance(intrinsics, Intrinsics):
        raise InputError("intrinsics: needed (an Intrinsics) when objects are not given")

    # True segments and their predicates.
    pts_clean = np.where(val[:, :, None] & np.isfinite(pts), pts, 0.0)
    stats = region_stats(gt, val, pts_clean)
    qual = classify_regions(stats, pcfg)
    ids = [i for i in range(len(stats.n_pixels)) if stats.n_pixels[i] > 0]

    # Object-by-segment contingency of valid pixels.
    both = val & (gt >= 0) & (lab >= 0)
    n_lab = int(lab.max()) + 1 if lab.size and lab.max() >= 0 else 1
    keys, counts = np.unique(gt[both] * n_lab + lab[both], return_counts=True)
    overlap = {(int(k) // n_lab, int(k) % n_lab): int(c) for k, c in zip(keys, counts, strict=True)}

    ellipsoids = [f for f in feats if f.kind == "ellipsoid"]
    inside_of: list[int] = []  # object id each ellipsoid lies inside, -1 none
    for f in ellipsoids:
        inside_of.append(_inside_object(f.centroid_m, gt, obj_map, T, intrinsics, margin_m))

    views = []
    for oid in ids:
        n_valid = int(stats.n_valid[oid])
        best_cov, best_label, n_in = 0.0, -1, 0
        for f, o in zip(ellipsoids, inside_of, strict=True):
            if o != oid:
                continue
            n_in += 1
            cov = overlap.get((oid, f.label), 0) / n_valid if n_valid and f.label >= 0 else 0.0
            if cov > best_cov or best_label < 0:
                best_cov, best_label = cov, int(f.label)
        if n_in == 0:
            outcome: Outcome = "none"
        elif best_cov >= min_coverage:
            outcome = "whole"
        else:
            outcome = "partial"
        views.append(
            ObjectView(
                object_id=int(oid),
                n_pixels=int(stats.n_pixels[oid]),
                n_valid=n_valid,
                qualifies=bool(qual[oid]),
                outcome=outcome,
                coverage=float(best_cov),
                n_inside=n_in,
                feature_label=best_label,
            )
        )
    return FrameEvaluation(
        index=int(index),
        views=tuple(views),
        n_ellipsoids=len(ellipsoids),
        n_unmatched=sum(1 for o in inside_of if o < 0),
    )


def _inside_object(
    centroid: np.ndarray,
    gt: np.ndarray,
    obj_map: dict[int, Any] | None,
    T: np.ndarray | None,
    intr: Intrinsics | None,
    margin_m: float,
) -> int:
    """Id of the object the camera-frame ``centroid`` lies inside, -1 for none."""
    c = np.asarray(centroid, dtype=np.float64)
    if obj_map is not None and T is not None:
        pw = (T[:3, :3] @ c + T[:3, 3])[None, :]
        for oid, obj in obj_map.items():
            if obj.contains(pw, margin_m)[0]:
                return int(oid)
        return -1
    if intr is None or c[2] <= 0:
        return -1
    u = int(np.rint(intr.fx * c[0] / c[2] + intr.cx))
    v = int(np.rint(intr.fy * c[1] / c[2] + intr.cy))
    if not (0 <= v < gt.shape[0] and 0 <= u < gt.shape[1]):
        return -1
    return int(gt[v, u]) if gt[v, u] >= 0 else -1


def evaluate_result(
    frame: RGBDFrame,
    labels: np.ndarray,
    features: Sequence[Feature],
    *,
    objects: Any = None,
    config: ImagingConfig | None = None,
    min_coverage: float = 0.7,
    margin_m: float = 0.01,
) -> FrameEvaluation:
    """Score the pipeline's output for ``frame`` (which must carry ``labels_gt``).

    Valid pixels and points are computed from the frame as the pipeline does (depth > 0 within
    ``config.channels`` depth range). With ``objects`` the *inside* test uses the object
    geometry and ``frame.T_world_camera_gt``; otherwise the ground-truth label at the
    projected centroid.
    """
    from cans.imaging.channels import points_from_depth

    if not isinstance(frame, RGBDFrame):
        raise InputError(f"frame: expected an RGBDFrame, got {type(frame).__name__}")
    if frame.labels_gt is None:
        raise InputError(f"frame {frame.index}: has no ground-truth labels (labels_gt is None)")
    cfg = config or ImagingConfig()
    if not isinstance(cfg, ImagingConfig):
        raise InputError(f"config: expected an ImagingConfig, got {type(cfg).__name__}")
    ch = cfg.channels
    d = frame.depth_m
    valid = (d > 0) & (d >= ch.depth_min_m) & (d <= ch.depth_max_m)
    pts = points_from_depth(np.where(valid, d, np.float32(0.0)), frame.intrinsics)
    T = frame.T_world_camera_gt if objects is not None else None
    if objects is not None and T is None:
        raise InputError(f"frame {frame.index}: objects given but no ground-truth pose")
    return evaluate_frame(
        frame.labels_gt,
        valid,
        pts,
        labels,
        features,
        predicates=cfg.predicates,
        objects=objects,
        T_world_camera=T,
        intrinsics=frame.intrinsics,
        min_coverage=min_coverage,
        margin_m=margin_m,
        index=frame.index,
    )


def summarize(evaluations: Iterable[FrameEvaluation]) -> EvaluationSummary:
    """Pool the frame evaluations of a sequence (module docstring for the definitions)."""
    evals = list(evaluations)
    for e in evals:
        if not isinstance(e, FrameEvaluation):
            raise InputError(
                f"evaluations: expected FrameEvaluation records, got {type(e).__name__}"
            )
    counts = {"whole": 0, "partial": 0, "none": 0}
    per: dict[int, list[int]] = {}
    for e in evals:
        for v in e.qualifying:
            counts[v.outcome] += 1
            row = per.setdefault(v.object_id, [0, 0, 0])
            row[0] += 1
            row[1] += int(v.found)
            row[2] += int(v.outcome == "whole")
    found = [r[1] / r[0] for r in per.values() if r[1] > 0]
    whole = [r[2] / r[0] for r in per.values() if r[2] > 0]
    return EvaluationSummary(
        frames=len(evals),
        views=sum(counts.values()),
        whole=counts["whole"],
        partial=counts["partial"],
        none=counts["none"],
        repeat=float(np.mean(found)) if found else float("nan"),
        repeat_whole=float(np.mean(whole)) if whole else float("nan"),
        objects_qualifying=len(per),
        objects_found=len(found),
        per_object={k: (v[0], v[1], v[2]) for k, v in sorted(per.items())},
        ellipsoids=sum(e.n_ellipsoids for e in evals),
        unmatched=sum(e.n_unmatched for e in evals),
    )
