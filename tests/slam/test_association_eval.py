"""Association scoring against the synthetic labels (a few frames: the harness, not the figures)."""

from __future__ import annotations

import math

import pytest

from cans.config import CansConfig, InputError
from cans.slam.association_eval import evaluate_association

BASE = ["x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw", "R", "G", "B", "L", "u", "v"]


def test_scores_of_two_metric_sets_on_the_same_features():
    cfg = CansConfig()
    gis = list(cfg.imaging.gis_metrics)
    r = evaluate_association(0, {"a": BASE, "b": BASE + gis}, frames=6, step=2, config=cfg)
    for s in r.values():
        assert s["scored"] > 10 and s["matches"] <= s["scored"]
        assert 0.0 <= s["precision"] <= 1.0 and 0.0 <= s["recall"] <= 1.0
        assert s["matches"] == s["wrong"] + round(s["precision"] * s["matches"])
        assert math.isfinite(s["features_per_object"]) and s["map_ellipsoids"] > 0
    # the thesis's GIS uncertainty (130) leaves association as without the GIS metrics
    assert r["a"] == r["b"]


def test_metric_sets_need_the_geometry():
    with pytest.raises(InputError, match="expected all of"):
        evaluate_association(0, {"bad": ["x", "y", "z"]}, frames=1)
