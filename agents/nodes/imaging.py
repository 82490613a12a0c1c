"""The imaging agent: ``sensor/rgbd`` frames → ``imaging/features`` (camera-frame features)."""

from __future__ import annotations

import numpy as np

from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.messages import FeaturesMsg
from cans.imaging.frames import Intrinsics, RGBDFrame
from cans.imaging.pipeline import ImagingPipeline

__all__ = ["ImagingAgent", "warm_up_frame"]


def warm_up_frame(shift_px: int = 0, *, index: int = 0, stamp_s: float = 0.0) -> RGBDFrame:
    """A small synthetic RGB-D frame for warm-ups: 120×160, uint8 RGB and float32 depth (the
    dtypes of every source, so numba's kernels for them are the ones loaded; they are compiled
    per type, not per size).

    The scene: a textured wall 3 m away, a red ball 1.2 m away and a green box 1.8 m away, seen
    by a pinhole camera (fx = fy = 130 px), a border of invalid depth (0) around it. With
    ``shift_px`` the scene moves that many pixels to the right (a second view for odometry).
    Deterministic (a fixed seed).
    """
    h, w = 120, 160
    rng = np.random.default_rng(7)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    u = u - shift_px
    tex = rng.integers(0, 40, size=(h, w + 64))[:, 32 - shift_px : 32 - shift_px + w]
    rgb = np.empty((h, w, 3), np.uint8)
    rgb[..., 0] = 120 + tex
    rgb[..., 1] = 110 + tex
    rgb[..., 2] = 100 + (u.astype(np.int64) * 7 % 50)
    depth = np.full((h, w), 3.0)
    ball = (u - 55) ** 2 + (v - 60) ** 2 <= 22**2
    dz = np.sqrt(np.clip(22**2 - (u - 55) ** 2 - (v - 60) ** 2, 0, None)) / 130 * 1.2
    depth[ball] = 1.2 - dz[ball]
    rgb[ball] = (200, 30, 30)
    box = (np.abs(u - 115) <= 18) & (np.abs(v - 55) <= 25)
    depth[box] = 1.8
    rgb[box] = (30, 180, 40)
    depth[:4] = depth[-4:] = 0.0
    depth[:, :4] = depth[:, -4:] = 0.0
    K = Intrinsics(fx=130.0, fy=130.0, cx=79.5, cy=59.5, width=w, height=h)
    return RGBDFrame(
        index=index, stamp_s=stamp_s, rgb=rgb, depth_m=depth.astype(np.float32), intrinsics=K
    )


class ImagingAgent(Agent):
    """Runs :class:`~cans.imaging.pipeline.ImagingPipeline` on the newest frame.

    ``context.extras["timing"]`` (a callable ``(stage, ms)``), when present, receives the stage
    times; ``context.extras["features_sink"]`` (a callable ``(stamp_s, features)``) the features
    of every frame (``cans run --dump-features``); ``context.extras["imaging_prefetch"]`` (an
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
