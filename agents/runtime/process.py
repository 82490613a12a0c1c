"""One agent as one OS process: the realtime runtime's agent runner.

``python -m cans.agents.runtime.process --agent NAME --run-dir DIR --config-file F --connect EP ...``

The runner builds the configuration, opens a Zenoh *client* session (scouting off, no listen
endpoint, connecting to the supervisor's router), instantiates the agent class with a
:class:`~cans.agents.runtime.agent.RunContext`, calls :meth:`~cans.agents.runtime.agent.Agent.setup`, declares
:meth:`~cans.agents.runtime.agent.Agent.warm_up` (numba kernels loaded on synthetic input), and only
then declares the liveliness token ``cans/<robot>/alive/<agent>`` (so a token means "subscribed,
ready and warm"), and then loops:

- ``trigger = "rate"``: one :meth:`~cans.agents.runtime.agent.Agent.safe_step` every ``1 / rate_hz``
  seconds (a rate timer: a timed wait on the stop event until the next tick, never a sleep);
- ``trigger = "event"``: wait until a message arrives on any of the agent's subscriptions (or
  ``idle_s`` passes), then step while the agent reports work done.

A message of another kind than the topic carries (:data:`~cans.agents.runtime.messages.TOPIC_MESSAGES`)
is dropped before it reaches the agent and counted by the bus as ``decode:wrong-kind``.
``step(now_s)`` gets the source clock: the newest ``stamp_s`` of any message the agent received
(0 before the first), like the frame time the lockstep runner passes. An agent with
``store = "read"`` finds the latest map dbutil published in shared memory in ``context.store``
before every step; the agent with ``store = "write"`` has its store published after every step
that did work (:mod:`cans.kvdb.shm`, segments ``cans_<run>_<agent>_*``).

A :class:`~cans.agents.runtime.messages.HealthMsg` goes out on ``health/<agent>`` every
``health_period_s`` with the agent's counters, mailbox statistics and the bus's drop count.
An agent that sets the attribute ``finished = True`` (the sensor at the end of a recorded
source) is no longer stepped and reports the state ``finished``: the supervisor's cue for the
ordered stop. An agent whose supervisor died (it was re-parented) stops by itself, so no
process outlives a killed supervisor for longer than one wait. On SIGTERM or SIGINT the runner drains (keeps stepping while input keeps arriving
within ``drain_s``), calls :meth:`~cans.agents.runtime.agent.Agent.finish`, withdraws the token, closes
the session and exits 0. An exception other than a :class:`~cans.config.errors.CansError` is a
bug: it propagates (exit 1) and the supervisor applies the restart policy.

Stack dumps (:func:`enable_stack_dumps`): ``kill -USR1 PID`` writes the stack of every thread
of the agent to its log and lets it run on; a crash in native code (SIGSEGV, SIGABRT, ...)
writes them too. The supervisor sends SIGUSR1 before it kills a hung agent, so its log says
where it hung.
"""

from __future__ import annotations

import argparse
import faulthandler
import inspect
import logging
import os
import re
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "AgentRunner",
    "SignalRelay",
    "agent_bus_config",
    "build_parser",
    "enable_stack_dumps",
    "exit_process",
    "main",
]

_log = logging.getLogger(__name__)
_COUNTER_BAD = re.compile(r"[^A-Za-z0-9_:./\-]")
#: Most consecutive steps in one wake-up of an event-driven agent before health is checked.
_MAX_BURST = 1000


#: The signal that makes a CANS process write every thread's stack to stderr (its log).
STACK_DUMP_SIGNAL = signal.SIGUSR1


