"""The supervisor of the realtime runtime: agents as OS processes, watched, restarted, stopped.

:func:`run_realtime` (``cans launch``, ``cans run --mode realtime``) removes what dead runs of
the same robot left in ``/dev/shm`` (one log line per run), takes the run's lease there
(:mod:`cans.agents.runtime.segments`), starts the run's Zenoh *router* as a child process on the
manifest's ``launch.zenoh.listen`` endpoints (:mod:`cans.agents.runtime.router`) and connects
to it as a client without shared memory, writes the effective configuration to
``DIR/config.toml``, and starts every enabled agent of the manifest as its own process
(``python -m cans.agents.runtime.process``, a new session and process group, output in
``DIR/logs/<agent>.log``); each agent connects to the router as a client.

Watching. An agent is ``starting`` until its liveliness token ``cans/<robot>/alive/<agent>``
appears (then ``running``); a token that does not appear within ``startup_timeout_s``, or a
running agent's token that stays gone for ``liveliness_timeout_s`` (a hung or cut-off process),
gets the process group killed: first SIGUSR1, which makes the agent write every thread's stack
to its log (:func:`cans.agents.runtime.process.enable_stack_dumps`), and SIGKILL
:data:`STACK_DUMP_WAIT_S` later. Process exits are seen at once (SIGCHLD wakes the loop).
``kill -USR1`` on the supervisor writes its own stacks to its stderr.

Restarting. Once an agent runs, a warm spare of it is started (``standby = true``, the default:
``python -m cans.agents.runtime.process ... --standby`` imports everything, opens its session and waits
for a line ``go`` on its stdin); a restart promotes the spare, so it skips the interpreter start
and the imports, and a new spare is started once the agent runs again. When an agent exits,
its policy decides: ``never`` leaves it ``exited`` (code 0)
or ``failed``; ``on-failure`` restarts it after a non-zero exit or a signal; ``always`` after
any exit. At most ``max_restarts`` restarts happen within ``restart_window_s`` (then the agent
is ``failed`` for good); the k-th restart within the window waits
``min(backoff_initial_s * 2**k, backoff_max_s)``. Before a restart the dead agent's
shared-memory segments (``cans_<run>_<agent>_*``, :func:`cans.kvdb.shm.cleanup_agent`) are
removed.

``DIR/agents.json`` is rewritten atomically (temporary file + ``os.replace``) on every change:
``{agent: {"pid", "restarts", "state", "last_exit", "restart_s", "spare_pid"}}`` where
``last_exit`` is the last exit code (negative: killed by that signal), ``restart_s`` the time
from the last exit to the new token and ``spare_pid`` the warm spare's process.

Stopping. On SIGINT/SIGTERM, or when ``launch.finish_agent`` (the sensor) reports the health
state ``finished`` (end of a recorded source), the agents of ``launch.stop_order`` are stopped
one after the other -- SIGTERM, the agent drains its inputs and calls ``finish`` (dbutil flushes
the buffer and commits), exit awaited up to ``stop_timeout_s`` -- and then all others together;
stragglers get SIGUSR1 (their stacks in their logs) and are killed. Finally the router is
stopped, every segment of the run is removed (the store's, :func:`cans.kvdb.shm.cleanup_run`,
and Zenoh's that no process holds any more), the lease is given up, and ``summary.json`` is
written (frames = ``slam/state``
messages seen, rates, restarts, the agents' last health counters and drops); the agents write
the rest of the run's files themselves (slam ``trajectory.tum``, dbutil ``map.sqlite`` and
``map.json``; the supervisor writes ``map.json`` from ``map.sqlite`` if dbutil could not).
"""

from __future__ import annotations

import faulthandler
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cans.agents.runtime.process import STACK_DUMP_SIGNAL, SignalRelay, enable_stack_dumps
from cans.agents.runtime.run_folder import (
    merge_timing_logs,
    write_json_atomic,
    write_map_json,
    write_summary,
)
from cans.config import CansConfig, config_to_toml
from cans.config.errors import ConfigError, InputError
from cans.config.launch import AgentSpec

__all__ = [
    "AgentProc",
    "Supervisor",
    "check_agent_endpoints",
    "new_run_id",
    "run_realtime",
    "with_loop_agent",
    "with_mission_agent",
]

_log = logging.getLogger(__name__)

#: Seconds between the SIGUSR1 that makes a hung agent write its stacks and its SIGKILL.
STACK_DUMP_WAIT_S = 0.25
#: Longest wait for the run's router to open its session, s (imports included, loaded host).
ROUTER_START_TIMEOUT_S = 60.0
#: Seconds between two looks at the Zenoh segments the run's processes map (the lease).
SEGMENT_RECORD_PERIOD_S = 2.0


