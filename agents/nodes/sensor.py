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
(:meth:`~cans.agents.runtime.agent.Agent.warm_up`). No recorded frame is then spent on cold consumers,
and the measured rate is the sustainable one. The wait is an event (the bus's liveliness
subscription), bounded by ``launch.sensor_ready_timeout_s``; after it the sensor starts anyway
and logs one warning naming the agents still missing (counter ``ready_timeout``). A live device
(``openni``) does not wait: the world does not pause for the consumers, so holding frames back
would only lose the same frames in the driver instead of in a mailbox.

Flow control (:class:`FlowGate`). A replayed recording is read through
:meth:`~cans.imaging.frames.Source.handles`, so a frame costs its decoding only when it is
published. In a realtime replay the sensor publishes a frame only while fewer than
``launch.sensor_max_in_flight`` of its frames are unanswered on ``launch.sensor_flow_topic``
(``imaging/features`` by default: a message carrying the frame's ``frame_index`` or a later one
answers it), a credit scheme like a camera's software trigger. At ``--rate 1`` the recording's
clock still rules: a frame that is due while the consumer is busy waits at most until the next
frame is due and is then skipped undecoded (counter ``skipped_busy``; ``skipped_late`` when the
sensor itself fell behind), so the consumer gets the newest frame as soon as it can take one,
and the CPU a skipped frame would have cost (decoding it here, odometry in slam) goes to the
consumer. At ``--rate max`` no frame is skipped: each waits for credit, and the replay goes as
fast as the pipeline takes it. The gate opens while no producer of the topic has a liveliness
token (a consumer being restarted) and after ``launch.sensor_flow_timeout_s`` without an answer
(counter ``flow_timeouts``), so a dead or hung consumer never stalls the replay; a producer's
new token resets the count of frames in flight. The gate is off in lockstep, for live devices,
and when no enabled agent publishes the topic.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.messages import ImuMsg, RGBDFrameMsg
from cans.agents.runtime.run_folder import write_json_atomic
from cans.config.errors import DataError, InputError
from cans.imaging.frames import FrameHandle, RGBDFrame, Source

__all__ = ["FlowGate", "SensorAgent", "downstream_agents"]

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


class FlowGate:
    """Credit-based flow control of published frames (module notes).

    Thread-safe: answers and liveliness changes arrive on the bus's threads.

    Parameters
    ----------
    max_in_flight : int
        Frames sent and not yet answered at most (>= 1).
    timeout_s : float
        Without an answer for this long the gate opens anyway, s (> 0).
    """

    def __init__(self, max_in_flight: int, timeout_s: float) -> None:
        if not (isinstance(max_in_flight, int) and max_in_flight >= 1 and timeout_s > 0):
            raise InputError(
                f"flow gate: expected max_in_flight >= 1 and timeout_s > 0, got "
                f"{max_in_flight!r}, {timeout_s!r}"
            )
        self.max_in_flight = max_in_flight
        self.timeout_s = float(timeout_s)
        self._cond = threading.Condition()
        self._pending: deque[int] = deque()
        self._progress = time.monotonic()
        self._producers: set[str] = set()
        self._seen: set[str] = set()  # producers that had a token at some point
        #: Frames answered, and times the gate opened on its timeout.
        self.answered = 0
        self.timeouts = 0

    @property
    def in_flight(self) -> int:
        """Frames sent and not answered yet."""
        with self._cond:
            return len(self._pending)

    @property
    def active(self) -> bool:
        """Whether a producer of the answers is alive (else the gate stays open)."""
        with self._cond:
            return bool(self._producers)

    def sent(self, frame_index: int) -> None:
        """Record a published frame."""
        with self._cond:
            if not self._pending:
                self._progress = time.monotonic()  # the timeout runs from the first unanswered
            self._pending.append(int(frame_index))

    def on_answer(self, _key: str, msg: Any) -> None:
        """Bus callback: a message with ``frame_index`` answers every frame up to it."""
        k = getattr(msg, "frame_index", None)
        if not isinstance(k, int):
            return
        with self._cond:
            n = len(self._pending)
            while self._pending and self._pending[0] <= k:
                self._pending.popleft()
            self.answered += n - len(self._pending)
            self._progress = time.monotonic()
            self._cond.notify_all()

    def on_token(self, _robot: str, agent: str, alive: bool) -> None:
        """Liveliness callback for the producers' tokens. A token that reappears after it was
        lost resets the frames in flight (the restarted consumer lost them); the first sighting
        and repeated reports of a live token change nothing. With no producer alive the gate
        is open."""
        with self._cond:
            if alive:
                if agent in self._producers:
                    return
                if agent in self._seen:
                    self._pending.clear()
                    self._progress = time.monotonic()
                self._seen.add(agent)
                self._producers.add(agent)
            else:
                self._producers.discard(agent)
            self._cond.notify_all()

    def wait(self, deadline: float) -> bool:
        """Wait until a frame may be sent, at most until ``deadline`` (``time.monotonic``).

        Returns True when it may (credit, no producer alive, or the timeout: then the frames
        in flight are forgotten and ``timeouts`` counts it), False at the deadline.
        """
        with self._cond:
            while self._producers and len(self._pending) >= self.max_in_flight:
                now = time.monotonic()
                if now - self._progress >= self.timeout_s:
                    self.timeouts += 1
                    self._pending.clear()
                    self._progress = now
                    return True
                remaining = min(deadline, self._progress + self.timeout_s) - now
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True


