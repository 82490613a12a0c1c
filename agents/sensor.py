"""The sensor agent: reads a source, publishes ``sensor/rgbd`` frames and ``sensor/imu`` samples.

Frames whose timestamp does not increase are skipped and counted (``non_monotonic``), and so
are frames whose intrinsics (image size, focal lengths) differ from the first frame's
(``intrinsics_changed``: the odometry and the map assume one camera); a frame the source cannot
read is skipped and counted by the source itself when ``skip_bad`` is on. IMU samples with a
non-finite time, or a time not after the newest sample already published, are dropped and
counted (``imu_samples_dropped``).
In a realtime run ``pace`` replays a recording at its recorded rate (``1``: the wall clock
follows the frame timestamps) or as fast as it is read (``max``); the lockstep runner never
paces.

Before its first frame, a sensor replaying a recording in a realtime run waits until the agents
downstream of its outputs (:func:`downstream_agents`: the enabled agents of the launch manifest
that read ``sensor/rgbd`` or ``sensor/imu``, the agents that read what those publish, and so
on) have declared their liveliness tokens, which they do once set up and warmed up
(:meth:`~cans.agents.agent.Agent.warm_up`). No recorded frame is then spent on cold consumers,
and the measured rate is the sustainable one. The wait is an event (the bus's liveliness
subscription), bounded by ``launch.sensor_ready_timeout_s``; after it the sensor starts anyway
and logs one warning naming the agents still missing (counter ``ready_timeout``). A live device
(``openni``) does not wait: the world does not pause for the consumers, so holding frames back
would only lose the same frames in the driver instead of in a mailbox.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable, Iterator

import numpy as np

from cans.agents.agent import Agent, RunContext
from cans.agents.bus import Bus, Topic
from cans.agents.messages import ImuMsg, RGBDFrameMsg
from cans.imaging.frames import RGBDFrame, Source

__all__ = ["SensorAgent", "downstream_agents"]

_log = logging.getLogger(__name__)
#: Longest single wait of a step for the consumers' tokens, so that the runner still sees its
#: stop event and sends health reports while the sensor waits, s.
_READY_SLICE_S = 0.25


def downstream_agents(launch, name: str, topics: Iterable[str]) -> list[str]:
    """The enabled agents of the manifest ``launch`` (a :class:`~cans.config.launch.LaunchConfig`)
    other than ``name`` that read one of ``topics``, or a topic such an agent publishes, and so
    on (the transitive consumers), sorted."""
    reached = set(topics)
    found: set[str] = set()
    grew = True
    while grew:
        grew = False
        for agent, spec in launch.enabled().items():
            if agent != name and agent not in found and reached.intersection(spec.inputs):
                found.add(agent)
                reached.update(spec.outputs)
                grew = True
    return sorted(found)


class SensorAgent(Agent):
    """Publishes the frames of a :class:`~cans.imaging.frames.Source`.

    The source is ``context.extras["source"]`` when given (lockstep), otherwise opened from
    ``context.source`` with :func:`cans.imaging.sources.open_source`.
    """

    name = "sensor"
    inputs = ()
    outputs = (Topic.RGBD, Topic.IMU)

    def __init__(self, bus: Bus, context: RunContext, *, pace: str = "max") -> None:
        super().__init__(bus, context)
        if pace not in ("1", "max"):
            raise ValueError(f"pace: expected '1' or 'max', got {pace!r}")
        self.pace = pace
        self.finished = False
        self.frames_published = 0
        self.last_stamp_s = -np.inf
        self.last_frame: RGBDFrame | None = None
        self._intrinsics = None
        self._last_imu_s = -np.inf
        self._source: Source | None = None
        self._it: Iterator[RGBDFrame] | None = None
        self._wall0: float | None = None
        self._stamp0: float | None = None
        self._ready: threading.Event | None = None  # set once the consumers are alive
        self._ready_lock = threading.Lock()
        self._ready_sub = None
        self._missing: set[str] = set()
        self._alive: set[str] = set()
        self._ready_deadline = 0.0
        #: Time the first frame waited for the consumers' tokens, s.
        self.waited_s = 0.0

    def setup(self) -> None:
        src = self.context.extras.get("source")
        if src is None:
            from cans.imaging.sources import open_source

            frames = self.context.extras.get("frames")
            src = open_source(self.context.source or "synthetic", self.config, frames=frames)
        self._source = src
        self._it = iter(src)
        resume = self.context.extras.get("resume_stamp_s")
        if resume is not None:  # a restarted sensor continues after the last frame it sent
            self.last_stamp_s = float(resume)
        self._await_consumers()

    # -- waiting for warm consumers (module notes) --------------------------------------------
    def _await_consumers(self) -> None:
        """In a realtime replay, subscribe to the consumers' liveliness before the first frame."""
        if self.context.extras.get("runtime") != "realtime" or self._live_source():
            return
        launch = self.config.launch
        timeout = launch.sensor_ready_timeout_s
        spec = self.context.extras.get("agent_spec")
        outputs = spec.outputs if spec is not None and spec.outputs else self.outputs
        wanted = downstream_agents(launch, self.name, outputs)
        if timeout <= 0 or not wanted:
            return
        # the warm spares too: a spare warming up takes CPU from the replay's first seconds
        enabled = launch.enabled()
        spares = [f"{a}-standby" for a in wanted if a in enabled and enabled[a].has_spare]
        self._missing = set(wanted) | set(spares)
        self._ready = threading.Event()
        self._ready_deadline = time.monotonic() + timeout
        self._ready_sub = self.bus.subscribe_liveliness(self._on_token, history=True)

    def _live_source(self) -> bool:
        from cans.imaging.sources import parse_src

        try:
            return parse_src(self.context.source or "synthetic").scheme == "openni"
        except ValueError:
            return False

    def _on_token(self, _robot: str, agent: str, alive: bool) -> None:
        with self._ready_lock:
            (self._alive.add if alive else self._alive.discard)(agent)
            if self._ready is not None and self._missing <= self._alive:
                self._ready.set()

    def _consumers_ready(self) -> bool:
        """True once the consumers are alive or the wait timed out (then it warns once)."""
        ready = self._ready
        if ready is None:
            return True
        t0 = time.monotonic()
        remaining = self._ready_deadline - t0
        if remaining > 0 and not ready.wait(min(remaining, _READY_SLICE_S)):
            self.waited_s += time.monotonic() - t0
            return False
        self.waited_s += time.monotonic() - t0
        if not ready.is_set():
            with self._ready_lock:
                missing = sorted(self._missing - self._alive)
            self.counters["ready_timeout"] += 1
            _log.warning(
                "sensor: no liveliness token from %s after %.1f s "
                "(launch.sensor_ready_timeout_s); replaying anyway",
                ", ".join(missing),
                self.config.launch.sensor_ready_timeout_s,
            )
        else:
            _log.info("sensor: consumers ready after %.2f s", self.waited_s)
        self._stop_waiting()
        return True

    def _stop_waiting(self) -> None:
        self._ready = None
        if self._ready_sub is not None:
            self._ready_sub.close()
            self._ready_sub = None

    def step(self, now_s: float) -> bool:
        """Publish the next frame; False once the source is exhausted."""
        if self.finished or self._it is None:
            return False
        if not self._consumers_ready():
            return False
        while True:
            frame = next(self._it, None)
            if frame is None:
                self.finished = True
                return False
            if self._intrinsics is None:
                self._intrinsics = frame.intrinsics
            if frame.stamp_s <= self.last_stamp_s:
                resuming = not self.frames_published and "resume_stamp_s" in self.context.extras
                skip = "resume_skipped" if resuming else "non_monotonic"
            elif frame.intrinsics != self._intrinsics:
                skip = "intrinsics_changed"
                if not self.counters[skip]:
                    _log.warning(
                        "sensor: frame %d has intrinsics %s, the first frame had %s; such "
                        "frames are skipped and counted",
                        frame.index,
                        frame.intrinsics,
                        self._intrinsics,
                    )
            else:
                break
            self.counters[skip] += 1
            self._publish_imu(frame.imu)  # new samples of a skipped frame still count
        if self.pace == "1":
            if self._wall0 is None:
                self._wall0, self._stamp0 = time.monotonic(), frame.stamp_s
            delay = (frame.stamp_s - self._stamp0) - (time.monotonic() - self._wall0)
            if delay > 0:
                time.sleep(delay)  # replay at the recorded rate (not synchronisation)
        self._publish_imu(frame.imu)
        self.bus.publish(Topic.RGBD, RGBDFrameMsg.from_frame(frame))
        self.last_stamp_s = frame.stamp_s
        self.last_frame = frame
        self.frames_published += 1
        self.counters["frames"] += 1
        return True

    def _publish_imu(self, imu: np.ndarray) -> None:
        """Publish the samples of ``imu`` with a finite time after every one published so far."""
        if not len(imu):
            return
        t = imu[:, 0]
        keep = np.isfinite(t)
        t_prev = np.maximum.accumulate(np.where(keep, t, -np.inf))
        keep &= (t > self._last_imu_s) & (t >= t_prev)  # no step back in time
        if not keep.all():
            self.counters["imu_samples_dropped"] += int((~keep).sum())
            imu = imu[keep]
        if len(imu):
            self._last_imu_s = float(imu[-1, 0])
            self.bus.publish(Topic.IMU, ImuMsg(samples=imu))

    def stats(self) -> dict:
        out = super().stats()
        out["skipped_by_source"] = int(getattr(self._source, "skipped", 0))
        return out

    def finish(self) -> None:
        self._stop_waiting()
        if self._source is not None:
            self._source.close()

    def close(self) -> None:
        self._stop_waiting()
        super().close()