def _read_line(stream: Any, timeout_s: float) -> str:
    """One line of a child's stdout within ``timeout_s`` ("" on timeout or end of file)."""
    import select

    buf = b""
    deadline = time.monotonic() + timeout_s
    fd = stream.fileno()
    while not buf.endswith(b"\n"):
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([fd], [], [], left)[0]:
            break
        chunk = os.read(fd, 1)
        if not chunk:
            break
        buf += chunk
    return buf.decode("utf-8", "replace").strip()


def new_run_id() -> str:
    """A fresh run id: letters, digits and ``-`` (valid in shared-memory segment names)."""
    return time.strftime("%Y%m%d-%H%M%S") + "-" + uuid.uuid4().hex[:6]


@dataclass
class _Arrivals:
    """How many messages of a topic arrived, and when the first and the last did (monotonic s)."""

    count: int = 0
    first: float | None = None
    last: float | None = None

    def note(self, now: float) -> None:
        self.count += 1
        if self.first is None:
            self.first = now
        self.last = now

    def rate(self) -> float:
        """Messages per second between the first and the last (0 with fewer than two)."""
        span = 0.0 if self.first is None or self.last is None else self.last - self.first
        return round((self.count - 1) / span, 3) if span > 0 else 0.0


@dataclass
class AgentProc:
    """The supervisor's record of one agent."""

    name: str
    spec: AgentSpec
    proc: subprocess.Popen | None = None
    spare: subprocess.Popen | None = None
    state: str = "pending"
    restarts: int = 0
    last_exit: int | None = None
    alive: bool = False
    started_at: float = 0.0
    exited_at: float | None = None
    token_lost_at: float | None = None
    next_start_at: float | None = None
    restart_s: float | None = None
    #: When the ordered stop sent SIGTERM (monotonic s), and how long the exit then took, s.
    stop_asked_at: float | None = None
    stop_s: float | None = None
    exits: int = 0
    killing: bool = False
    kill_at: float | None = None  # when the SIGKILL that follows a stack-dump request is due
    restart_times: deque = field(default_factory=deque)
    delays: list[float] = field(default_factory=list)
    health: dict[str, Any] = field(default_factory=dict)

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def as_json(self) -> dict[str, Any]:
        return {
            "pid": self.pid,
            "restarts": self.restarts,
            "state": self.state,
            "last_exit": self.last_exit,
            "restart_s": None if self.restart_s is None else round(self.restart_s, 4),
            "stop_s": None if self.stop_s is None else round(self.stop_s, 4),
            "spare_pid": None if self.spare is None else self.spare.pid,
        }


def check_agent_endpoints(launch: Any) -> None:
    """Refuse to start when an agent's own endpoint (``listen``, e.g. the query agent's) is
    already bound on this host, as the router's own port is: otherwise that agent would
    answer through the router only, and clients trying its endpoint first (``cans query``)
    would reach whoever holds it, such as another run's query agent.

    Raises
    ------
    ConfigError
        Names the agent, the endpoint and the way out.
    """
    import socket

    for name, spec in launch.enabled().items():
        for ep in spec.listen:
            proto, _, rest = ep.partition("/")
            if proto not in ("tcp", "udp"):
                continue  # nothing to try beforehand
            host, _, port = rest.split("#", 1)[0].split("?", 1)[0].rpartition(":")
            host = host.strip("[]")
            try:
                family = socket.AF_INET6 if ":" in host else socket.AF_INET
                kind = socket.SOCK_STREAM if proto == "tcp" else socket.SOCK_DGRAM
                with socket.socket(family, kind) as sock:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    sock.bind((host, int(port)))
            except (OSError, ValueError) as exc:
                raise ConfigError(
                    f"launch.agents.{name}.listen: cannot listen on {ep} ({exc}); is another "
                    "run on this host using it? Give this run another port, or listen = [] "
                    "to answer through the router only"
                ) from None