def enable_stack_dumps(*, fatal: bool = True) -> bool:
    """Make :data:`STACK_DUMP_SIGNAL` (SIGUSR1) write every thread's Python stack to stderr,
    and with ``fatal`` a fatal signal (SIGSEGV, SIGFPE, SIGABRT, SIGBUS, SIGILL) too, via
    :mod:`faulthandler`.

    The dump is written by the signal handler itself, so it works while the main thread is
    blocked in native code (a Zenoh call, a lock); the process then runs on. Returns False
    (nothing installed) when stderr has no file descriptor, as under some test captures;
    ``faulthandler.unregister(STACK_DUMP_SIGNAL)`` undoes it.
    """
    try:
        sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        return False
    if fatal:
        faulthandler.enable(all_threads=True)
    faulthandler.register(STACK_DUMP_SIGNAL, all_threads=True, chain=False)
    return True


class SignalRelay:
    """Run what a signal should do on a thread of its own, never in the signal handler.

    A Python signal handler runs on the main thread between two bytecodes, possibly while that
    thread holds a lock, for instance the lock of a :class:`threading.Event` it is waiting on
    (``Event.wait`` holds it until the wait proper begins). A handler that calls ``set()`` on
    that event then waits for a lock its own thread holds, forever. A test run caught it with a
    stack dump: an agent whose SIGTERM handler hung in ``Event.set`` inside the runner's
    ``stop.wait``, killed after ``stop_timeout_s``. The supervisor's loop had the same hazard
    (likely the supervisor that once did not react to SIGTERM in CI).

    :meth:`handler` makes a signal handler that only appends to a deque and writes a byte to a
    pipe (no Python-level lock); the relay thread, woken by the pipe, calls the callback.

    Examples
    --------
    >>> stop = threading.Event()
    >>> relay = SignalRelay()
    >>> signal.signal(signal.SIGTERM, relay.handler(lambda signum: stop.set()))  # doctest: +SKIP
    """

    def __init__(self) -> None:
        self._pending: deque[tuple[Callable[[int], None], int]] = deque()
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)
        self._thread = threading.Thread(target=self._relay, name="signal-relay", daemon=True)
        self._thread.start()

    def handler(self, callback: Callable[[int], None]) -> Callable[[int, Any], None]:
        """A signal handler that has ``callback(signum)`` called on the relay thread."""
        if not callable(callback):
            raise TypeError(f"callback: expected a callable, got {type(callback).__name__}")

        def on_signal(signum: int, _frame: Any) -> None:
            self._pending.append((callback, signum))
            try:
                os.write(self._w, b"\0")
            except OSError:  # the pipe is full (a wake-up is pending anyway) or closed
                pass

        return on_signal

    def close(self) -> None:
        """End the relay thread (after the handlers are gone; a late signal is dropped)."""
        w, self._w = self._w, -1
        if w >= 0:
            os.close(w)  # the relay reads end-of-file and ends
            self._thread.join(5.0)

    def _relay(self) -> None:
        while True:
            try:
                data = os.read(self._r, 512)
            except OSError:
                data = b""
            if not data:
                os.close(self._r)
                return
            while self._pending:
                callback, signum = self._pending.popleft()
                try:
                    callback(signum)
                except Exception:  # a callback's bug must not end the relay
                    _log.exception("signal %d: its callback failed", signum)


def agent_bus_config(config: Any, connect: Sequence[str]) -> Any:
    """The :class:`~cans.config.bus.BusConfig` of an agent process: a client with no listen
    endpoint connecting to ``connect`` (the supervisor's router)."""
    from cans.config.bus import BusConfig

    base = config.bus
    return BusConfig(
        robot=base.robot,
        mode="client",
        listen=[],
        connect=list(connect),
        max_message_bytes=base.max_message_bytes,
    )


