"""Evaluation of the imaging module against ground-truth labels, and the segmentation study.

:mod:`~cans.imaging.evaluation.labels` scores a frame's features against its object labels
(thesis section III.C: whole, partial, none); :mod:`~cans.imaging.evaluation.study` runs the
segmentation trade study of Tables III.3–III.5 on top of it.
"""

from cans.imaging.evaluation.labels import (
    EvaluationSummary,
    FrameEvaluation,
    ObjectView,
    Outcome,
    evaluate_frame,
    evaluate_result,
    summarize,
)

__all__ = [
    "EvaluationSummary",
    "FrameEvaluation",
    "ObjectView",
    "Outcome",
    "evaluate_frame",
    "evaluate_result",
    "summarize",
]
