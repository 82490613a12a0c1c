"""Two hosts: a run in one network namespace, ``cans query`` and ``cans subscribe`` in another.

The test creates two network namespaces joined by a veth pair, gives the two ends the
addresses 10.213.7.1/30 and 10.213.7.2/30 (on that veth only; nothing else is routed), and
removes everything in a ``finally``. Host A runs ``cans launch`` (a map writer, the query agent
and a ticker) listening on 10.213.7.1; host B runs a router that A's supervisor connects to (its
liveliness tokens crossing are the readiness event), then ``cans query`` and ``cans subscribe``
connecting to A. Where namespaces are not permitted, the same check runs on two loopback ports.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from realtime_harness import ROOT, env, free_port, launch_log, manifest, write_config

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(150)]

ADDR_A, ADDR_B = "10.213.7.1", "10.213.7.2"

#: Host B's readiness helper: a router on B that waits for A's query agent token.
WAIT_TOKENS = textwrap.dedent(
    """
    import sys, threading
    from cans.agents.runtime.bus import ZenohBus
    from cans.config.bus import BusConfig
    ev = threading.Event()
    need = set(sys.argv[2:])
    seen = set()
    def on(robot, agent, alive):
        if alive:
            seen.add(agent)
            if need <= seen:
                ev.set()
    with ZenohBus(BusConfig(mode="router", listen=[sys.argv[1]]), shared_memory=False) as bus:
        bus.subscribe_liveliness(on)
        print("ready" if ev.wait(60) else "timeout", sorted(seen), flush=True)
    """
)


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


class Namespaces:
    """Two namespaces and a veth pair; ``close()`` removes whatever was created."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}"
        self.a, self.b = f"cans-t{tag}-a", f"cans-t{tag}-b"
        self.va, self.vb = f"cv{tag}a", f"cv{tag}b"
        self.made: list[str] = []

    def setup(self) -> str | None:
        """Create everything; return None, or why it is not permitted."""
        for ns in (self.a, self.b):
            r = _ip("netns", "add", ns)
            if r.returncode != 0:
                return f"ip netns add: {r.stderr.strip()}"
            self.made.append(ns)
        steps = [
            ("link", "add", self.va, "netns", self.a, "type", "veth", "peer", "name", self.vb,
             "netns", self.b),
            ("-n", self.a, "addr", "add", f"{ADDR_A}/30", "dev", self.va),
            ("-n", self.b, "addr", "add", f"{ADDR_B}/30", "dev", self.vb),
            ("-n", self.a, "link", "set", self.va, "up"),
            ("-n", self.b, "link", "set", self.vb, "up"),
            ("-n", self.a, "link", "set", "lo", "up"),
            ("-n", self.b, "link", "set", "lo", "up"),
        ]  # fmt: skip
        for step in steps:
            r = _ip(*step)
            if r.returncode != 0:
                return f"ip {' '.join(step)}: {r.stderr.strip()}"
        return None

    def exec_prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def close(self) -> None:
        for ns in reversed(self.made):  # deleting a namespace deletes its end of the veth
            _ip("netns", "delete", ns)
        self.made.clear()


def _crossing(tmp_path, prefix_a, prefix_b, addr_a, addr_b):
    port_a, port_b = free_port(), free_port()
    ep_a, ep_b = f"tcp/{addr_a}:{port_a}", f"tcp/{addr_b}:{port_b}"
    agents = {
        "mapwriter": {
            "agent_class": "realtime_dummies:MapWriter",
            "store": "write",
            "trigger": "rate",
            "rate_hz": 500.0,
        },
        "ticker": {"agent_class": "realtime_dummies:Ticker", "trigger": "rate", "rate_hz": 20.0},
    }
    cfg = manifest(agents, ep_a, keep_defaults=("query",))
    cfg["launch"]["zenoh"]["connect"] = [ep_b]
    cfg["launch"]["agents"]["query"] = {"store": "read"}
    path = write_config(tmp_path / "a.toml", cfg)
    out = tmp_path / "run-a"
    helper = subprocess.Popen(
        [*prefix_b, sys.executable, "-c", WAIT_TOKENS, ep_b, "query", "mapwriter", "ticker"],
        env=env(), cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    launch = None
    try:
        launch = subprocess.Popen(
            [*prefix_a, sys.executable, "-m", "cans.agents.cli", "launch", "--config", str(path),
             "--out", str(out), "--run-id", "m" + os.urandom(3).hex()],
            env=env(), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        line = helper.stdout.readline()
        assert line.startswith("ready"), (line, launch_log(out))
        helper.wait(20)
        # the map writer adds one feature per step up to 50 (its first publications also load
        # the shared view's kernels, seconds on a fresh install): ask until the first ten are
        # there, every answer being a prefix of them
        deadline = time.monotonic() + 60.0
        while True:
            q = subprocess.run(
                [*prefix_b, sys.executable, "-m", "cans.agents.cli", "query", "--connect", ep_a,
                 "--range", "x=0:9", "--json", "--timeout", "5"],
                env=env(), cwd=ROOT, capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            assert q.returncode == 0, q.stderr
            ids = [f["id"] for f in json.loads(q.stdout)["features"]]
            assert ids == list(range(len(ids))), ids
            if ids == list(range(10)) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert ids == list(range(10)), ids
        s = subprocess.run(
            [*prefix_b, sys.executable, "-m", "cans.agents.cli", "subscribe", "goal",
             "--connect", ep_a, "--count", "3", "--timeout", "20", "--json"],
            env=env(), cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert s.returncode == 0, s.stderr
        msgs = [json.loads(ln) for ln in s.stdout.splitlines()]
        assert len(msgs) == 3 and all(m["key"] == "cans/r0/planning/goal" for m in msgs)
        xs = [m["position_m"][0] for m in msgs]
        assert xs == sorted(xs)
    finally:
        if helper.poll() is None:
            helper.kill()
        helper.wait(10)
        helper.stdout.close()
        if launch is not None:
            if launch.poll() is None:
                launch.send_signal(signal.SIGTERM)
            launch.wait(30)
    assert launch.returncode == 0
    info = json.loads((out / "agents.json").read_text())
    assert {v["state"] for v in info.values()} == {"stopped"}


def test_query_and_features_cross_between_two_network_namespaces(tmp_path):
    ns = Namespaces()
    try:
        why = ns.setup()
        if why is not None:
            pytest.skip(f"network namespaces not permitted here ({why}); see the loopback test")
        _crossing(tmp_path, ns.exec_prefix(ns.a), ns.exec_prefix(ns.b), ADDR_A, ADDR_B)
    finally:
        ns.close()
    assert ns.a not in _ip("netns", "list").stdout


def _netns_permitted() -> bool:
    probe = f"cans-probe-{os.getpid() % 100000}"
    if _ip("netns", "add", probe).returncode != 0:
        return False
    _ip("netns", "delete", probe)
    return True


def test_query_and_features_cross_between_two_loopback_ports(tmp_path):
    if _netns_permitted():
        pytest.skip("network namespaces are permitted: the namespace test covers this")
    _crossing(tmp_path, [], [], "127.0.0.1", "127.0.0.1")