def _waking_bus_class() -> type:
    from cans.agents.runtime.bus import ZenohBus

    class WakingZenohBus(ZenohBus):
        """A :class:`ZenohBus` whose subscriptions also set :attr:`wake` after each message."""

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            self.wake = threading.Event()
            #: Newest ``stamp_s`` of any message received: the source clock, seconds.
            self.source_time_s = 0.0
            super().__init__(*args, **kwargs)

        def subscribe(self, topic, callback, *, robot=None):  # type: ignore[override]
            wake = self.wake

            def waking(key: str, msg: Any) -> None:
                want = _expected_class(key)
                if want is not None and not isinstance(msg, want):
                    # a valid message of another kind on this topic: garbage for this agent
                    self._count(
                        key,
                        "decode:wrong-kind",
                        f"{type(msg).__name__} on a topic of {want.__name__}",
                    )
                    return
                try:
                    stamp = getattr(msg, "stamp_s", None)
                    if isinstance(stamp, float) and stamp > self.source_time_s:
                        self.source_time_s = stamp
                    callback(key, msg)
                finally:
                    wake.set()

            return super().subscribe(topic, waking, robot=robot)

    return WakingZenohBus


def _expected_class(key: str) -> type | None:
    """The message class the topic of the concrete key ``cans/<robot>/<topic>`` carries."""
    from cans.agents.runtime.messages import TOPIC_MESSAGES, HealthMsg

    parts = key.split("/", 2)
    if len(parts) != 3:
        return None
    topic = parts[2]
    if topic.startswith("health/"):
        return HealthMsg
    return TOPIC_MESSAGES.get(topic)


