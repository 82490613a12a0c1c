"""cans.imaging.evaluation.study: variants, frame downscaling and one tiny run."""

from __future__ import annotations

import numpy as np
import pytest

from cans.config import ImagingConfig, InputError
from cans.config.imaging import PredicateConfig
from cans.imaging.channels import points_from_depth
from cans.imaging.evaluation.study import GIS_CHANNELS, downscale_frame, run_study, study_variants
from cans.imaging.sources.synthetic import SyntheticSource


def test_variants_channels_and_gis():
    vs = study_variants()
    assert [(m, g) for m, g, _ in vs] == [
        (m, g) for m in ("graph", "kmeans", "watershed", "olt") for g in (False, True)
    ]
    for method, gis, cfg in vs:
        seg = cfg.segmentation
        assert seg.method == method
        assert list(seg.channels[:6]) == ["X", "Y", "Z", "R", "G", "B"]
        assert (list(seg.channels[6:]) == list(GIS_CHANNELS)) == gis
        assert len(seg.weights) == len(seg.channels)
        assert list(cfg.gis_metrics) == (list(GIS_CHANNELS) if gis else [])
        if method == "watershed":
            assert seg.watershed_channel == ("slope_azimuth_convergence" if gis else "Z")
    with pytest.raises(InputError, match="methods"):
        study_variants(methods=["graph", "nope"])
    with pytest.raises(InputError, match="methods"):
        study_variants(methods="graph")


def test_downscale_keeps_geometry():
    f = SyntheticSource(2, frames=1, width=160, height=120).frame(0)
    g = downscale_frame(f, 2)
    assert g.rgb.shape == (60, 80, 3) and g.labels_gt.shape == (60, 80)
    np.testing.assert_array_equal(g.depth_m, f.depth_m[::2, ::2])
    np.testing.assert_array_equal(g.labels_gt, f.labels_gt[::2, ::2])
    # the point of result pixel (r, c) is the point of input pixel (2r, 2c)
    np.testing.assert_allclose(
        points_from_depth(g.depth_m, g.intrinsics),
        points_from_depth(f.depth_m, f.intrinsics)[::2, ::2],
        atol=1e-6,
    )
    assert downscale_frame(f, 1) is f
    with pytest.raises(InputError, match="factor"):
        downscale_frame(f, 0)


def test_tiny_run_scores_every_variant():
    src = SyntheticSource(0, frames=2, width=160, height=120)
    frames = list(src)
    cfg = ImagingConfig(predicates=PredicateConfig(min_pixels=14, max_pixels=500))
    seen = []
    rows = run_study(
        frames,
        objects=src.scene.objects,
        config=cfg,
        methods=["graph", "watershed"],
        progress=lambda m, g, k: seen.append((m, g, k)),
    )
    assert len(rows) == 4 and len(seen) == 8
    for r in rows:
        assert r.frames == 2 and r.segment_ms_mean > 0 and r.segments_mean >= 1
        s = r.summary
        assert s.views > 0 and s.whole + s.partial + s.none == s.views
        d = r.as_dict()
        assert d["gis"] in ("GIS", "NO GIS")
    # the graph method without GIS finds some of the objects whole at this size
    assert rows[0].summary.whole > 0


def test_frames_without_labels_are_refused():
    f = SyntheticSource(0, frames=1, width=64, height=48).frame(0)
    from dataclasses import replace

    with pytest.raises(InputError, match="ground-truth labels"):
        run_study([replace(f, labels_gt=None)], methods=["watershed"])
    with pytest.raises(InputError, match="at least one frame"):
        run_study([], methods=["watershed"])