class Supervisor:
    """Start, watch, restart and stop the agents of ``config.launch`` (module notes).

    Parameters
    ----------
    config : CansConfig
        The effective configuration (the manifest is ``config.launch``).
    out_dir : path
        The run folder (created).
    source : str, optional
        The sensor's ``SRC``.
    rate : str
        ``"1"`` (recorded timestamps) or ``"max"``.
    run_id : str, optional
        Default: :func:`new_run_id`.
    env : mapping, optional
        Extra environment variables of the agent processes.
    python : str
        The interpreter of the agent processes.
    """

    def __init__(
        self,
        config: CansConfig,
        out_dir: str | os.PathLike[str],
        *,
        source: str | None = None,
        rate: str = "1",
        run_id: str | None = None,
        env: Mapping[str, str] | None = None,
        python: str = sys.executable,
        frames: int | None = None,
    ) -> None:
        from cans.agents.runtime.manifest import validate_manifest

        if not isinstance(config, CansConfig):
            raise InputError(f"config: expected a CansConfig, got {type(config).__name__}")
        if rate not in ("1", "max"):
            raise InputError(f"rate: expected '1' or 'max', got {rate!r}")
        config = with_loop_agent(config)
        validate_manifest(config.launch)
        if run_id is not None:
            from cans.kvdb.shm import segment_prefix

            segment_prefix(run_id, "x")  # letters, digits, '.', '-'; raises InputError
        self.config = config
        self.launch = config.launch
        self.out_dir = Path(out_dir)
        self.source = source
        self.rate = rate
        if frames is not None and (not isinstance(frames, int) or frames < 1):
            raise InputError(f"frames: expected an integer >= 1, got {frames!r}")
        self.frames = frames
        self._last_stamp: float | None = None
        self.run_id = run_id or new_run_id()
        self.env = dict(env or {})
        self.python = python
        self.agents = {n: AgentProc(n, s) for n, s in self.launch.enabled().items()}
        self.stop_requested = threading.Event()
        self.wake = threading.Event()
        self._relay: Any = (
            None  # turns the signals into events (cans.agents.runtime.process.SignalRelay)
        )
        self.finished_source = threading.Event()
        self.stopping = False
        self._events: deque = deque()
        self._lock = threading.Lock()
        self._states = _Arrivals()  # slam/state messages seen
        self._imaged = _Arrivals()  # imaging/features messages seen
        self._t0 = 0.0
        self.bus: Any = None
        self.router: subprocess.Popen | None = None
        self._lease: Any = None
        self._next_record = 0.0
        #: What the run did in /dev/shm (``summary.json``: ``shared_memory``).
        self.shm_report: dict[str, Any] = {
            "dead_runs_cleaned": 0,
            "zenoh_segments": [],
            "removed": 0,
            "in_use": [],
            "refused": [],
            "left": [],
        }
        self.reason = ""

    # -- files ---------------------------------------------------------------------------------
    def write_agents_json(self) -> None:
        """Rewrite ``DIR/agents.json`` atomically, then announce it on ``health/supervisor``.

        The announcement is a :class:`~cans.agents.runtime.messages.HealthMsg` (agent ``supervisor``)
        whose counters are ``<agent>.pid``, ``<agent>.restarts`` and ``<agent>.exits``, so a
        watcher can wait for a change instead of polling the file.
        """
        write_json_atomic(
            self.out_dir / "agents.json", {n: a.as_json() for n, a in self.agents.items()}
        )
        if self.bus is None or self.bus.closed:
            return
        from cans.agents.runtime.bus import health_topic
        from cans.agents.runtime.messages import HealthMsg

        counters = {}
        for n, a in self.agents.items():
            counters[f"{n}.pid"] = a.pid or 0
            counters[f"{n}.restarts"] = a.restarts
            counters[f"{n}.exits"] = a.exits
        state = "stopping" if self.stopping else "running"
        try:
            self.bus.publish(
                health_topic("supervisor"),
                HealthMsg(agent="supervisor", state=state, pid=os.getpid(), counters=counters),
            )
        except Exception as exc:  # the file is what counts; the announcement is a courtesy
            _log.debug("health/supervisor not published: %s", exc)

    # -- bus callbacks (Zenoh threads): queue and wake -----------------------------------------
    def _on_token(self, _robot: str, agent: str, alive: bool) -> None:
        with self._lock:
            self._events.append(("token", agent, alive, time.monotonic()))
        self.wake.set()

    def _on_health(self, _key: str, msg: Any) -> None:
        with self._lock:
            self._events.append(("health", msg.agent, msg, time.monotonic()))
        if msg.agent == self.launch.finish_agent and msg.state == "finished":
            self.finished_source.set()
        self.wake.set()

    def _on_state(self, _key: str, msg: Any) -> None:
        stamp = getattr(msg, "stamp_s", None)
        if not isinstance(stamp, float):
            return  # another kind of message on slam/state: garbage, not a state
        with self._lock:
            self._states.note(time.monotonic())
            self._last_stamp = stamp

    def _on_features(self, _key: str, _msg: Any) -> None:
        with self._lock:
            self._imaged.note(time.monotonic())

    # -- processes -----------------------------------------------------------------------------
    def _command(self, a: AgentProc) -> list[str]:
        cmd = [
            self.python,
            "-m",
            "cans.agents.runtime.process",
            "--agent",
            a.name,
            "--run-dir",
            str(self.out_dir),
            "--config-file",
            str(self.out_dir / "config.toml"),
            "--run-id",
            self.run_id,
            "--rate",
            self.rate,
        ]
        for ep in self.launch.zenoh.listen:
            cmd += ["--connect", ep]
        if self.source is not None:
            cmd += ["--source", self.source]
        if self.frames is not None:
            cmd += ["--frames", str(self.frames)]
        if a.restarts and self._last_stamp is not None:
            cmd += ["--resume-stamp-s", repr(self._last_stamp)]
        return cmd

    def _popen(self, a: AgentProc, cmd: list[str], stdin: Any) -> subprocess.Popen:
        logs = self.out_dir / "logs"
        logs.mkdir(exist_ok=True)
        env = {**os.environ, **self.env}
        with open(logs / f"{a.name}.log", "ab") as log:
            return subprocess.Popen(
                cmd,
                stdin=stdin,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,  # its own session and process group
            )

    def _spawn_spare(self, a: AgentProc) -> None:
        """Start a warm spare of ``a`` (``--standby``) if its manifest entry wants one."""
        if self.stopping or not a.spec.has_spare:
            return
        if a.spare is not None and a.spare.poll() is None:
            return
        a.spare = self._popen(a, [*self._command(a), "--standby"], subprocess.PIPE)

    def _promote_spare(self, a: AgentProc) -> bool:
        """Turn the spare into the agent (``go``); False when there is no live spare."""
        spare, a.spare = a.spare, None
        if spare is None or spare.poll() is not None:
            return False
        extra = {"resume_stamp_s": self._last_stamp}
        try:
            spare.stdin.write(("go " + json.dumps(extra) + "\n").encode())
            spare.stdin.flush()
            spare.stdin.close()
        except (BrokenPipeError, OSError):
            spare.kill()
            spare.wait(5)
            return False
        a.proc = spare
        return True

    def _drop_spare(self, a: AgentProc) -> None:
        spare, a.spare = a.spare, None
        if spare is None:
            return
        try:
            spare.stdin.close()  # EOF: the spare exits 0
        except OSError:
            pass
        try:
            spare.wait(self.launch.kill_timeout_s)
        except subprocess.TimeoutExpired:
            _log.error("the spare of %s did not exit on EOF: killed (its stacks: its log)", a.name)
            self._kill_straggler(spare)

    def _spawn(self, a: AgentProc, now: float) -> None:
        if not self._promote_spare(a):
            a.proc = self._popen(a, self._command(a), subprocess.DEVNULL)
        a.state = "starting"
        a.alive = False
        a.killing = False
        a.kill_at = None
        a.started_at = now
        a.token_lost_at = None
        a.next_start_at = None
        _log.info("started %s (pid %d)", a.name, a.proc.pid)

    def _signal(self, a: AgentProc, sig: int) -> None:
        if a.proc is None or a.proc.poll() is not None:
            return
        try:
            os.killpg(a.proc.pid, sig)
        except ProcessLookupError:
            pass

    def _kill_hung(self, a: AgentProc, now: float) -> None:
        """Ask the hung agent for its stacks (SIGUSR1, written to its log); :meth:`_check`
        sends the SIGKILL :data:`STACK_DUMP_WAIT_S` later."""
        self._signal(a, STACK_DUMP_SIGNAL)
        a.killing = True
        a.kill_at = now + STACK_DUMP_WAIT_S

    def _kill_straggler(self, proc: subprocess.Popen) -> None:
        """SIGUSR1 (its stacks to its log), then SIGKILL the process group of ``proc`` and reap
        it (blocking: used while stopping)."""
        for sig in (STACK_DUMP_SIGNAL, signal.SIGKILL):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                proc.wait(
                    STACK_DUMP_WAIT_S if sig == STACK_DUMP_SIGNAL else self.launch.kill_timeout_s
                )
                break
            except subprocess.TimeoutExpired:
                if sig == signal.SIGKILL:
                    raise

    def _cleanup_segments(self, agent: str | None) -> list[str]:
        from cans.kvdb import shm

        try:
            if agent is None:
                return shm.cleanup_run(self.run_id)
            return shm.cleanup_agent(self.run_id, agent)
        except InputError as exc:  # a name that cannot own segments
            _log.debug("segment cleanup skipped: %s", exc)
            return []

    def _on_exit(self, a: AgentProc, now: float) -> None:
        rc = a.proc.returncode
        a.last_exit = rc
        a.exits += 1
        a.exited_at = now
        a.alive = False
        if self.stopping:
            a.state = "stopped" if rc == 0 else "failed"
            return
        spec = a.spec
        failure = rc != 0
        restart = spec.restart == "always" or (spec.restart == "on-failure" and failure)
        if not restart:
            a.state = "failed" if failure else "exited"
            _log.warning("%s exited with %s; policy %s: not restarted", a.name, rc, spec.restart)
            return
        while a.restart_times and a.restart_times[0] < now - spec.restart_window_s:
            a.restart_times.popleft()
        if len(a.restart_times) >= spec.max_restarts:
            a.state = "failed"
            _log.error(
                "%s exited with %s: %d restarts within %.0f s, giving up",
                a.name,
                rc,
                len(a.restart_times),
                spec.restart_window_s,
            )
            return
        delay = min(spec.backoff_initial_s * 2 ** len(a.restart_times), spec.backoff_max_s)
        a.delays.append(delay)
        a.next_start_at = now + delay
        a.state = "backoff"
        removed = self._cleanup_segments(a.name)
        _log.warning(
            "%s exited with %s; restart in %.3f s (removed %d segments)",
            a.name,
            rc,
            delay,
            len(removed),
        )

    def _handle_events(self, now: float) -> bool:
        changed = False
        with self._lock:
            events, self._events = list(self._events), deque()
        for ev in events:
            kind, name = ev[0], ev[1]
            a = self.agents.get(name)
            if a is None:
                continue
            if kind == "token":
                alive = ev[2]
                if alive and a.running():
                    a.alive = True
                    a.token_lost_at = None
                    if a.state in ("starting", "running"):
                        if a.state == "starting" and a.exited_at is not None:
                            a.restart_s = ev[3] - a.exited_at
                        a.state = "running"
                        changed = True
                        self._spawn_spare(a)
                elif not alive:
                    a.alive = False
                    if a.running() and a.state == "running":
                        a.token_lost_at = ev[3]
            elif kind == "health":
                msg = ev[2]
                a.health = {"state": msg.state, "pid": msg.pid, "counters": dict(msg.counters)}
                if msg.state == "finished" and a.state == "running":
                    a.state = "finished"
                    changed = True
        return changed

    def _check(self, now: float) -> tuple[bool, float]:
        """Reap exits, enforce timeouts, start due restarts; return (changed, next deadline)."""
        changed = False
        deadline = now + 1.0
        for a in self.agents.values():
            if a.proc is not None and a.state not in ("exited", "failed", "backoff", "stopped"):
                spec = a.spec
                if a.proc.poll() is not None:
                    self._on_exit(a, now)
                    changed = True
                elif a.killing:  # SIGKILL due or sent: SIGCHLD wakes the loop to reap it
                    if a.kill_at is not None:
                        if now >= a.kill_at:
                            self._signal(a, signal.SIGKILL)
                            a.kill_at = None
                        else:
                            deadline = min(deadline, a.kill_at)
                elif a.state == "starting" or a.token_lost_at is not None:
                    if a.state == "starting":
                        since, timeout = a.started_at, spec.startup_timeout_s
                        what = "no liveliness token after"
                    else:
                        since, timeout = a.token_lost_at, spec.liveliness_timeout_s
                        what = "liveliness lost for"
                    limit = since + timeout
                    if now >= limit:
                        _log.error("%s: %s %.1f s (its stacks: its log)", a.name, what, now - since)
                        self._kill_hung(a, now)
                        limit = a.kill_at
                    deadline = min(deadline, limit)
            if a.state == "backoff" and a.next_start_at is not None:
                if now >= a.next_start_at:
                    a.restarts += 1
                    a.restart_times.append(now)
                    self._spawn(a, now)
                    changed = True
                else:
                    deadline = min(deadline, a.next_start_at)
        return changed, deadline

    # -- the run -------------------------------------------------------------------------------
    def _start_router(self) -> None:
        """Start the run's Zenoh router (:mod:`cans.agents.runtime.router`) and wait for it to
        listen.

        Raises
        ------
        BusError
            It could not open its session (its one-line reason), or did not answer within
            :data:`ROUTER_START_TIMEOUT_S`.
        """
        from cans.agents.runtime.bus import BusError

        cmd = [self.python, "-m", "cans.agents.runtime.router"]
        for ep in self.launch.zenoh.listen:
            cmd += ["--listen", ep]
        for ep in self.launch.zenoh.connect:
            cmd += ["--connect", ep]
        logs = self.out_dir / "logs"
        logs.mkdir(exist_ok=True)
        with open(logs / "router.log", "ab") as log:
            proc = subprocess.Popen(
                cmd,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=log,
                env={**os.environ, **self.env},
                start_new_session=True,
            )
        self.router = proc
        line = _read_line(proc.stdout, ROUTER_START_TIMEOUT_S)
        if not line.startswith("ready"):
            self._stop_router()
            what = line[len("error ") :] if line.startswith("error ") else "no answer"
            raise BusError(
                f"cannot open the run's Zenoh router (listen {list(self.launch.zenoh.listen)}, "
                f"connect {list(self.launch.zenoh.connect)}): {what}"
            )

    def _stop_router(self) -> None:
        """End the router: EOF on its stdin, then SIGTERM, then SIGKILL (reaped)."""
        proc, self.router = self.router, None
        if proc is None:
            return
        try:
            proc.stdin.close()
        except OSError:
            pass
        for sig in (None, signal.SIGTERM, signal.SIGKILL):
            if sig is not None:
                try:
                    os.killpg(proc.pid, sig)
                except ProcessLookupError:
                    pass
            try:
                proc.wait(2.0)
                break
            except subprocess.TimeoutExpired:
                continue
        if proc.stdout is not None:
            proc.stdout.close()

    def _open_bus(self) -> Any:
        """The supervisor's own session: a client of the run's router, without shared memory
        (it only takes small messages, and so maps no segment, see
        :mod:`cans.agents.runtime.router`)."""
        from cans.agents.runtime.bus import ZenohBus
        from cans.config.bus import BusConfig

        self._start_router()
        cfg = BusConfig(
            robot=self.config.bus.robot,
            mode="client",
            listen=[],
            connect=list(self.launch.zenoh.listen),
            max_message_bytes=self.config.bus.max_message_bytes,
        )
        return ZenohBus(cfg, shared_memory=False)

    # -- shared memory ---------------------------------------------------------------------------
    def _record_segments(self, now: float) -> None:
        """Note in the lease the Zenoh segments the run's processes map (every
        :data:`SEGMENT_RECORD_PERIOD_S`, and when asked with ``now = inf``)."""
        if self._lease is None or now < self._next_record:
            return
        from cans.agents.runtime.segments import zenoh_segments_of

        self._next_record = time.monotonic() + SEGMENT_RECORD_PERIOD_S
        pids = [None if self.router is None else self.router.pid]
        for a in self.agents.values():
            pids += [a.pid, None if a.spare is None else a.spare.pid]
        self._lease.record(zenoh_segments_of(pids))

    def _clean_dead_runs(self, when: str) -> None:
        """Remove what killed runs of this robot left in ``/dev/shm``; one line per run."""
        from cans.agents.runtime.segments import clean_dead_runs

        for r in clean_dead_runs(self.config.bus.robot):
            self.shm_report["dead_runs_cleaned"] += 1
            self.shm_report["removed"] += len(r["removed"])
            # one line when something went; a dead run whose segments another process still
            # holds (a harness, a subscriber) is retried at every start and end, quietly
            say = _log.warning if r["removed"] or r["refused"] else _log.info
            say(
                "%s: removed %d files from /dev/shm left by run %s of robot %s, whose "
                "supervisor (pid %s, %s) is gone%s",
                when,
                len(r["removed"]),
                r["run_id"],
                self.config.bus.robot,
                r["pid"],
                r["out_dir"],
                f"; {len(r['in_use'])} still in use, left for later" if r["in_use"] else "",
            )

    def _release_segments(self) -> None:
        """At the end, every process of the run gone: remove the run's own segments, then
        those of dead runs still in use at the start, and give up the lease."""
        lease, self._lease = self._lease, None
        report = None
        if lease is not None:
            self.shm_report["zenoh_segments"] = sorted(lease.zenoh)
            report = lease.remove_segments()
            self.shm_report["removed"] += len(report.removed)
            self.shm_report["in_use"] += report.in_use
            self.shm_report["refused"] += report.refused
            if report.in_use or report.refused:
                _log.warning(
                    "shared memory of this run left in /dev/shm: %s in use by another "
                    "process, %s not removable",
                    report.in_use,
                    report.refused,
                )
        self._clean_dead_runs("at the end")
        from cans.kvdb import shm

        try:
            self.shm_report["left"] = shm.list_segments(self.run_id)
        except InputError:
            pass
        if lease is not None:
            lease.release(keep=bool(report is not None and report.in_use))

    def _install_signals(self) -> dict[int, Any]:
        if threading.current_thread() is not threading.main_thread():
            return {}
        old = {}

        def on_stop(signum: int) -> None:
            self.reason = signal.Signals(signum).name
            self.stop_requested.set()
            self.wake.set()

        def on_child(_signum: int) -> None:
            self.wake.set()

        # the events are set on the relay's thread: set() in the handler itself can deadlock
        # with the main loop's wake.wait() (cans.agents.runtime.process.SignalRelay)
        self._relay = relay = SignalRelay()
        on_stop, on_child = relay.handler(on_stop), relay.handler(on_child)
        for sig, fn in (
            (signal.SIGTERM, on_stop),
            (signal.SIGINT, on_stop),
            (signal.SIGCHLD, on_child),
        ):
            old[sig] = signal.signal(sig, fn)
        return old

    def run(self) -> int:
        """Run until stopped (signal, end of source, or every agent gone); return 0 or 1.

        Returns 1 when an agent ended ``failed`` (gave up restarting) or the stop had to kill.
        """
        from cans.agents.runtime.bus import Topic

        check_agent_endpoints(self.launch)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / "config.toml").write_text(config_to_toml(self.config), encoding="utf-8")
        old = self._install_signals()
        dumps = bool(old) and enable_stack_dumps(fatal=False)  # kill -USR1: stacks to stderr
        self._t0 = time.monotonic()
        killed = False
        try:
            from cans.agents.runtime.segments import Lease

            self._clean_dead_runs("at the start")
            self._lease = Lease(self.run_id, self.config.bus.robot, self.out_dir)
            self.bus = self._open_bus()
            self.bus.subscribe_liveliness(self._on_token)
            self.bus.subscribe("health/*", self._on_health)
            self.bus.subscribe(Topic.STATE, self._on_state)
            self.bus.subscribe(Topic.FEATURES, self._on_features)
            now = time.monotonic()
            for a in self.agents.values():
                self._spawn(a, now)
            self.write_agents_json()
            while not self.stop_requested.is_set():
                now = time.monotonic()
                changed = self._handle_events(now)
                c2, deadline = self._check(now)
                if changed or c2:
                    self.write_agents_json()
                    self._next_record = 0.0  # a process came or went: look at once
                self._record_segments(now)
                if self.finished_source.is_set():
                    self.reason = self.reason or "end of source"
                    break
                if all(a.state in ("exited", "failed") for a in self.agents.values()):
                    self.reason = "every agent ended"
                    break
                self.wake.clear()
                self.wake.wait(max(0.0, min(deadline - time.monotonic(), 0.1)))
            killed = self.stop_all()
        finally:
            for sig, fn in old.items():
                signal.signal(sig, fn)
            if self._relay is not None:
                self._relay.close()
                self._relay = None
            if dumps:
                faulthandler.unregister(STACK_DUMP_SIGNAL)
            for a in self.agents.values():
                if a.spare is not None and a.spare.poll() is None:
                    os.killpg(a.spare.pid, signal.SIGKILL)
                    a.spare.wait(self.launch.kill_timeout_s)
                self._signal(a, signal.SIGKILL)
                if a.proc is not None:
                    try:
                        a.proc.wait(self.launch.kill_timeout_s)
                    except subprocess.TimeoutExpired:
                        _log.error("%s (pid %d) did not die", a.name, a.proc.pid)
            if self.bus is not None:
                self.write_agents_json()
                self.bus.close()
            self._next_record = 0.0
            self._record_segments(0.0)  # the router maps whatever went through it
            self._stop_router()
            self._cleanup_segments(None)
            self._release_segments()
            self.write_agents_json()
        self.write_outputs()
        failed = any(a.state == "failed" for a in self.agents.values())
        return 1 if failed or killed else 0

    def stop_all(self) -> bool:
        """The ordered stop (module notes). Returns True when some agent had to be killed."""
        self.stopping = True
        killed = False
        for a in self.agents.values():
            self._drop_spare(a)
        order = [n for n in self.launch.stop_order if n in self.agents]
        rest = [n for n in self.agents if n not in order]
        _log.info("stopping (%s): %s, then %s", self.reason or "requested", order, rest)
        for group in [[n] for n in order] + [rest]:
            procs = [self.agents[n] for n in group]
            for a in procs:
                if a.state == "backoff":
                    a.state = "stopped"
                elif a.running():
                    a.state = "stopping"
                    a.stop_asked_at = time.monotonic()
                    self._signal(a, signal.SIGTERM)
            self.write_agents_json()
            self._await_group([a for a in procs if a.proc is not None and a.state != "stopped"])
            for a in procs:
                if a.proc is None or a.state == "stopped":
                    continue
                if a.proc.poll() is None:
                    _log.error(
                        "%s did not stop within %.1f s: killed (its stacks: its log)",
                        a.name,
                        a.spec.stop_timeout_s,
                    )
                    self._kill_straggler(a.proc)
                    killed = True
                if a.state in ("exited", "failed", "stopped"):
                    continue  # its exit was handled before the stop
                a.last_exit = a.proc.returncode
                a.exits += 1
                a.state = "stopped" if a.proc.returncode == 0 else "failed"
            self._handle_events(time.monotonic())  # final health reports
            self.write_agents_json()
        return killed

    def _await_group(self, procs: list[AgentProc]) -> None:
        """Wait until every agent of a stop group has exited or passed its ``stop_timeout_s``,
        noting each one's ``stop_s`` when its exit is seen (SIGCHLD wakes the wait), so that
        the time of one agent is not that of a slower one waited for before it."""
        pending = list(procs)
        while pending:
            now = time.monotonic()
            for a in list(pending):
                asked = a.stop_asked_at if a.stop_asked_at is not None else now
                if a.proc.poll() is not None:
                    a.stop_s = now - asked
                    pending.remove(a)
                elif now - asked >= a.spec.stop_timeout_s:
                    pending.remove(a)  # the caller kills it
            if pending:
                self.wake.clear()
                self.wake.wait(0.01)

    def write_outputs(self) -> None:
        """``map.json`` (when dbutil left none behind) and ``summary.json``."""
        wall = time.monotonic() - self._t0
        with self._lock:
            frames, fps_running = self._states.count, self._states.rate()
            imaged, imaged_fps = self._imaged.count, self._imaged.rate()
        n_features = _write_map_json(self.out_dir, self.config)
        stage_medians = merge_timing_logs(self.out_dir)
        dropped = {}
        skipped: dict[str, int] = {}
        for n, a in self.agents.items():
            counters = a.health.get("counters", {})
            dropped[n] = {
                k: v for k, v in counters.items() if k.endswith(".dropped") or k == "bus_dropped"
            }
            for k in ("skipped_busy", "skipped_late"):  # a replaying sensor's flow control
                if k in counters:
                    skipped[k] = skipped.get(k, 0) + int(counters[k])
        summary = {
            "mode": "realtime",
            "run_id": self.run_id,
            "source": self.source,
            "rate": self.rate,
            "stop_reason": self.reason,
            "frames": frames,
            "wall_s": round(wall, 3),
            "fps": round(frames / wall, 3) if wall > 0 else 0.0,
            "fps_while_running": fps_running,
            "imaging_frames": imaged,
            "imaging_fps_while_running": imaged_fps,
            "features": n_features,
            "stage_median_ms": stage_medians,
            "dropped_messages": dropped,
            "frames_skipped_by_sensor": skipped,
            "supervisor_bus_dropped": self.bus.drop_summary() if self.bus is not None else {},
            "shared_memory": self.shm_report,
            "agents": {
                n: {**a.as_json(), "restart_delays_s": a.delays, "health": a.health}
                for n, a in self.agents.items()
            },
        }
        for key in ("mission", "active"):  # what the mission agent and a steered sensor wrote
            path = self.out_dir / f"{key}.json"
            if path.is_file():
                try:
                    summary[key] = json.loads(path.read_text(encoding="utf-8"))
                except (OSError, ValueError) as exc:
                    _log.warning("%s unreadable (%s): not in summary.json", path, exc)
        write_summary(self.out_dir, summary)


