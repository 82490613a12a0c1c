"""No shared memory outlives a run: the lease, Zenoh's segments, a SIGKILLed supervisor.

Real processes on loopback (dummy agents of ``tests/support``), a robot name of their own so
that other runs on the host are never touched; every wait has an upper bound.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import time
from pathlib import Path

import pytest
from realtime_harness import (
    agents_json,
    dummy,
    launch_log,
    manifest,
    start_launch,
    stop,
    write_config,
)

from cans.agents.runtime import segments
from cans.kvdb import shm

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(150)]

SHM = Path("/dev/shm")


def _wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.05)  # polling a file another process writes: no event to wait on
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _pid_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _config(tmp_path: Path, endpoint: str, robot: str) -> Path:
    agents = {
        "bigticker": dummy("BigTicker", trigger="rate", rate_hz=20.0, standby=False),
        "omnivore": dummy("Omnivore", standby=False),
        "mapwriter": dummy("MapWriter", store="write", trigger="rate", rate_hz=20.0),
    }
    data = manifest(agents, endpoint)
    data["bus"] = {"robot": robot}
    return write_config(tmp_path / "cans.toml", data)


def _running(out: Path) -> bool:
    try:
        states = [v["state"] for v in agents_json(out).values()]
    except (OSError, ValueError):
        return False
    return bool(states) and all(st == "running" for st in states)


def _lease(run_id: str) -> dict:
    path = SHM / segments.lease_name(run_id)
    return json.loads(path.read_text()) if path.exists() else {}


def test_lease_names_and_holders(tmp_path):
    """A held file is reported with its holder and never removed; an unheld one is."""
    held, free = tmp_path / "1.zenoh", tmp_path / "2.zenoh"
    held.write_bytes(b"x")
    free.write_bytes(b"x")
    fd = os.open(held, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_SH)
    try:
        assert segments.holders(["1.zenoh", "2.zenoh", "3.zenoh"], shm_dir=tmp_path) == {
            "1.zenoh": {os.getpid()},
            "2.zenoh": set(),
        }
        report = segments.remove_unheld(["1.zenoh", "2.zenoh", "3.zenoh"], shm_dir=tmp_path)
    finally:
        os.close(fd)
    assert report.removed == ["2.zenoh"] and report.in_use == ["1.zenoh"]
    assert held.exists() and not free.exists()


def test_a_dead_lease_of_this_robot_is_cleaned_and_a_live_one_is_not(tmp_path):
    live = segments.Lease("live1", "rx", tmp_path, shm_dir=tmp_path)
    dead = segments.Lease("dead1", "rx", tmp_path, shm_dir=tmp_path)
    other = segments.Lease("other1", "ry", tmp_path, shm_dir=tmp_path)
    (tmp_path / "7.zenoh").write_bytes(b"x")
    dead.record(["7.zenoh"])
    dead.release(keep=True)  # as a SIGKILL leaves it: unlocked, still there
    other.release(keep=True)
    cleaned = segments.clean_dead_runs("rx", shm_dir=tmp_path)
    assert [c["run_id"] for c in cleaned] == ["dead1"]
    assert "7.zenoh" in cleaned[0]["removed"]
    assert not (tmp_path / "7.zenoh").exists()
    assert not (tmp_path / segments.lease_name("dead1")).exists()
    assert (tmp_path / segments.lease_name("live1")).exists()  # its supervisor lives
    assert (tmp_path / segments.lease_name("other1")).exists()  # another robot's
    live.release()
    assert not (tmp_path / segments.lease_name("live1")).exists()


def test_a_lease_that_cannot_be_written_warns_and_the_run_goes_on(tmp_path, caplog):
    lease = segments.Lease("r1", "rx", tmp_path, shm_dir=tmp_path / "missing")
    assert not lease.ok
    lease.record(["1.zenoh"])
    lease.release()
    assert "no lease" in caplog.text


def test_a_sigkilled_supervisor_leaves_nothing_after_the_next_start(tmp_path, endpoint):
    """Run A is SIGKILLed (its agents stop by themselves); run B of the same robot then
    removes what A left, says so in one line, and leaves nothing of its own."""
    robot = "shm" + os.urandom(3).hex()
    cfg = _config(tmp_path, endpoint, robot)
    run_a, run_b = "a" + os.urandom(3).hex(), "b" + os.urandom(3).hex()
    out_a, out_b = tmp_path / "run-a", tmp_path / "run-b"
    proc = start_launch(cfg, out_a, "--run-id", run_a)
    try:
        # the run holds Zenoh segments (the ticker's 56 KB messages) and the store's
        _wait(lambda: _running(out_a), 60, "A's agents")
        _wait(lambda: shm.list_segments(run_a, "mapwriter"), 30, "A's store segments")
        lease = _wait(
            lambda: len(_lease(run_a).get("zenoh", ())) > 1 and _lease(run_a), 30, "A's segments"
        )
        pids = [v["pid"] for v in agents_json(out_a).values()]
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    _wait(lambda: all(_pid_gone(p) for p in pids), 20, "A's agents to stop by themselves")
    assert (SHM / segments.lease_name(run_a)).exists()  # nothing removed it: only B will

    proc = start_launch(cfg, out_b, "--run-id", run_b)
    try:
        _wait(lambda: _running(out_b), 60, "B's agents")
        _wait(lambda: len(_lease(run_b).get("zenoh", ())) > 1, 30, "B's segments")
        assert stop(proc) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    log = launch_log(out_b)
    lines = [ln for ln in log.splitlines() if f"left by run {run_a} of robot" in ln]
    assert len(lines) == 1, log[-3000:]
    assert f"robot {robot}, whose supervisor" in lines[0]
    left_a = [n for n in lease["zenoh"] if (SHM / n).exists()]
    assert left_a == [] and shm.list_segments(run_a) == []
    b_zenoh = json.loads((out_b / "summary.json").read_text())["shared_memory"]
    assert b_zenoh["left"] == [] and b_zenoh["in_use"] == [], b_zenoh
    assert len(b_zenoh["zenoh_segments"]) > 1
    assert [n for n in b_zenoh["zenoh_segments"] if (SHM / n).exists()] == []
    assert not (SHM / segments.lease_name(run_b)).exists()
    assert shm.list_segments(run_b) == []


def test_a_sigkilled_agent_and_a_sigint_stop_leave_nothing(tmp_path, endpoint):
    robot = "shm" + os.urandom(3).hex()
    cfg = _config(tmp_path, endpoint, robot)
    run = "c" + os.urandom(3).hex()
    out = tmp_path / "run"
    proc = start_launch(cfg, out, "--run-id", run)
    try:
        _wait(lambda: _running(out), 60, "the agents")
        _wait(lambda: len(_lease(run).get("zenoh", ())) > 1, 30, "the run's segments")
        for victim in ("bigticker", "mapwriter"):  # Zenoh's segments, then the store's
            os.kill(agents_json(out)[victim]["pid"], signal.SIGKILL)
            _wait(
                lambda v=victim: agents_json(out)[v]["restarts"] == 1 and _running(out),
                60,
                f"{victim}'s restart",
            )
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0, launch_log(out)[-3000:]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    report = json.loads((out / "summary.json").read_text())["shared_memory"]
    assert report["in_use"] == [] and report["left"] == [], report
    assert [n for n in report["zenoh_segments"] if (SHM / n).exists()] == []
    assert shm.list_segments(run) == [] and not (SHM / segments.lease_name(run)).exists()


def test_a_taken_router_port_is_a_clear_error_and_leaves_nothing(tmp_path):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
        robot = "shm" + os.urandom(3).hex()
        data = manifest({"idle": dummy("Idle")}, endpoint)
        data["bus"] = {"robot": robot}
        cfg = write_config(tmp_path / "cans.toml", data)
        run = "d" + os.urandom(3).hex()
        proc = start_launch(cfg, tmp_path / "run", "--run-id", run)
        try:
            assert proc.wait(90) == 2
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    log = launch_log(tmp_path / "run")
    assert "cannot open the run's Zenoh router" in log and endpoint in log, log[-2000:]
    assert "Traceback" not in log
    assert not (SHM / segments.lease_name(run)).exists() and shm.list_segments(run) == []