class StepTimer:
    """``context.timing`` of a realtime agent: ``timer(stage, ms)`` appends a row
    ``<work step>,<stage>,<ms>`` to ``DIR/logs/timing-<agent>.csv``; the runner adds one row
    ``<agent>`` per step that did work. The supervisor merges the files into ``timing.csv``."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "a", encoding="utf-8", buffering=1)
        self.step = 0

    def __call__(self, stage: str, ms: float) -> None:
        if self._f is not None:
            self._f.write(f"{self.step},{stage},{float(ms):.3f}\n")

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def _counter_name(name: str) -> str:
    return _COUNTER_BAD.sub("_", name)[:128] or "_"


class AgentRunner:
    """Drive one agent on a bus until stopped (the loop of the module notes).

    Parameters
    ----------
    agent : Agent
        The agent, constructed on ``bus`` (not yet set up).
    spec : AgentSpec
        Its manifest entry (trigger, rate, idle, health period, drain).
    bus : Bus
        A bus with a ``wake`` :class:`threading.Event` set on every delivered message
        (the runner's own Zenoh bus), or any bus (then event-driven agents step every
        ``idle_s``).
    stop : threading.Event, optional
        Set to stop the loop (signal handlers set it).
    parent_pid : int, optional
        The supervisor's pid, as seen when the process started (default: the parent now). The
        loop stops when the process is re-parented away from it, so it must be taken before
        the token announces the agent: a supervisor killed at that moment is still noticed.
    """

    def __init__(
        self,
        agent: Any,
        spec: Any,
        bus: Any,
        stop: threading.Event | None = None,
        *,
        store_writer: str | None = None,
        parent_pid: int | None = None,
    ):
        self.agent = agent
        self.spec = spec
        self.bus = bus
        self.stop = stop if stop is not None else threading.Event()
        self.store_writer = store_writer
        #: Stop when the parent process (the supervisor) dies and this one is re-parented.
        self.stop_with_parent = True
        self.parent_pid = os.getppid() if parent_pid is None else int(parent_pid)
        self._reader: Any = None
        self._writer: Any = None
        self.wake: threading.Event = getattr(bus, "wake", None) or threading.Event()
        # an event-driven agent sleeps on ``wake`` (up to ``idle_s``): a stop must wake it too
        threading.Thread(target=self._wake_on_stop, name="stop-wakes", daemon=True).start()
        self.state = "starting"
        self.steps = 0
        self.work = 0
        self._token: Any = None
        self._next_health = 0.0
        #: Wall time of the agent's warm-up (``warm_up_ms`` in its health counters), ms.
        self.warm_up_ms = 0.0
        #: Monotonic times of the stop: asked, drained, finished, closed (:meth:`stop_report`).
        self._stop_t: list[float | None] = [None, None, None, None, None]

    # -- health ------------------------------------------------------------------------------
    def counters(self) -> dict[str, int]:
        """The agent's counters, its mailbox statistics and the runner's, flattened."""
        out: dict[str, int] = {
            "steps": self.steps,
            "work": self.work,
            "warm_up_ms": round(self.warm_up_ms),
        }
        try:
            stats = self.agent.stats()
        except Exception:  # an agent's stats must never stop its health reports
            stats = {}
        for k, v in (stats.get("counters") or {}).items():
            if isinstance(v, int) and v >= 0:
                out[_counter_name(str(k))] = v
        for topic, box in (stats.get("inputs") or {}).items():
            for k in ("received", "taken", "dropped"):
                v = box.get(k) if isinstance(box, dict) else None
                if isinstance(v, int) and v >= 0:
                    out[_counter_name(f"{topic}.{k}")] = v
        out["bus_dropped"] = int(self.bus.dropped_total())
        return dict(list(out.items())[:256])

    def publish_health(self) -> None:
        """Publish a HealthMsg now on ``health/<agent>``."""
        from cans.agents.runtime.bus import health_topic
        from cans.agents.runtime.messages import HealthMsg

        msg = HealthMsg(
            agent=self.agent.name, state=self.state, pid=os.getpid(), counters=self.counters()
        )
        self.bus.publish(health_topic(self.agent.name), msg)

    def _health_due(self, now: float) -> None:
        if now >= self._next_health:
            self._next_health = now + self.spec.health_period_s
            self.publish_health()

    def _wake_on_stop(self) -> None:
        self.stop.wait()
        self.wake.set()

    def now_s(self) -> float:
        """The ``now_s`` given to ``step``: the source clock (the newest ``stamp_s`` the agent
        has received, 0 before any), as the lockstep runner gives the frame time; the wall
        clock on a bus that does not track it."""
        t = getattr(self.bus, "source_time_s", None)
        return time.time() if t is None else float(t)

    # -- the shared store ----------------------------------------------------------------------
    def _setup_store_reader(self) -> None:
        """A reading agent's :class:`~cans.kvdb.live.LiveStore` (before the agent's own
        setup, which finds it in ``context.store_source``)."""
        ctx = self.agent.context
        if self.spec.store == "read" and ctx.store is None and self.store_writer:
            from cans.kvdb.live import LiveStore

            out = ctx.out_dir
            self._reader = LiveStore(
                ctx.run_id,
                None if out is None else Path(out) / "map.sqlite",
                ctx.config.kvdb,
                writer=self.store_writer,
            )
            ctx.store_source = self._reader

    def _setup_store(self) -> None:
        """Share a writing agent's store (after the agent's own setup, which makes it)."""
        ctx = self.agent.context
        if self.spec.store == "write":
            store = ctx.store if ctx.store is not None else getattr(self.agent, "store", None)
            if store is None:
                _log.warning("agent %s writes no store: nothing to share", self.agent.name)
                return
            from cans.kvdb.shm import SharedStoreWriter

            self._writer = SharedStoreWriter(ctx.run_id, self.agent.name, store.metrics)
            self._publish_store()

    def _publish_store(self) -> None:
        ctx = self.agent.context
        store = ctx.store if ctx.store is not None else getattr(self.agent, "store", None)
        if self._writer is not None and store is not None:
            self._writer.publish(store)

    def _refresh_store(self) -> None:
        if self._reader is not None:
            self.agent.context.store = self._reader.store()

    def _close_store(self) -> None:
        if self._reader is not None:
            self._reader.close()
        if self._writer is not None:
            self._writer.close()

    # -- stepping ----------------------------------------------------------------------------
    def _step(self) -> bool:
        self.steps += 1
        self._refresh_store()
        timer = self.agent.context.timing
        if isinstance(timer, StepTimer):
            timer.step = self.work + 1
        t0 = time.perf_counter()
        did = bool(self.agent.safe_step(self.now_s()))
        self.work += did
        if did and isinstance(timer, StepTimer):
            timer(self.agent.name, (time.perf_counter() - t0) * 1e3)
        if did and self._writer is not None:
            self._publish_store()
        return did

    def _finished(self) -> bool:
        if self.state != "finished" and getattr(self.agent, "finished", False):
            self.state = "finished"
            self._next_health = 0.0  # report it at once
        return self.state == "finished"

    def _burst(self) -> None:
        for _ in range(_MAX_BURST):
            if self.stop.is_set() or self._finished() or not self._step():
                return
            self._health_due(time.monotonic())  # a long burst still reports its health

    def run(self, *, on_ready: Any = None) -> int:
        """Set up, warm up, declare the token, loop until :attr:`stop` is set, drain, finish.

        Returns the process exit code (0).
        """
        agent, spec = self.agent, self.spec
        self._setup_store_reader()
        agent.setup()
        self._setup_store()
        t0 = time.perf_counter()
        agent.warm_up()  # before the token: the sensor waits for warm consumers
        self.warm_up_ms = (time.perf_counter() - t0) * 1e3
        _log.info("agent %s: warm-up %.1f ms", agent.name, self.warm_up_ms)
        self._token = self.bus.declare_token(agent.name)
        if spec.nice:
            # Only now: the start (or a spare's promotion) runs at full priority, so a niced
            # agent restarts as fast as any; from here on every thread, and the session's
            # autogroup, yield to the others when the cores are short.
            set_niceness(spec.nice, pid=os.getpid())
        self.state = "running"
        if on_ready is not None:
            on_ready()
        period = 1.0 / spec.rate_hz
        next_tick = time.monotonic()
        parent = self.parent_pid
        try:
            while not self.stop.is_set():
                if self.stop_with_parent and os.getppid() != parent:
                    _log.warning("agent %s: the supervisor is gone; stopping", agent.name)
                    break
                now = time.monotonic()
                self._health_due(now)
                if self._finished():
                    self.stop.wait(max(0.0, self._next_health - time.monotonic()))
                    continue
                if spec.trigger == "rate":
                    if now >= next_tick:
                        self._step()
                        next_tick += period
                        if next_tick < now:  # fell behind: skip the missed ticks
                            next_tick = now + period
                    wait = min(next_tick, self._next_health) - time.monotonic()
                    self.stop.wait(max(0.0, wait))
                else:
                    self.wake.clear()
                    self._burst()
                    if self.stop.is_set():
                        break
                    wait = min(spec.idle_s, self._next_health - time.monotonic())
                    self.wake.wait(max(0.0, wait))
            self.state = "stopping"
            self._stop_t[0] = time.monotonic()
            if spec.nice:
                # a stop is not the place to yield: at nice 19 beside two busy processes the
                # query agent got about 1 % of a core and did not stop within 10 s
                _unnice(agent.name)
            self._drain()
            self._stop_t[1] = time.monotonic()
            agent.finish()
            self._publish_store()
            self.state = "stopped"
            self.publish_health()
        finally:
            self._stop_t[2] = time.monotonic()
            if self._token is not None:
                self._token.close()
            agent.close()
            self._stop_t[4] = time.monotonic()
            self._close_store()
        self._stop_t[3] = time.monotonic()
        return 0

    def stop_report(self) -> str:
        """How the stop's time went: drain, finish, close (s), for the log."""
        t = self._stop_t
        if t[0] is None or t[3] is None:
            return "no stop"
        drain = (t[1] or t[0]) - t[0]
        finish = (t[2] or t[0]) - (t[1] or t[0])
        closing = (t[4] or t[2]) - t[2]
        return (
            f"drain {drain:.2f} s, finish {finish:.2f} s, agent.close {closing:.2f} s, "
            f"store close {t[3] - (t[4] or t[2]):.2f} s"
        )

    def _drain(self) -> None:
        """Keep stepping while input keeps arriving within ``drain_s``, for at most
        ``max(10 drain_s, 1 s)``. A producer without inputs (the sensor) does not drain."""
        if self.state == "finished" or self.spec.drain_s <= 0 or not self.spec.inputs:
            return
        deadline = time.monotonic() + max(10 * self.spec.drain_s, 1.0)
        while time.monotonic() < deadline:
            self.wake.clear()
            for _ in range(_MAX_BURST):
                if time.monotonic() >= deadline or not self._step():
                    break
            if not self.wake.wait(self.spec.drain_s):
                return


