"""The skeleton every agent shares, whichever runtime drives it.

An agent is a small object with typed inputs (bus subscriptions, usually one-slot
:class:`~cans.agents.runtime.bus.LatestValue` mailboxes: the thesis's "taking the last produced set of
data"), outputs (publishes) and a :meth:`Agent.step` that does one unit of work when its inputs
are ready. Two runtimes drive the same agent code:

- ``lockstep`` (:mod:`cans.agents.runtime.lockstep`): one process, an :class:`~cans.agents.runtime.bus.InProcessBus`,
  the runner calls ``step`` of each agent in a fixed order once per frame — deterministic;
- ``realtime`` (:mod:`cans.agents.runtime.supervisor`): each agent in its own OS process on a
  :class:`~cans.agents.runtime.bus.ZenohBus`, stepping at its own rate (``rate_hz``) or whenever input
  is pending (``rate_hz is None``).

Agents never die of bad input: the bus drops undecodable messages before they reach an agent,
and :meth:`Agent.safe_step` counts and logs (once per kind) a :class:`CansError` raised while
handling a well-formed but unusable message.
"""

from __future__ import annotations

import logging
import threading
from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

from cans.agents.runtime.bus import Bus, InProcessBus, LatestValue
from cans.config import CansConfig, CansError

__all__ = ["Agent", "MessageQueue", "RunContext"]

_log = logging.getLogger(__name__)


@dataclass
class RunContext:
    """What a run shares with its agents.

    Attributes
    ----------
    config : CansConfig
        The effective configuration.
    out_dir : Path or None
        The run folder (outputs, ``map.sqlite``); None for agents that write nothing.
    run_id : str
        Unique per run (names shared-memory segments).
    store : object or None
        The map: in lockstep the :class:`~cans.kvdb.store.Store` itself (written only by dbutil);
        in realtime a read-only view or None (each agent attaches its own).
    source : str or None
        The ``SRC`` string of the sensor.
    runtime : {"lockstep", "realtime"}
        Which runtime drives the agents.
    rate : str
        Replay rate of a recorded source, ``"1"`` or ``"max"`` (realtime).
    agent_spec : AgentSpec or None
        The agent's manifest entry (realtime).
    timing : callable or None
        ``timing(stage, ms)`` receives the time of each stage an agent times.
    frames : int or None
        The sensor reads at most this many frames (realtime; lockstep limits its source).
    resume_stamp_s : float or None
        A restarted sensor skips the frames up to this stamp (s).
    frame_source : Source or None
        An open source for the sensor (lockstep: the runner's, possibly a read-ahead wrapper);
        None: the sensor opens ``source``.
    imaging_prefetch : ImagingPrefetcher or None
        The lockstep read-ahead whose results the imaging agent takes.
    features_sink : callable or None
        ``features_sink(stamp_s, features)`` receives every frame's features
        (``cans run --dump-features``).
    resume_trajectory : bool
        The slam agent continues an existing ``trajectory.tum`` from its last pose.
    store_source : LiveStore or None
        A realtime reader's view of the shared store, made by the agent process.
    mission : MissionFile or None
        The mission the mission agent carries out (``cans run --mission FILE``).
    """

    config: CansConfig
    out_dir: Path | None = None
    run_id: str = "run"
    store: Any = None
    source: str | None = None
    runtime: Literal["lockstep", "realtime"] = "lockstep"
    rate: str = "1"
    agent_spec: Any = None
    timing: Callable[[str, float], None] | None = None
    frames: int | None = None
    resume_stamp_s: float | None = None
    frame_source: Any = None
    imaging_prefetch: Any = None
    features_sink: Callable[[float, list], None] | None = None
    resume_trajectory: bool = True
    store_source: Any = None
    mission: Any = None


class MessageQueue:
    """A bounded FIFO of every message on a topic, for inputs where none may be skipped
    (IMU samples, buffer entries). Thread-safe; when full the oldest is dropped and counted.

    Attributes
    ----------
    received, dropped : int
        Messages put in, and messages pushed out unread because the queue was full.
    """

    def __init__(self, maxlen: int = 10000) -> None:
        self._items: deque[Any] = deque()
        self._lock = threading.Lock()
        self.maxlen = int(maxlen)
        self.received = 0
        self.dropped = 0
        self.taken = 0
        self.subscription: Any = None

    def __call__(self, key: str, msg: Any) -> None:
        with self._lock:
            if len(self._items) >= self.maxlen:
                self._items.popleft()
                self.dropped += 1
            self._items.append(msg)
            self.received += 1

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def drain(self) -> list[Any]:
        """Every queued message, oldest first; the queue is emptied."""
        with self._lock:
            out = list(self._items)
            self._items.clear()
            self.taken += len(out)
            return out

    def stats(self) -> dict[str, int]:
        """``{"received", "taken", "dropped", "pending"}``."""
        with self._lock:
            return {
                "received": self.received,
                "taken": self.taken,
                "dropped": self.dropped,
                "pending": len(self._items),
            }

    def close(self) -> None:
        """Undeclare the subscription feeding this queue."""
        if self.subscription is not None:
            self.subscription.close()


