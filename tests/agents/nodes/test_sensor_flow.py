"""The replaying sensor's flow control (agents/sensor.py, FlowGate) and the lazy frame handles
it reads through.

In one process on an :class:`InProcessBus`: the gate's credit, answers, timeout and producer
tokens; a sensor at ``--rate max`` publishes every frame with never more than the allowed
number unanswered; at ``--rate 1`` beside a consumer slower than the recording it skips frames
without decoding them and still publishes every IMU sample. Every wait is bounded.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import pytest

from cans.agents.nodes.sensor import FlowGate, SensorAgent
from cans.agents.runtime.agent import RunContext
from cans.agents.runtime.bus import InProcessBus, Topic
from cans.agents.runtime.messages import FeaturesMsg
from cans.config import ConfigError, InputError, load_config
from cans.imaging.frames import FrameHandle, Source
from cans.imaging.sources import open_source
from cans.imaging.sources.synthetic.warmup import warm_up_frame

# -- the gate ----------------------------------------------------------------------------------


def _answer(k: int) -> FeaturesMsg:
    return FeaturesMsg.from_features(k / 30.0, k, [])


def test_the_gate_gives_credit_as_frames_are_answered():
    g = FlowGate(2, timeout_s=5.0)
    assert g.wait(time.monotonic()) and not g.active  # no producer alive: open
    g.on_token("r0", "imaging", True)
    assert g.active
    g.sent(0)
    g.sent(1)
    assert g.in_flight == 2
    assert not g.wait(time.monotonic() + 0.05)  # full: no credit before the deadline
    g.on_answer("k", _answer(0))
    assert g.in_flight == 1 and g.wait(time.monotonic())
    g.sent(3)
    g.on_answer("k", _answer(5))  # a later frame answers the earlier ones too (skipped ones)
    assert g.in_flight == 0 and g.answered == 3
    g.on_answer("k", object())  # no frame_index: ignored
    assert g.answered == 3 and g.timeouts == 0


def test_an_answer_from_another_thread_wakes_a_waiting_sensor():
    g = FlowGate(1, timeout_s=5.0)
    g.on_token("r0", "imaging", True)
    g.sent(7)
    timer = threading.Timer(0.05, g.on_answer, ("k", _answer(7)))
    timer.start()
    t0 = time.monotonic()
    assert g.wait(t0 + 5.0)
    assert time.monotonic() - t0 < 2.0
    timer.join()


def test_the_gate_opens_on_its_timeout_and_when_the_producer_goes():
    g = FlowGate(1, timeout_s=0.1)
    g.on_token("r0", "imaging", True)
    g.sent(0)
    t0 = time.monotonic()
    assert g.wait(t0 + 5.0)  # no answer within 0.1 s: open anyway, the frame forgotten
    assert 0.09 <= time.monotonic() - t0 < 2.0
    assert g.timeouts == 1 and g.in_flight == 0
    g.sent(1)
    g.on_token("r0", "imaging", True)  # a repeated report of the live token changes nothing
    assert g.in_flight == 1
    g.on_token("r0", "imaging", False)  # the consumer died: no waiting for it
    assert g.wait(time.monotonic()) and g.in_flight == 1
    g.on_token("r0", "imaging", True)  # its restart lost what was in flight
    assert g.in_flight == 0


def test_a_late_first_report_of_the_producer_does_not_forget_the_frames_in_flight():
    # the sensor learns the producer is alive from its wait for warm consumers and publishes;
    # the gate's own token subscription may report the same token afterwards
    g = FlowGate(2, timeout_s=5.0)
    g.on_token("", "imaging", True)
    g.sent(0)
    g.sent(1)
    g.on_token("r0", "imaging", True)
    assert g.in_flight == 2 and not g.wait(time.monotonic())


@pytest.mark.parametrize("args", [(0, 1.0), (2, 0.0), (2, -1.0), (1.5, 1.0)])
def test_the_gate_validates(args):
    with pytest.raises(InputError, match="max_in_flight"):
        FlowGate(*args)


def test_the_flow_settings_are_validated():
    with pytest.raises(ConfigError, match="sensor_flow_topic"):
        load_config(None, ["launch.sensor_flow_topic=imaging/*"])
    with pytest.raises(ConfigError, match="sensor_max_in_flight"):
        load_config(None, ["launch.sensor_max_in_flight=0"])
    with pytest.raises(ConfigError, match="sensor_flow_timeout_s"):
        load_config(None, ["launch.sensor_flow_timeout_s=0"])


# -- the sensor --------------------------------------------------------------------------------


class _Recording(Source):
    """``n`` frames at ``rate_hz`` with two IMU samples each, counting how many are decoded."""

    def __init__(self, n: int, rate_hz: float) -> None:
        self.n, self.rate_hz = n, rate_hz
        self.loads = 0
        self._frame = warm_up_frame()

    def _imu(self, k: int) -> np.ndarray:
        t = k / self.rate_hz - np.array([0.5, 0.0]) / self.rate_hz
        return np.column_stack([t, np.zeros((2, 5)), np.full(2, 9.81)])

    def _load(self, k: int):
        import dataclasses

        self.loads += 1
        return dataclasses.replace(self._frame, index=k, stamp_s=k / self.rate_hz, imu=self._imu(k))

    def __iter__(self):
        return (self._load(k) for k in range(self.n))

    def handles(self):
        for k in range(self.n):
            yield FrameHandle(k, k / self.rate_hz, self._imu(k), lambda k=k: self._load(k))


class _Consumer:
    """Answers every frame on ``imaging/features`` after ``delay_s``, from its own thread (a
    stand-in for the imaging agent), recording how many frames were unanswered at each one."""

    def __init__(self, bus: InProcessBus, sensor_gate, delay_s: float) -> None:
        self.bus, self.delay_s = bus, delay_s
        self.gate = sensor_gate
        self.seen: list[int] = []
        self.in_flight_at_arrival: list[int] = []
        self._q: queue.Queue = queue.Queue()
        bus.subscribe(Topic.RGBD, lambda _k, m: self._q.put(m.frame_index))
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while (k := self._q.get()) is not None:
            self.seen.append(k)
            self.in_flight_at_arrival.append(self.gate().in_flight if self.gate() else 0)
            time.sleep(self.delay_s)
            self.bus.publish(Topic.FEATURES, _answer(k))

    def close(self) -> None:
        self._q.put(None)
        self._t.join(10)


def _run_sensor(pace: str, n: int, rate_hz: float, delay_s: float, overrides=()):
    cfg = load_config(None, list(overrides))
    bus = InProcessBus(cfg.bus)
    rec = _Recording(n, rate_hz)
    imu: list[int] = []
    bus.subscribe(Topic.IMU, lambda _k, m: imu.append(len(m.samples)))
    token = bus.declare_token("imaging")  # the producer of the answers is alive
    ctx = RunContext(config=cfg, frame_source=rec, runtime="realtime")
    s = SensorAgent(bus, ctx, pace=pace)
    consumer = _Consumer(bus, lambda: s.flow, delay_s)
    # the downstream agents' tokens (the wait for warm consumers is not under test here)
    others = [bus.declare_token(a) for a in ("slam", "match", "dbutil", "planner")]
    others += [bus.declare_token(f"{a}-standby") for a in ("imaging", "slam", "match", "dbutil")]
    others.append(bus.declare_token("planner-standby"))
    s.setup()
    deadline = time.monotonic() + 30
    while not s.finished and time.monotonic() < deadline:
        s.step(0.0)
    consumer.close()
    s.close()
    token.close()
    for t in others:
        t.close()
    bus.close()
    return s, rec, consumer, imu


def test_at_rate_max_every_frame_goes_out_with_at_most_two_unanswered():
    s, rec, consumer, imu = _run_sensor("max", n=30, rate_hz=30.0, delay_s=0.005)
    assert s.finished and s.flow is not None
    assert consumer.seen == list(range(30))  # none skipped, in order
    assert rec.loads == 30
    assert max(consumer.in_flight_at_arrival) <= 2
    assert not any(k.startswith("skipped") for k in s.counters)
    assert sum(imu) == 60


def test_at_rate_1_a_slow_consumer_gets_the_newest_frames_and_skipped_ones_are_not_decoded():
    # 200 Hz recording, a consumer taking 20 ms a frame: about one frame in four goes out
    s, rec, consumer, imu = _run_sensor("1", n=60, rate_hz=200.0, delay_s=0.02)
    published = s.counters["frames"]
    skipped = s.counters["skipped_busy"] + s.counters["skipped_late"]
    assert published + skipped == 60
    # two go out on the initial credit; then at most one per 20 ms answer over the 0.3 s
    # recording (and the last frame's wait): about 15 published here
    assert 2 <= published <= 30 and skipped >= 30
    assert rec.loads == published  # a skipped frame costs no decoding
    assert consumer.seen == sorted(consumer.seen) and len(consumer.seen) == published
    assert max(consumer.in_flight_at_arrival) <= 2
    assert sum(imu) == 120  # every IMU sample, skipped frames' too


def test_without_the_producers_token_or_with_the_topic_off_every_frame_goes_out():
    s, rec, consumer, _ = _run_sensor(
        "1", n=20, rate_hz=200.0, delay_s=0.02, overrides=["launch.sensor_flow_topic=null"]
    )
    assert s.flow is None and s.counters["frames"] == 20 and rec.loads == 20


# -- the handles -------------------------------------------------------------------------------


@pytest.mark.parametrize("src", ["synthetic:0", "tum"])
def test_handles_load_the_frames_the_iteration_gives(src, shared_data):
    if src == "tum":
        path = shared_data / "tum_fr1_rpy"
        if not path.is_dir():
            pytest.skip(f"{path} is absent")
        src = f"tum:{path}"
    with open_source(src, frames=4) as a, open_source(src, frames=4) as b:
        frames, handles = list(a), list(b.handles())
    assert len(frames) == len(handles) == 4
    for f, h in zip(frames, handles, strict=True):
        g = h.load()
        assert f.index == h.index == g.index and f.stamp_s == h.stamp_s == g.stamp_s
        assert np.array_equal(f.rgb, g.rgb) and np.array_equal(f.depth_m, g.depth_m)
        assert np.array_equal(f.imu, h.imu, equal_nan=True)
        assert np.array_equal(g.imu, h.imu, equal_nan=True)


def test_a_source_without_random_access_yields_handles_of_read_frames():
    rec = _Recording(3, 30.0)
    handles = list(Source.handles(rec))  # the default: reads each frame as it is yielded
    assert rec.loads == 3 and [h.load().index for h in handles] == [0, 1, 2]
