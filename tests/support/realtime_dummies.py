"""Small agents for the realtime tests (imported by agent processes through PYTHONPATH).

Each writes one line per event to ``DIR/events.log`` (``O_APPEND``, one ``write`` per line, so
lines of different processes never mix): ``<agent> <event> <time.time()> <detail>``.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np

from cans.agents.runtime.agent import Agent
from cans.agents.runtime.bus import Topic
from cans.agents.runtime.messages import TOPIC_MESSAGES, FeaturesMsg, GoalMsg

HERE = Path(__file__).resolve().parent


def log_event(out_dir, agent: str, event: str, detail: str = "") -> None:
    line = f"{agent} {event} {time.time():.6f} {detail}\n".encode()
    fd = os.open(Path(out_dir) / "events.log", os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)
    finally:
        os.close(fd)


def read_events(out_dir) -> list[tuple[str, str, float, str]]:
    path = Path(out_dir) / "events.log"
    if not path.exists():
        return []
    out = []
    for ln in path.read_text().splitlines():
        parts = ln.split(" ", 3)
        out.append((parts[0], parts[1], float(parts[2]), parts[3] if len(parts) > 3 else ""))
    return out


class _Logged(Agent):
    def setup(self) -> None:
        log_event(self.context.out_dir, self.name, "setup", str(os.getpid()))

    def finish(self) -> None:
        log_event(self.context.out_dir, self.name, "finish", str(os.getpid()))


class Ticker(_Logged):
    """Publishes a goal with an increasing x on every step (use with trigger = "rate")."""

    name = "ticker"
    outputs = (Topic.GOAL,)

    def __init__(self, bus, context) -> None:
        super().__init__(bus, context)
        self.n = 0

    def step(self, now_s: float) -> bool:
        self.n += 1
        self.bus.publish(Topic.GOAL, GoalMsg(position_m=np.array([float(self.n), 0.0, 0.0])))
        self.counters["published"] += 1
        return True


class BigTicker(_Logged):
    """Publishes 1000 IMU rows (56 KB, over Zenoh's 3 KB shared-memory threshold) on
    ``sensor/imu`` on every step: the run then holds Zenoh segments (use with trigger = "rate")."""

    name = "bigticker"
    outputs = (Topic.IMU,)

    def __init__(self, bus, context) -> None:
        super().__init__(bus, context)
        self.n = 0

    def step(self, now_s: float) -> bool:
        from cans.agents.runtime.messages import ImuMsg

        self.n += 1
        samples = np.zeros((1000, 7))
        samples[:, 0] = self.n + np.arange(1000) * 1e-4
        self.bus.publish(Topic.IMU, ImuMsg(samples=samples))
        self.counters["published"] += 1
        return True


class Echo(_Logged):
    """Counts goals (event-driven); logs the count at finish."""

    name = "echo"
    inputs = (Topic.GOAL,)

    def setup(self) -> None:
        super().setup()
        self.box = self.mailbox(Topic.GOAL)

    def step(self, now_s: float) -> bool:
        msg = self.box.take()
        if msg is None:
            return False
        self.counters["goals"] += 1
        self.last_x = float(msg.position_m[0])
        return True

    def finish(self) -> None:
        log_event(self.context.out_dir, self.name, "finish", str(self.counters["goals"]))


class FiniteSource(_Logged):
    """Publishes 20 goals, then sets ``finished`` (the end of a recorded source)."""

    name = "src"
    outputs = (Topic.GOAL,)
    total = 20

    def __init__(self, bus, context) -> None:
        super().__init__(bus, context)
        self.n = 0
        self.finished = False

    def message(self, n: int):
        return GoalMsg(position_m=np.array([float(n), 0.0, 0.0]))

    def step(self, now_s: float) -> bool:
        if self.n >= self.total:
            self.finished = True
            return False
        topic = self.outputs[0]
        if self.n == 0 and not self.bus.wait_for_subscriber(topic, 0.0):
            return False  # publish once someone listens (the runner retries after idle_s)
        self.n += 1
        self.bus.publish(topic, self.message(self.n))
        return True


class FiniteImaging(FiniteSource):
    """Publishes 20 empty feature sets on ``imaging/features``, then sets ``finished``."""

    name = "featsrc"
    outputs = (Topic.FEATURES,)

    def message(self, n: int):
        return FeaturesMsg.from_features(0.1 * n, n, [])


class Crasher(_Logged):
    """Raises a bug (not a CansError) on its first step: exit code 1."""

    name = "crasher"

    def step(self, now_s: float) -> bool:
        raise RuntimeError("crasher: a bug on purpose")


class Omnivore(_Logged):
    """Subscribes a mailbox to every topic and takes whatever arrives."""

    name = "omnivore"
    inputs = tuple(t for t in TOPIC_MESSAGES if t != "kvdb/query")

    def setup(self) -> None:
        super().setup()
        self.boxes = [self.mailbox(t) for t in self.inputs]

    def step(self, now_s: float) -> bool:
        did = False
        for b in self.boxes:
            if b.take() is not None:
                self.counters["taken"] += 1
                did = True
        return did


class Idle(_Logged):
    """Does nothing (a process to supervise)."""

    name = "idle"

    def step(self, now_s: float) -> bool:
        return False


class HangsInFinish(Idle):
    """Its ``finish`` never returns: only the supervisor's kill after ``stop_timeout_s`` ends it."""

    name = "hangsinfinish"

    def finish(self) -> None:
        super().finish()
        threading.Event().wait()  # hung on purpose


class MapWriter(_Logged):
    """Owns an in-memory store and adds one feature (x = 0, 1, 2, ...) per step up to
    ``total``; with ``store = "write"`` the runner shares it after every step."""

    name = "mapwriter"
    total = 50

    def setup(self) -> None:
        super().setup()
        from cans.kvdb.store import Store

        self.store = Store(self.config.kvdb.metrics, self.config.kvdb)
        self.context.store = self.store

    def step(self, now_s: float) -> bool:
        n = len(self.store)
        if n >= self.total:
            return False
        m = len(self.store.metrics)
        values = np.zeros((1, m))
        values[0, list(self.store.metrics).index("x")] = float(n)
        values[0, list(self.store.metrics).index("qw")] = 1.0
        self.store.add(values, None, "ellipsoid" if n % 2 == 0 else "prism")
        self.counters["features"] = len(self.store)
        return True


class SkippingSensor(_Logged):
    """Counts 7 frames skipped by a flow control (as the sensor's ``skipped_busy``) and 2 as
    ``skipped_late``, then finishes."""

    name = "sensor"

    def __init__(self, bus, context) -> None:
        super().__init__(bus, context)
        self.finished = False

    def step(self, now_s: float) -> bool:
        self.counters["skipped_busy"] = 7
        self.counters["skipped_late"] = 2
        self.finished = True
        return True


class Zombie(_Logged):
    """On its first step it closes its session (its token vanishes) and hangs: a process that
    is alive but cut off, which only the liveliness timeout can detect."""

    name = "zombie"

    def step(self, now_s: float) -> bool:
        import threading

        self.bus.close()
        threading.Event().wait()  # hung on purpose; the supervisor's SIGKILL ends it
        return False


class NeverReady(_Logged):
    """Its setup never returns, so it never declares its liveliness token."""

    name = "neverready"

    def setup(self) -> None:
        import threading

        super().setup()
        threading.Event().wait()  # hung on purpose

    def step(self, now_s: float) -> bool:
        return False


class SlowProducer(_Logged):
    """A producer without inputs whose every step works for 50 ms (like rendering a frame)."""

    name = "slowproducer"
    outputs = (Topic.GOAL,)

    def step(self, now_s: float) -> bool:
        import threading

        threading.Event().wait(0.05)  # stands for 50 ms of work
        self.bus.publish(Topic.GOAL, GoalMsg(position_m=np.array([1.0, 0.0, 0.0])))
        return True


class SlowWarm(_Logged):
    """Its warm-up works for 0.5 s and logs ``warm_up <pid> <time.monotonic()>`` when done
    (CLOCK_MONOTONIC is one clock for every process, so a watcher can compare it with the time
    it saw the token); then idles."""

    name = "slowwarm"
    warm_s = 0.5

    def warm_up(self) -> None:
        threading.Event().wait(self.warm_s)  # stands for loading kernels
        log_event(self.context.out_dir, self.name, "warm_up", f"{os.getpid()} {time.monotonic()}")

    def step(self, now_s: float) -> bool:
        return False


class SlowWarmFrames(SlowWarm):
    """Reads ``sensor/rgbd`` (a latest-value mailbox); warms up for 1 s; at finish logs the
    frames its mailbox received."""

    name = "slowwarmframes"
    inputs = (Topic.RGBD,)
    warm_s = 1.0

    def setup(self) -> None:
        super().setup()
        self.box = self.mailbox(Topic.RGBD)

    def step(self, now_s: float) -> bool:
        return self.box.take() is not None

    def finish(self) -> None:
        log_event(self.context.out_dir, self.name, "finish", str(self.box.stats()["received"]))


class NeverWarm(_Logged):
    """Reads ``sensor/rgbd`` but its warm-up does not end within the tests' bounds (60 s), so
    it never declares its token."""

    name = "neverwarm"
    inputs = (Topic.RGBD,)

    def setup(self) -> None:
        super().setup()
        self.box = self.mailbox(Topic.RGBD)

    def warm_up(self) -> None:
        threading.Event().wait(60.0)  # hung on purpose (bounded); SIGKILL at the stop ends it

    def step(self, now_s: float) -> bool:
        return self.box.take() is not None