class Agent(ABC):
    """Base class of every agent (module docstring).

    Subclasses set :attr:`name`, subscribe in :meth:`setup` (use :meth:`mailbox`), do their work
    in :meth:`step`, and flush in :meth:`finish`.
    """

    #: Agent name (liveliness token ``cans/<robot>/alive/<name>``, manifest key).
    name: ClassVar[str] = "agent"
    #: Topics read and written (for the launch manifest check).
    inputs: ClassVar[tuple[str, ...]] = ()
    outputs: ClassVar[tuple[str, ...]] = ()

    def __init__(self, bus: Bus, context: RunContext) -> None:
        self.bus = bus
        self.context = context
        self.config = context.config
        self.counters: Counter[str] = Counter()
        self._mailboxes: dict[str, Any] = {}
        self._logged: set[str] = set()

    def mailbox(self, topic: str) -> LatestValue[Any]:
        """Subscribe a one-slot latest-value mailbox to ``topic`` (once per topic)."""
        box = self._mailboxes.get(topic)
        if box is None:
            box = self.bus.latest(topic)
            self._mailboxes[topic] = box
        return box

    def queue(self, topic: str, maxlen: int = 10000) -> MessageQueue:
        """Subscribe a :class:`MessageQueue` (every message kept, in order) to ``topic``."""
        box = self._mailboxes.get(topic)
        if box is None:
            box = MessageQueue(maxlen)
            box.subscription = self.bus.subscribe(topic, box)
            self._mailboxes[topic] = box
        return box

    def setup(self) -> None:  # noqa: B027 - optional hook
        """Declare subscriptions and queryables."""

    def warm_up(self) -> None:  # noqa: B027 - optional hook
        """Load what the first :meth:`step` would otherwise load (numba kernels from their
        cache, lazily imported modules), on synthetic input, before the agent declares itself
        ready.

        The realtime runner calls it after :meth:`setup` and before the liveliness token (a
        token means "subscribed, ready and warm"), and a warm spare calls it, on an instance of
        its own, before its standby token. It must leave no trace in the run: no publishing on
        the agent's bus, no store or file writes, no counters, no change to the agent's state
        (work on private objects: a throwaway pipeline, store or agent on an
        :class:`~cans.agents.runtime.bus.InProcessBus` of its own). The default does nothing.
        """

    @contextmanager
    def _shadow(self, store: Any = None) -> Iterator[Agent]:
        """A set-up twin of this agent on a private :class:`InProcessBus` (its own network, so
        nothing it publishes leaves it), with ``store`` and no run folder, for a
        :meth:`warm_up` that steps the real code path on synthetic messages."""
        bus = InProcessBus(self.config.bus)
        ctx = RunContext(config=self.config, store=store, resume_trajectory=False)
        twin = type(self)(bus, ctx)
        try:
            twin.setup()
            yield twin
        finally:
            twin.close()
            bus.close()

    @abstractmethod
    def step(self, now_s: float) -> bool:
        """Do one unit of work if the inputs allow; return True when something was done."""

    def finish(self) -> None:  # noqa: B027 - optional hook
        """Flush state at the end of a run (end of source or shutdown)."""

    def safe_step(self, now_s: float) -> bool:
        """:meth:`step`, with a :class:`CansError` counted and logged once per kind, not raised."""
        try:
            return self.step(now_s)
        except CansError as exc:
            kind = type(exc).__name__
            self.counters[f"error:{kind}"] += 1
            if kind not in self._logged:
                self._logged.add(kind)
                _log.warning("agent %s: %s (further %s errors are counted)", self.name, exc, kind)
            return False

    def stats(self) -> dict[str, Any]:
        """Counters and mailbox statistics (received, taken, dropped) for summaries."""
        return {
            "counters": dict(sorted(self.counters.items())),
            "inputs": {t: box.stats() for t, box in sorted(self._mailboxes.items())},
        }

    def close(self) -> None:
        """Undeclare every subscription made through :meth:`mailbox`."""
        for box in self._mailboxes.values():
            box.close()
        self._mailboxes.clear()
