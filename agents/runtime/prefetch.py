"""Read-ahead for the lockstep runner: frame k+1 is read and imaged while SLAM works on frame k.

The image-processing module is a pure function of the frame (no state carries from one frame to
the next), so its result does not depend on *when* it is computed. :class:`ImagingPrefetcher`
wraps a :class:`~cans.imaging.frames.Source`: a reader thread iterates the source (PNG decoding,
undistortion) and an imaging thread runs :meth:`~cans.imaging.pipeline.ImagingPipeline.process`
on every frame it reads, each at most ``depth`` frames ahead of the next stage. The sensor agent iterates the wrapper exactly as it would the source
(same frames, same order, same skips), and the imaging agent takes the precomputed result of the
frame it received (:meth:`ImagingPrefetcher.result_for`) instead of computing it again. Outputs
are therefore identical to a run without read-ahead; only the wall time changes.

The overlap is real parallelism where the work releases the GIL: OpenCV calls, PNG decoding and
the numba kernels of the imaging module (compiled with ``nogil=True``). The Python glue of both
threads still takes turns.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from typing import Any

from cans.config import InputError
from cans.imaging.frames import RGBDFrame, Source
from cans.imaging.pipeline import ImagingPipeline, ImagingResult

__all__ = ["ImagingPrefetcher"]

_END = object()


class ImagingPrefetcher(Source):
    """A source whose frames come with their imaging result, computed ahead in a thread.

    Parameters
    ----------
    source : Source
        The frames (closed by :meth:`close`).
    pipeline : ImagingPipeline
        The imaging module to run on each frame (its configuration must be the imaging
        agent's, or the precomputed results would differ from what the agent computes).
    depth : int
        How many frames (with results) the thread may run ahead of the consumer, >= 1.

    Notes
    -----
    An exception raised by the source or the pipeline in the thread is re-raised in the
    consumer when it reaches that frame. Results are kept until taken or until a later frame
    is taken (a frame the sensor skips never has its result asked for).
    """

    def __init__(self, source: Source, pipeline: ImagingPipeline, *, depth: int = 2) -> None:
        if not isinstance(source, Source):
            raise InputError(f"source: expected a Source, got {type(source).__name__}")
        if not isinstance(pipeline, ImagingPipeline):
            raise InputError(
                f"pipeline: expected an ImagingPipeline, got {type(pipeline).__name__}"
            )
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
            raise InputError(f"depth: expected an int >= 1, got {depth!r}")
        self.source = source
        self.pipeline = pipeline
        self.depth = depth
        self._frames: queue.Queue[Any] = queue.Queue(maxsize=depth)  # reader -> imaging
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=depth)  # imaging -> consumer
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reader: threading.Thread | None = None
        self._results: dict[tuple[int, float], ImagingResult] = {}
        self._lock = threading.Lock()

    # Source interface ------------------------------------------------------------------------
    @property
    def intrinsics(self):  # type: ignore[override]
        return self.source.intrinsics

    @property
    def skipped(self) -> int:
        """Frames the wrapped source skipped as unreadable."""
        return int(getattr(self.source, "skipped", 0))

    def __len__(self) -> int:
        return len(self.source)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[RGBDFrame]:
        if self._thread is not None:
            raise InputError("ImagingPrefetcher: a prefetching source can be iterated only once")
        self._reader = threading.Thread(target=self._read, name="cans-prefetch-read", daemon=True)
        self._thread = threading.Thread(target=self._work, name="cans-prefetch", daemon=True)
        self._reader.start()
        self._thread.start()
        while True:
            item = self._queue.get()
            if item is _END:
                return
            frame, result, exc = item
            if exc is not None:
                raise exc
            with self._lock:
                self._results[(frame.index, frame.stamp_s)] = result
            yield frame

    def result_for(self, frame_index: int, stamp_s: float) -> ImagingResult | None:
        """The precomputed result of that frame (once), or None when there is none.

        Results of earlier frames, which nobody will ask for any more, are dropped.
        """
        key = (int(frame_index), float(stamp_s))
        with self._lock:
            result = self._results.pop(key, None)
            if result is not None:
                for k in [k for k in self._results if k[0] < key[0]]:
                    del self._results[k]
        return result

    def close(self) -> None:
        """Stop the thread and close the wrapped source."""
        self._stop.set()
        for t in (self._thread, self._reader):
            if t is not None:
                t.join()  # both poll the stop flag at least every 0.05 s
        self.source.close()

    # thread ----------------------------------------------------------------------------------
    def _put(self, q: queue.Queue[Any], item: Any) -> bool:
        while not self._stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def _get(self) -> Any:
        while not self._stop.is_set():
            try:
                return self._frames.get(timeout=0.05)
            except queue.Empty:
                continue
        return _END

    def _read(self) -> None:
        it = iter(self.source)
        try:
            for frame in it:
                if not self._put(self._frames, frame):
                    return
        except BaseException as exc:  # handed on through the imaging thread, raised there
            self._put(self._frames, exc)
            return
        self._put(self._frames, _END)

    def _work(self) -> None:
        try:
            while True:
                frame = self._get()
                if frame is _END:
                    break
                if isinstance(frame, BaseException):
                    raise frame
                result = self.pipeline.process(frame)
                if not self._put(self._queue, (frame, result, None)):
                    return
        except BaseException as exc:  # handed to the consumer, raised there
            self._put(self._queue, (None, None, exc))
            return
        self._put(self._queue, _END)
