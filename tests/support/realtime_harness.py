"""Helpers of the realtime tests: manifests, ports, a watcher session, supervised runs.

Every wait ends on an event (a liveliness token, a health message, a process exit) and has an
upper bound; nothing sleeps to synchronise.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import tomli_w

from cans.agents.runtime.bus import ZenohBus
from cans.agents.runtime.registry import AGENTS
from cans.config.bus import BusConfig

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
DEFAULT_AGENTS = tuple(AGENTS)
WAIT_S = 20.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def dummy(cls: str, **kw: Any) -> dict[str, Any]:
    """A manifest entry for a dummy agent class of realtime_dummies."""
    return {"agent_class": f"realtime_dummies:{cls}", **kw}


def manifest(
    agents: dict[str, dict[str, Any]],
    endpoint: str,
    *,
    keep_defaults: tuple[str, ...] = (),
    watch: str | None = None,
    **launch: Any,
) -> dict[str, Any]:
    """A config dict whose manifest holds ``agents`` (the default agents disabled unless kept)."""
    table = {n: {"enabled": False} for n in DEFAULT_AGENTS if n not in keep_defaults}
    table.update(agents)
    q = table.get("query")
    if "query" in keep_defaults and not (q or {}).get("listen"):
        # its own endpoint on a free port, not the default 7448: tests run side by side
        table["query"] = {**(q or {}), "listen": [f"tcp/127.0.0.1:{free_port()}"]}
    zenoh = {"listen": [endpoint], "connect": [watch] if watch else []}
    launch_cfg: dict[str, Any] = {"agents": table, "zenoh": zenoh, **launch}
    return {"launch": launch_cfg}


def write_config(path: Path, data: dict[str, Any]) -> Path:
    path.write_text(tomli_w.dumps(data), encoding="utf-8")
    return path


def env() -> dict[str, str]:
    """Environment of agent processes: the dummies importable, no CANS_* leaking in."""
    e = {k: v for k, v in os.environ.items() if not k.startswith("CANS_")}
    e["PYTHONPATH"] = os.pathsep.join([str(HERE), e.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return e


class Watcher:
    """A router session the run's supervisor connects to (``launch.zenoh.connect``), opened
    before the run starts so that nothing races: liveliness and health, with waits on events.
    """

    def __init__(self, endpoint: str, robot: str = "r0") -> None:
        self.endpoint = endpoint
        # no shared memory: the test process must not hold the run's segments (segments.py)
        self.bus = ZenohBus(
            BusConfig(robot=robot, mode="router", listen=[endpoint], connect=[]),
            shared_memory=False,
        )
        self.cond = threading.Condition()
        self.tokens: dict[str, bool] = {}
        self.token_log: list[tuple[str, bool, float]] = []
        self.health: dict[str, Any] = {}
        self.bus.subscribe_liveliness(self._on_token)
        self.bus.subscribe("health/*", self._on_health)

    def _on_token(self, _robot: str, agent: str, alive: bool) -> None:
        with self.cond:
            self.tokens[agent] = alive
            self.token_log.append((agent, alive, time.monotonic()))
            self.cond.notify_all()

    def _on_health(self, _key: str, msg: Any) -> None:
        with self.cond:
            self.health[msg.agent] = msg
            self.cond.notify_all()

    def wait(self, pred: Callable[[], bool], timeout: float = WAIT_S, what: str = "") -> None:
        with self.cond:
            if not self.cond.wait_for(pred, timeout):
                raise AssertionError(f"timed out after {timeout} s waiting for {what or pred}")

    def wait_alive(self, *agents: str, timeout: float = WAIT_S) -> None:
        self.wait(lambda: all(self.tokens.get(a) for a in agents), timeout, f"tokens {agents}")

    def wait_supervisor(self, pred: Callable[[dict[str, int]], bool], timeout: float = WAIT_S):
        def ok() -> bool:
            h = self.health.get("supervisor")
            return h is not None and pred(h.counters)

        self.wait(ok, timeout, "a supervisor announcement")
        return dict(self.health["supervisor"].counters)

    def close(self) -> None:
        self.bus.close()


def start_launch(config_file: Path, out_dir: Path, *extra: str) -> subprocess.Popen:
    """``cans launch --config F --out DIR`` as a subprocess (its own process group)."""
    cmd = [sys.executable, "-m", "cans.agents.cli", "launch", "--config", str(config_file)]
    cmd += ["--out", str(out_dir), "--run-id", "t" + os.urandom(3).hex(), *extra]
    path = out_dir.parent / f"{out_dir.name}-launch.log"
    log = open(path, "wb")
    try:
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=env(), cwd=ROOT, start_new_session=True
        )
    finally:
        log.close()
    proc.launch_log = path  # type: ignore[attr-defined]  # for stop()'s failure message
    return proc


def agents_json(out_dir: Path) -> dict[str, Any]:
    return json.loads((out_dir / "agents.json").read_text())


def stop(proc: subprocess.Popen, timeout: float = WAIT_S) -> int:
    """SIGTERM the supervisor, wait for it; if it hangs, ask for its stacks (SIGUSR1), kill its
    group and fail with the end of its log (where the stacks are)."""
    import signal
    import time

    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(5)
        path = getattr(proc, "launch_log", None)
        tail = path.read_text(errors="replace")[-6000:] if path and path.exists() else ""
        raise AssertionError(
            f"the supervisor did not stop within {timeout} s of SIGTERM; its log ends:\n{tail}"
        ) from None


def launch_log(out_dir: Path) -> str:
    p = out_dir.parent / f"{out_dir.name}-launch.log"
    return p.read_text(errors="replace") if p.exists() else ""
