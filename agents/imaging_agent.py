"""The imaging agent: ``sensor/rgbd`` frames → ``imaging/features`` (camera-frame features)."""

from __future__ import annotations

from cans.agents.agent import Agent, RunContext
from cans.agents.bus import Bus, Topic
from cans.agents.messages import FeaturesMsg
from cans.imaging.pipeline import ImagingPipeline

__all__ = ["ImagingAgent"]


class ImagingAgent(Agent):
    """Runs :class:`~cans.imaging.pipeline.ImagingPipeline` on the newest frame.

    ``context.extras["timing"]`` (a callable ``(stage, ms)``), when present, receives the stage
    times; ``context.extras["features_sink"]`` (a callable ``(stamp_s, features)``) the features
    of every frame (``cans run --dump-features``); ``context.extras["imaging_prefetch"]`` (an
    :class:`~cans.agents.prefetch.ImagingPrefetcher`), when present, supplies results computed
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

    def step(self, now_s: float) -> bool:
        msg = self.frames.take()
        if msg is None:
            return False
        pre = self.context.extras.get("imaging_prefetch")
        result = None if pre is None else pre.result_for(msg.frame_index, msg.stamp_s)
        if result is None:
            result = self.pipeline.process(msg.to_frame())
        self.last_result = result
        timing = self.context.extras.get("timing")
        if timing is not None:
            for stage, ms in result.timings_ms.items():
                timing(f"imaging.{'compute' if stage == 'total' else stage}", ms)
        sink = self.context.extras.get("features_sink")
        if sink is not None:
            sink(msg.stamp_s, result.features)
        self.counters["frames"] += 1
        self.counters["features"] += len(result.features)
        self.bus.publish(
            Topic.FEATURES, FeaturesMsg.from_features(msg.stamp_s, msg.frame_index, result.features)
        )
        return True
