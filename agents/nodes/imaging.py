"""The imaging agent: ``sensor/rgbd`` frames → ``imaging/features`` (camera-frame features)."""

from __future__ import annotations

from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.messages import FeaturesMsg
from cans.imaging.pipeline import ImagingPipeline
from cans.imaging.sources.synthetic.warmup import warm_up_frame

__all__ = ["ImagingAgent"]


class ImagingAgent(Agent):
    """Runs :class:`~cans.imaging.pipeline.ImagingPipeline` on the newest frame.

    ``context.timing`` (a callable ``(stage, ms)``), when present, receives the stage
    times; ``context.features_sink`` (a callable ``(stamp_s, features)``) the features
    of every frame (``cans run --dump-features``); ``context.imaging_prefetch`` (an
    :class:`~cans.agents.runtime.prefetch.ImagingPrefetcher`), when present, supplies results computed
    ahead in a thread for the frames it read (the lockstep read-ahead), which are used instead
    of computing them again.
    """

    name = "imaging"
    inputs = (Topic.RGBD,)
    outputs = (Topic.FEATURES,)

    def __init__(self, bus: Bus, context: RunContext) -> None:
        super().__init__(bus, context)
        self.pipeline = ImagingPipeline(self.config)
        self.last_result = None

    def setup(self) -> None:
        self.frames = self.mailbox(Topic.RGBD)

    def warm_up(self) -> None:
        """Run the pipeline once on :func:`warm_up_frame` and build (not publish) its message:
        every numba kernel of channels, segmentation, merge and extraction is loaded before the
        first real frame. Nothing is published, timed, counted or kept.

        The frame makes the round trip of a real one (encoded, decoded through a private
        :class:`~cans.agents.runtime.bus.InProcessBus`, ``to_frame``): decoded arrays are read-only, and
        numba types a read-only array apart from a writable one, so a writable frame would leave
        the kernels of the real frames unloaded.
        """
        from cans.agents.runtime.bus import InProcessBus
        from cans.agents.runtime.messages import RGBDFrameMsg

        with InProcessBus(self.config.bus) as bus:
            box = bus.latest(Topic.RGBD)
            bus.publish(Topic.RGBD, RGBDFrameMsg.from_frame(warm_up_frame()))
            msg = box.take()
        result = self.pipeline.process(msg.to_frame())
        FeaturesMsg.from_features(msg.stamp_s, msg.frame_index, result.features)

    def step(self, now_s: float) -> bool:
        msg = self.frames.take()
        if msg is None:
            return False
        pre = self.context.imaging_prefetch
        result = None if pre is None else pre.result_for(msg.frame_index, msg.stamp_s)
        if result is None:
            result = self.pipeline.process(msg.to_frame())
        self.last_result = result
        timing = self.context.timing
        if timing is not None:
            for stage, ms in result.timings_ms.items():
                timing(f"imaging.{'compute' if stage == 'total' else stage}", ms)
        sink = self.context.features_sink
        if sink is not None:
            sink(msg.stamp_s, result.features)
        self.counters["frames"] += 1
        self.counters["features"] += len(result.features)
        self.bus.publish(
            Topic.FEATURES, FeaturesMsg.from_features(msg.stamp_s, msg.frame_index, result.features)
        )
        return True