def _write_map_json(out_dir: Path, config: CansConfig) -> int | None:
    """Count the features of ``map.sqlite``; write ``map.json`` (dbutil's format) when the
    dbutil agent did not (it was killed at the end); None without a map."""
    path = out_dir / "map.sqlite"
    if not path.exists():
        return None
    from cans.kvdb.persist import load_sqlite_store

    try:
        store = load_sqlite_store(path, config.kvdb)
        if not (out_dir / "map.json").exists():
            write_map_json(store, out_dir)
    except Exception as exc:  # a broken map must not hide the rest of the run's outputs
        _log.error("map.json not written: %s", exc)
        return None
    return len(store)


def with_mission_agent(config: CansConfig, mission: Any) -> CansConfig:
    """``config`` for a realtime run of ``mission`` (a validated
    :class:`~cans.config.mission.MissionFile`): the planning settings it asks for
    (:func:`~cans.config.mission.with_mission`) and the manifest's ``mission`` agent enabled.
    The agents read the mission from the run folder's ``mission.toml``."""
    from cans.config.mission import with_mission

    config = with_mission(config, mission)
    spec = config.launch.agents.get("mission")
    if spec is None:
        raise ConfigError("--mission: the manifest has no 'mission' agent (launch.agents)")
    return _enable_agent(config, "mission")