def build_parser() -> argparse.ArgumentParser:
    """The agent process's command line."""
    p = argparse.ArgumentParser(
        prog="python -m cans.agents.runtime.process", description="Run one CANS agent over Zenoh."
    )
    p.add_argument("--agent", required=True, help="agent name (manifest key)")
    p.add_argument("--run-dir", required=True, type=Path, help="the run folder")
    p.add_argument("--config-file", type=Path, help="TOML configuration (the effective one)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--agent-class", help="'module:Class' instead of the manifest's class")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--run-id", default="run", help="run id (names shared-memory segments)")
    p.add_argument("--source", help="the SRC string of the sensor")
    p.add_argument("--rate", default="1", help="replay rate of a recorded source: 1 or max")
    p.add_argument("--frames", type=int, help="the sensor reads at most this many frames")
    p.add_argument(
        "--resume-stamp-s",
        type=float,
        help="a restarted sensor: the last frame time the run already processed",
    )
    p.add_argument("--log-level", default="WARNING")
    p.add_argument(
        "--standby",
        action="store_true",
        help="a warm spare: import everything and open the session, then wait for a line "
        "'go [JSON]' on stdin before building the agent (EOF: exit 0)",
    )
    return p


def _read_go() -> dict[str, Any] | None:
    """Block until the supervisor writes ``go [JSON]`` on stdin; None on EOF."""
    import json

    line = sys.stdin.readline()
    if not line.startswith("go"):
        return None
    rest = line[2:].strip()
    try:
        extra = json.loads(rest) if rest else {}
    except ValueError:
        extra = {}
    return extra if isinstance(extra, dict) else {}