class SensorAgent(Agent):
    """Publishes the frames of a :class:`~cans.imaging.frames.Source`.

    The source is ``context.frame_source`` when given (lockstep), otherwise opened from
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
        #: The flow control of a realtime replay (None: every frame is published).
        self.flow: FlowGate | None = None
        self._flow_subs: list[Any] = []
        self._flow_producers: list[str] = []
        self._plans: Any = None  # planning/trajectory queue of a steered (mission) source
        self._held: FrameHandle | None = None  # a due frame waiting for credit
        self._ahead: FrameHandle | None = None  # the next handle, read ahead (not due yet)

    def setup(self) -> None:
        src = self.context.frame_source
        if src is None and self.context.mission is not None:
            from cans.imaging.sources.synthetic.active import mission_source

            # realtime mission on the synthetic world: the camera follows the plans
            src = mission_source(self.context.source or "synthetic", self.config,
                                 self.context.mission)  # fmt: skip
            if src is not None:
                self._plans = self.queue(Topic.TRAJECTORY, maxlen=16)
        if src is None:
            from cans.imaging.sources import open_source

            frames = self.context.frames
            src = open_source(self.context.source or "synthetic", self.config, frames=frames)
        elif not isinstance(src, Source):
            raise InputError(f"frame_source: expected a Source, got {type(src).__name__}")
        self._source = src
        self._it = src.handles()
        resume = self.context.resume_stamp_s
        if resume is not None:  # a restarted sensor continues after the last frame it sent
            self.last_stamp_s = float(resume)
        self._await_consumers()
        self._setup_flow()

    def _setup_flow(self) -> None:
        """The :class:`FlowGate` of a realtime replay (module notes)."""
        launch = self.config.launch
        topic = launch.sensor_flow_topic
        if self.context.runtime != "realtime" or self._live_source() or not topic:
            return
        producers = sorted(
            n for n, spec in launch.enabled().items() if n != self.name and topic in spec.outputs
        )
        if not producers:
            return
        self._flow_producers = producers
        gate = FlowGate(launch.sensor_max_in_flight, launch.sensor_flow_timeout_s)
        self._flow_subs.append(self.bus.subscribe(topic, gate.on_answer))
        for agent in producers:
            self._flow_subs.append(
                self.bus.subscribe_liveliness(gate.on_token, agent=agent, history=True)
            )
        self.flow = gate

    # -- waiting for warm consumers (module notes) --------------------------------------------
    def _await_consumers(self) -> None:
        """In a realtime replay, subscribe to the consumers' liveliness before the first frame."""
        if self.context.runtime != "realtime" or self._live_source():
            return
        launch = self.config.launch
        timeout = launch.sensor_ready_timeout_s
        spec = self.context.agent_spec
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
        if self.flow is not None:  # its own token subscription may report them later
            with self._ready_lock:
                alive = set(self._alive)
            for agent in self._flow_producers:
                if agent in alive:
                    self.flow.on_token("", agent, True)
        self._stop_waiting()
        return True

    def _stop_waiting(self) -> None:
        self._ready = None
        if self._ready_sub is not None:
            self._ready_sub.close()
            self._ready_sub = None

    def step(self, now_s: float) -> bool:
        """Publish the next frame; False once the source is exhausted, or while a due frame
        waits for credit (then the next step tries again)."""
        if self.finished or self._it is None:
            return False
        if not self._consumers_ready():
            return False
        if self._plans is not None:  # before the next frame is made: it moves along them
            for tr in self._plans.drain():
                self._source.follow(tr.stamp_s, tr.t_s, tr.position_m, tr.velocity_mps,
                                    tr.success)  # fmt: skip
                self.counters["plans_followed"] += 1
        while True:
            h = self._held if self._held is not None else self._next_handle()
            self._held = None
            if h is None:
                self.finished = True
                return False
            if self.pace == "1":
                delay = self._due_in(h)
                if delay > 0:
                    time.sleep(delay)  # replay at the recorded rate (not synchronisation)
            if self.flow is not None:
                verdict = self._await_credit(h)
                if verdict == "hold":
                    self._held = h
                    return False
                if verdict != "go":
                    self._skip(h, verdict)
                    continue
            frame = self._load(h)
            if frame is None:
                continue
            self._publish_imu(frame.imu)
            self.bus.publish(Topic.RGBD, RGBDFrameMsg.from_frame(frame))
            if self.flow is not None:
                self.flow.sent(frame.index)
            self.last_stamp_s = frame.stamp_s
            self.last_frame = frame
            self.frames_published += 1
            self.counters["frames"] += 1
            return True

    def _next_handle(self) -> FrameHandle | None:
        """The next handle whose time is after the last published frame's; the others are
        counted (``non_monotonic``, or ``resume_skipped`` for a restarted sensor) and their IMU
        samples published."""
        while True:
            if self._ahead is not None:
                h, self._ahead = self._ahead, None
            else:
                h = next(self._it, None)
            if h is None or h.stamp_s > self.last_stamp_s:
                return h
            resuming = not self.frames_published and self.context.resume_stamp_s is not None
            self.counters["resume_skipped" if resuming else "non_monotonic"] += 1
            self._publish_imu(h.imu)  # new samples of a skipped frame still count

    def _peek(self) -> FrameHandle | None:
        """The handle after the current one (read ahead, not consumed)."""
        if self._ahead is None:
            self._ahead = next(self._it, None)
        return self._ahead

    def _due_in(self, h: FrameHandle) -> float:
        """Seconds until ``h`` is due by the recording's clock (started by the first frame)."""
        if self._wall0 is None:
            self._wall0, self._stamp0 = time.monotonic(), h.stamp_s
        return (h.stamp_s - self._stamp0) - (time.monotonic() - self._wall0)

    def _await_credit(self, h: FrameHandle) -> str:
        """``"go"``, ``"hold"`` (ask again next step) or the counter of a skip."""
        assert self.flow is not None
        if self.pace != "1":
            ok = self.flow.wait(time.monotonic() + _READY_SLICE_S)
            return "go" if ok else "hold"
        nxt = self._peek()
        if nxt is not None and nxt.stamp_s > h.stamp_s and self._due_in(nxt) <= 0:
            return "skipped_late"  # the sensor itself is behind: the newer frame is due
        slice_end = time.monotonic() + _READY_SLICE_S
        deadline = (
            slice_end if nxt is None else min(slice_end, time.monotonic() + self._due_in(nxt))
        )
        if self.flow.wait(deadline):
            return "go"
        if nxt is not None and self._due_in(nxt) <= 0:
            return "skipped_busy"  # no credit before the next frame came due
        return "hold"

    def _skip(self, h: FrameHandle, counter: str) -> None:
        self.counters[counter] += 1
        self._publish_imu(h.imu)

    def _load(self, h: FrameHandle) -> RGBDFrame | None:
        """Read a handle's frame; None (counted, IMU published) when it is unreadable and the
        source skips bad frames, or when its intrinsics differ from the first frame's."""
        try:
            frame = h.load()
        except DataError:
            if not getattr(self._source, "skip_bad", False):
                raise
            self._skip(h, "unreadable")
            return None
        if self._intrinsics is None:
            self._intrinsics = frame.intrinsics
        if frame.intrinsics != self._intrinsics:
            if not self.counters["intrinsics_changed"]:
                _log.warning(
                    "sensor: frame %d has intrinsics %s, the first frame had %s; such "
                    "frames are skipped and counted",
                    frame.index,
                    frame.intrinsics,
                    self._intrinsics,
                )
            self._skip(h, "intrinsics_changed")
            return None
        return frame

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
        if self.flow is not None:  # in the health counters
            out["counters"]["flow_answered"] = self.flow.answered
            out["counters"]["flow_timeouts"] = self.flow.timeouts
            out["counters"]["flow_in_flight"] = self.flow.in_flight
        return out

    def _stop_flow(self) -> None:
        for sub in self._flow_subs:
            sub.close()
        self._flow_subs = []

    def finish(self) -> None:
        self._stop_waiting()
        self._stop_flow()
        if self._source is not None:
            report = getattr(self._source, "report", None)
            if (callable(report) and self.context.runtime == "realtime"
                    and self.context.out_dir is not None):  # fmt: skip
                # lockstep puts it in summary.json itself; realtime's supervisor reads this
                write_json_atomic(Path(self.context.out_dir) / "active.json", report())
            self._source.close()

    def close(self) -> None:
        self._stop_waiting()
        self._stop_flow()
        super().close()