def with_loop_agent(config: CansConfig) -> CansConfig:
    """``config`` with the manifest's ``loop`` agent enabled when ``slam.loop_closure`` is on
    (one switch for both runtimes: lockstep runs the loop agent on the same setting)."""
    spec = config.launch.agents.get("loop")
    if not config.slam.loop_closure or spec is None or spec.enabled:
        return config
    return _enable_agent(config, "loop")


def _enable_agent(config: CansConfig, name: str) -> CansConfig:
    """``config`` with the manifest's agent ``name`` (present) enabled."""
    spec = config.launch.agents[name].model_copy(update={"enabled": True})
    agents = {**config.launch.agents, name: spec}
    return config.model_copy(update={"launch": config.launch.model_copy(update={"agents": agents})})


def run_realtime(
    config: CansConfig,
    source: str | None,
    out_dir: str | os.PathLike[str],
    rate: str = "1",
    *,
    run_id: str | None = None,
    env: Mapping[str, str] | None = None,
    frames: int | None = None,
) -> int:
    """Run the realtime runtime until stopped; return the exit code (0 clean, 1 failures).

    This is what ``cans launch`` and ``cans run --mode realtime`` call.

    Parameters
    ----------
    config : CansConfig
        The effective configuration; ``config.launch`` is the manifest.
    source : str or None
        The sensor's ``SRC`` (``tum:PATH``, ``synthetic[:SEED]``, ...).
    out_dir : path
        The run folder.
    rate : {"1", "max"}
        Replay at the recorded timestamps, or as fast as the pipeline takes frames.
    run_id : str, optional
        Names the shared-memory segments (default: time and random).
    env : mapping, optional
        Extra environment of the agent processes.
    frames : int, optional
        The sensor reads at most this many frames (``cans run --frames N``).
    """
    rate = str(rate)
    if rate not in ("1", "max"):
        raise ConfigError(f"--rate: expected 1 or max, got {rate!r}")
    sup = Supervisor(
        config, out_dir, source=source, rate=rate, run_id=run_id, env=env, frames=frames
    )
    return sup.run()