def main(argv: Sequence[str] | None = None) -> int:
    """Run one agent process; return its exit code (0 after a clean stop, 2 on a known error)."""
    parent_pid = os.getppid()  # before anything slow: the supervisor may die at any moment
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
        format=f"%(asctime)s {args.agent}[%(process)d] %(levelname)s %(name)s: %(message)s",
    )
    enable_stack_dumps()
    stop = threading.Event()
    # stop.set() on the relay's thread: in the handler itself it can deadlock (SignalRelay)
    on_signal = SignalRelay().handler(lambda _signum: stop.set())

    def install() -> None:
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)

    standby = None
    if args.standby:  # a spare keeps the default SIGTERM (die) until it is told to go

        def standby() -> dict[str, Any] | None:
            extra = _read_go()
            if extra is not None:
                install()
            return extra

    else:
        install()
    from cans.config import CansError, load_config

    try:
        config = load_config(args.config_file, args.overrides)
        return run_agent(
            config,
            args.agent,
            run_dir=args.run_dir,
            connect=args.connect or list(config.launch.zenoh.listen),
            agent_class=args.agent_class,
            run_id=args.run_id,
            source=args.source,
            rate=args.rate,
            frames=args.frames,
            resume_stamp_s=args.resume_stamp_s,
            stop=stop,
            standby=standby,
            parent_pid=parent_pid,
        )
    except CansError as exc:
        print(f"agent {args.agent}: error: {exc}", file=sys.stderr)
        return 2


