"""The lockstep read-ahead: same frames, same results, errors surface, no hang on early stop."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from cans.agents.runtime.prefetch import ImagingPrefetcher
from cans.config import InputError
from cans.imaging.frames import Source
from cans.imaging.pipeline import ImagingPipeline
from cans.imaging.sources.synthetic import SyntheticSource


def _src(frames: int = 4) -> SyntheticSource:
    return SyntheticSource(3, frames=frames, width=160, height=120)


def test_frames_and_results_equal_the_direct_computation():
    pipe = ImagingPipeline()
    pre = ImagingPrefetcher(_src(), ImagingPipeline(), depth=2)
    direct = list(_src())
    got = []
    for frame in pre:
        got.append(frame)
        res = pre.result_for(frame.index, frame.stamp_s)
        assert res is not None
        assert pre.result_for(frame.index, frame.stamp_s) is None  # handed out once
        ref = pipe.process(frame)
        assert np.array_equal(res.labels, ref.labels)
        assert [f.centroid_m.tolist() for f in res.features] == [
            f.centroid_m.tolist() for f in ref.features
        ]
    pre.close()
    assert [f.stamp_s for f in got] == [f.stamp_s for f in direct]
    assert all(np.array_equal(a.rgb, b.rgb) for a, b in zip(got, direct, strict=True))


def test_results_of_skipped_frames_are_dropped():
    pre = ImagingPrefetcher(_src(), ImagingPipeline(), depth=1)
    frames = list(pre)
    last = frames[-1]
    assert pre.result_for(last.index, last.stamp_s) is not None
    assert pre.result_for(frames[0].index, frames[0].stamp_s) is None  # older: dropped
    pre.close()


class _Failing(Source):
    intrinsics = _src().intrinsics

    def __iter__(self):
        yield next(iter(_src(1)))
        raise OSError("disk gone")


def test_a_source_error_is_raised_in_the_consumer():
    pre = ImagingPrefetcher(_Failing(), ImagingPipeline())
    it = iter(pre)
    assert next(it).index == 0
    with pytest.raises(OSError, match="disk gone"):
        next(it)
    pre.close()


def test_close_before_the_end_stops_the_thread():
    pre = ImagingPrefetcher(_src(8), ImagingPipeline(), depth=1)
    it = iter(pre)
    next(it)
    pre.close()
    assert not any(t.name == "cans-prefetch" and t.is_alive() for t in threading.enumerate())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"source": "synthetic"}, "source: expected a Source"),
        ({"pipeline": object()}, "pipeline: expected an ImagingPipeline"),
        ({"depth": 0}, "depth: expected an int >= 1"),
        ({"depth": 1.5}, "depth: expected an int >= 1"),
    ],
)
def test_bad_arguments_are_refused(kwargs, match):
    args = {"source": _src(), "pipeline": ImagingPipeline()}
    depth = kwargs.pop("depth", 2)
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        ImagingPrefetcher(args["source"], args["pipeline"], depth=depth)


def test_a_second_iteration_is_refused():
    pre = ImagingPrefetcher(_src(1), ImagingPipeline())
    list(pre)
    with pytest.raises(InputError, match="only once"):
        iter(pre).__next__()
    pre.close()