def set_niceness(nice: int, pid: int | None = None) -> None:
    """Make this process (and the threads it starts afterwards) ``nice`` (0..19), or with
    ``pid`` every thread of that process.

    With the kernel's autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``),
    the CPU is shared between sessions first, and every agent runs in a session of its own:
    a process's niceness then only ranks the threads of its own session. So the session's
    autogroup gets the niceness too (``/proc/<pid>/autogroup``), which is what ranks the
    process against the others; without autogroup that file is absent and the threads'
    niceness is what counts. ``os.nice`` adds to the niceness this process inherited; with
    ``pid`` (this process's own included) every thread existing now is set to ``nice``, and
    threads started later inherit it from theirs.
    """
    if pid is None:
        os.nice(int(nice))
    else:
        for tid in os.listdir(f"/proc/{int(pid)}/task"):
            try:
                os.setpriority(os.PRIO_PROCESS, int(tid), int(nice))
            except (ProcessLookupError, PermissionError):
                pass  # a thread that just ended, or not ours
    try:
        with open(f"/proc/{'self' if pid is None else int(pid)}/autogroup", "w") as f:
            f.write(str(int(nice)))
    except OSError:  # no autogroup in this kernel, or not permitted: the threads' niceness counts
        pass


def _unnice(name: str) -> None:
    """Back to niceness 0 (every thread and the autogroup) when the process may raise its
    priority again (root, or ``RLIMIT_NICE``); otherwise it stops at its niceness."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
    except OSError:
        _log.info("agent %s: stays niced while stopping (not permitted)", name)
        return
    set_niceness(0, pid=os.getpid())


def run_agent(
    config: Any,
    name: str,
    *,
    run_dir: Path,
    connect: Sequence[str],
    agent_class: str | None = None,
    run_id: str = "run",
    source: str | None = None,
    rate: str = "1",
    frames: int | None = None,
    resume_stamp_s: float | None = None,
    stop: threading.Event | None = None,
    standby: Any = None,
    parent_pid: int | None = None,
) -> int:
    """Run agent ``name`` of ``config.launch`` until ``stop`` is set; return 0.

    With ``standby`` (a callable), the class is imported and the session opened first, a
    throwaway instance warmed up (:func:`_warm_spare`), the token ``<name>-standby`` declared,
    then ``standby()`` blocks until the agent is needed and returns extra settings
    (``resume_stamp_s``), or None to exit at once (return 0): a warm spare.

    The context carries ``runtime = "realtime"``, ``rate``, ``agent_spec``, and when
    given ``frames`` (the sensor's frame limit) and ``resume_stamp_s`` (a restarted sensor:
    the newest frame time the run has already processed). ``parent_pid``: see
    :class:`AgentRunner`.

    Raises
    ------
    ConfigError
        Unknown agent, unimportable class.
    BusError
        The session cannot be opened.
    """
    from cans.agents.runtime.agent import RunContext
    from cans.agents.runtime.manifest import resolve_agent_class
    from cans.config.errors import ConfigError
    from cans.config.launch import AgentSpec

    spec = config.launch.agents.get(name)
    if spec is None:
        if agent_class is None:
            raise ConfigError(
                f"agent {name!r} is not in the manifest (agents: {sorted(config.launch.agents)})"
            )
        spec = AgentSpec()
    if agent_class is not None:
        spec = spec.model_copy(update={"agent_class": agent_class})
    cls = resolve_agent_class(name, spec)
    timer = StepTimer(Path(run_dir) / "logs" / f"timing-{name}.csv")
    mission = None
    if (Path(run_dir) / "mission.toml").is_file():  # cans run --mode realtime --mission FILE
        from cans.config.mission import load_mission

        mission = load_mission(Path(run_dir) / "mission.toml")
    context = RunContext(
        config=config,
        out_dir=Path(run_dir),
        run_id=run_id,
        store=None,
        source=source,
        runtime="realtime",
        rate=rate,
        agent_spec=spec,
        timing=timer,
        frames=frames,
        resume_stamp_s=resume_stamp_s,
        mission=mission,
    )
    kwargs: dict[str, Any] = {}
    try:
        if "pace" in inspect.signature(cls).parameters:  # the sensor's replay rate
            kwargs["pace"] = rate
    except (TypeError, ValueError):
        pass
    bus_cls = _waking_bus_class()
    with bus_cls(agent_bus_config(config, connect)) as bus:
        if standby is not None:
            _warm_spare(cls, bus, context, kwargs)
            warm = bus.declare_token(f"{name}-standby")  # "a warm spare of <name> is ready"
            extra = standby()
            warm.close()
            if extra is None:
                return 0
            stamp = extra.get("resume_stamp_s")
            if isinstance(stamp, (int, float)):
                context.resume_stamp_s = float(stamp)
        agent = cls(bus, context, **kwargs)
        if getattr(agent, "name", None) != name:
            try:
                agent.name = name  # the manifest key names the token and health topic
            except AttributeError:
                raise ConfigError(
                    f"agent {name!r}: cannot set the name of {cls.__name__}"
                ) from None
        writer = config.launch.store_writer()
        try:
            runner = AgentRunner(agent, spec, bus, stop, store_writer=writer, parent_pid=parent_pid)
            code = runner.run()
        finally:
            timer.close()
        t_close = time.monotonic()
        # the work is done and reported: closing the session and the interpreter's exit
        # must not hold the stop (SIGKILL after stop_timeout_s would count as a failure)
        _exit_watchdog(name, min(5.0, spec.stop_timeout_s / 2), code)
    asked = runner._stop_t[0]
    if asked is not None:
        total = time.monotonic() - asked
        log = _log.warning if total > 1.0 else _log.info
        log(
            "agent %s: stopped in %.2f s (%s, session %.2f s)",
            name,
            total,
            runner.stop_report(),
            time.monotonic() - t_close,
        )
    return code


def _exit_watchdog(name: str, seconds: float, code: int) -> None:
    """End this process with ``code`` if it is still alive ``seconds`` from now (a daemon
    thread: a normal exit before then leaves no trace). Once, in CI, a promoted spare that
    had finished did not exit within 10 s of SIGTERM, with an empty log; if that comes back,
    this turns it into a clean exit and a log line saying where the time went."""

    def fire() -> None:
        time.sleep(seconds)
        _log.warning(
            "agent %s: still not exited %.1f s after it finished (session close or "
            "interpreter exit hanging); exiting now",
            name,
            seconds,
        )
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)

    threading.Thread(target=fire, name="exit-watchdog", daemon=True).start()


def _warm_spare(cls: type, bus: Any, context: Any, kwargs: dict[str, Any]) -> None:
    """A spare loads the agent's kernels before its standby token: ``warm_up`` of a throwaway
    instance (never set up), when the class has a warm-up of its own. The promoted agent's own
    ``warm_up`` then finds them loaded and costs milliseconds, not seconds."""
    import dataclasses

    from cans.agents.runtime.agent import Agent

    if getattr(cls, "warm_up", Agent.warm_up) is Agent.warm_up:
        return
    t0 = time.perf_counter()
    shadow = cls(bus, dataclasses.replace(context), **kwargs)
    try:
        shadow.warm_up()
    finally:
        shadow.close()
    _log.info("spare of %s: warm-up %.1f ms", cls.__name__, (time.perf_counter() - t0) * 1e3)


def exit_process(code: int) -> None:
    """End the agent process with ``code`` now, without the interpreter's finalisation.

    Everything the agent had to do is done when :func:`main` returns: the store and the
    health report are published, the token withdrawn, the sessions closed, the log written.
    What the finalisation would still do is collect the whole heap (NumPy, Numba, the
    store) and run the destructors of the Zenoh objects. On a loaded machine that is where
    stops hung: the query agent's stack dump said ``Garbage-collecting`` with no Python frame,
    and it was SIGKILLed after ``stop_timeout_s``. A Zenoh callback thread that wants the GIL
    while the collector drops a Zenoh object can also deadlock there, and no Python thread
    (the exit watchdog included) runs during the finalisation. So the logs are flushed and the
    process ends with ``os._exit``.
    """
    try:
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(int(code))


if __name__ == "__main__":  # pragma: no cover
    exit_process(main())
