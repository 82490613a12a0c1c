"""Fault runs of the realtime system: kill an agent mid-run, inject garbage, check.

``python -m cans.agents.bench.faults --source synthetic --frames 150 --victims imaging,dbutil
--out DIR [--garbage] [--json]`` runs, per victim, a whole realtime run (``cans launch``
as a subprocess, the default manifest unless ``--config`` says otherwise) and, when the sensor
has read ``--kill-at`` frames of the recording (published or skipped by its flow control),
SIGKILLs the victim and measures:

- ``restart_s``: from the kill to the victim's new liveliness token as the watcher sees it, and
  ``supervisor_restart_s`` from the victim's exit to its token as the supervisor sees it
  (``agents.json``). The difference is how long the token takes from the supervisor's router
  to the watcher's: 0.01-0.9 s while the run goes on (session 5);
- committed features lost (``committed_lost``; a feature dbutil merged into another, as logged
  in ``merges.jsonl``, counts as kept when the one it went into is): every feature in
  ``map.sqlite`` just before the
  kill must still be there at the end. dbutil prunes features seen once on purpose, so the
  runs switch that off (``slam.prune_after_s=0``) unless ``--keep-pruning``; then only the
  confirmed ones (``n_obs >= 2``) are checked (``confirmed_lost``);
- ``unaccounted``: committed ids (those in ``map.sqlite`` just before the kill) that are
  neither in the store at the end nor in its removal journal
  (:func:`cans.kvdb.persist.unaccounted_ids`); it must be empty, pruning on or off, and the
  harness exits 1 when it is not;
- ``max_gap_s``: the longest gap between consecutive ``trajectory.tum`` stamps, against the
  frame period and the restart time;
- the run completing (exit 0 of the supervisor, every agent ``stopped``);
- ``frame_to_state_ms``: from a frame's publication to the publication of the first SLAM state
  of the same stamp (slam's prediction after its visual odometry; in realtime the matches of a
  frame mostly come after slam moved on, docs/decisions.md), both as seen by the watcher (p50,
  p90, max over the frames slam processed); ``frame_to_features_ms`` the same to imaging's
  features of that frame (the map's path);
- ``shm_left``: what the run left in ``/dev/shm`` once it ended and its load and probe were
  killed (its store segments ``cans_<run>_*``, its lease ``cans-lease_<run>``, the Zenoh
  segments its processes mapped, as recorded in ``summary.json``), after the clean-up a next
  start does; it must be empty. ``shm_held_by_harness`` are the segments the harness's own
  watcher still maps; they are removed when the harness ends, and a segment still there then
  makes it exit 1 (:mod:`cans.agents.runtime.segments`).

With ``--garbage`` a run gets random, truncated and wrong-kind payloads on every topic and
malformed queries while it goes on: no agent may restart, and the drops show in every agent's
``bus_dropped``. :func:`fault_run` also takes an open-loop query load and a latency probe
(``flood_qps``, ``probe_qps``): ``cans bench realtime`` (:mod:`cans.agents.bench.realtime`)
compares runs with and without them. The watcher is a Zenoh router the supervisor connects to (``launch.zenoh.connect``); every wait
is on an event (token, health message, process exit) with an upper bound.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from cans.agents.runtime.registry import AGENTS as REGISTERED

__all__ = ["fault_run", "main"]

#: Every registered agent, in the registry's order (the default victims).
AGENTS = tuple(REGISTERED)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _all_ids(path: Path) -> set[int]:
    a, b = _confirmed_ids(path)
    return a | b


def _merges(path: Path) -> dict[int, int]:
    """``{removed id: kept id}`` from dbutil's ``merges.jsonl`` (empty when there is none)."""
    out: dict[int, int] = {}
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                rec = json.loads(line)
                out[int(rec["removed"])] = int(rec["into"])
            except (ValueError, KeyError, TypeError):
                continue  # a line cut by a kill
    return out


def _confirmed_ids(path: Path) -> tuple[set[int], set[int]]:
    """(ids with n_obs >= 2, ids with n_obs == 1) committed in ``map.sqlite`` now."""
    from cans.kvdb.persist import read_feature_rows

    if not path.exists():
        return set(), set()
    rows = read_feature_rows(path, ["n_obs"])  # (id, kind, n_obs): no index is built
    return {i for i, _, n in rows if n >= 2}, {i for i, _, n in rows if n < 2}


class _Watch:
    def __init__(self, endpoint: str, robot: str) -> None:
        from cans.agents.runtime.bus import ZenohBus
        from cans.config.bus import BusConfig

        self.bus = ZenohBus(BusConfig(robot=robot, mode="router", listen=[endpoint]))
        self.cond = threading.Condition()
        self.tokens: list[tuple[str, bool, float]] = []
        self.health: dict[str, Any] = {}
        self.frame_seen: dict[float, float] = {}  # frame stamp -> arrival (monotonic)
        self.state_seen: dict[float, float] = {}  # stamp -> its first state's arrival
        self.features_seen: dict[float, float] = {}  # stamp -> its features' arrival
        self.bus.subscribe_liveliness(self._on_token)
        self.bus.subscribe("health/*", self._on_health)
        # frames, states and features are timed on arrival, before their decoding (a 2 MB frame
        # takes milliseconds to decode, and its state could otherwise seem to come first); the
        # decoding is left to a thread of its own, so Zenoh's threads, which also bring the
        # liveliness tokens the restart times are taken from, are never held up
        self._arrivals: queue.Queue = queue.Queue()
        self._decoder = threading.Thread(target=self._decode_arrivals, daemon=True)
        self._decoder.start()
        self._raw = [
            self._timed("sensor/rgbd", "rgbd_frame", self.frame_seen),
            self._timed("slam/state", "slam_state", self.state_seen),
            self._timed("imaging/features", "features", self.features_seen),
        ]

    def _timed(self, topic: str, kind: str, seen: dict[float, float]) -> Any:
        """A raw Zenoh subscriber noting when each message arrives; the decoder thread keeps,
        per stamp, the first arrival of a ``kind`` message in ``seen``."""
        import zenoh

        from cans.agents.runtime.bus import key_pattern

        def on(sample: Any) -> None:
            self._arrivals.put((time.monotonic(), kind, seen, sample.payload))

        key = key_pattern(self.bus.robot, topic)
        handler = zenoh.handlers.Callback(on, indirect=False)
        return self.bus.session.declare_subscriber(key, handler)

    def _decode_arrivals(self) -> None:
        from cans.agents.runtime import messages

        while True:
            t, kind, seen, payload = self._arrivals.get()
            try:
                msg = messages.decode(payload.to_bytes())
                if getattr(msg, "kind", None) == kind:
                    seen.setdefault(round(float(msg.stamp_s), 6), t)
            except Exception:  # garbage on the topic (the garbage run sends it)
                pass
            finally:
                self._arrivals.task_done()

    def latency_ms(self, *, to: str = "state") -> dict[str, float] | None:
        """Frame published -> its first state (``to="state"``) or its features (``"features"``)
        published, as seen here: ``n``, p50, p90 and max in ms; None before any pair."""
        import numpy as np

        self._arrivals.join()  # everything that arrived so far decoded
        seen = {"state": self.state_seen, "features": self.features_seen}[to]
        lat = [
            1e3 * (t - self.frame_seen[s])
            for s, t in list(seen.items())
            if s in self.frame_seen and t >= self.frame_seen[s]
        ]
        if not lat:
            return None
        a = np.asarray(lat)
        return {
            "n": len(lat),
            "p50": round(float(np.percentile(a, 50)), 1),
            "p90": round(float(np.percentile(a, 90)), 1),
            "max": round(float(a.max()), 1),
        }

    def _on_token(self, _r: str, agent: str, alive: bool) -> None:
        with self.cond:
            self.tokens.append((agent, alive, time.monotonic()))
            self.cond.notify_all()

    def _on_health(self, _k: str, msg: Any) -> None:
        with self.cond:
            self.health[msg.agent] = msg
            self.cond.notify_all()

    def wait(self, pred: Any, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(pred, timeout)

    def close(self) -> None:
        for sub in self._raw:
            sub.undeclare()
        self.bus.close()


def _inject_garbage(watch: _Watch, until: subprocess.Popen, per_topic: int = 40) -> int:
    """Publish random, truncated and wrong-kind payloads on every topic and malformed queries
    on ``kvdb/query`` while the run goes on (about 20 ms between rounds); returns the count."""
    import random

    from cans.agents.runtime.messages import TOPIC_MESSAGES, GoalMsg, encode

    rng = random.Random(1)
    good = encode(GoalMsg(position_m=[1.0, 2.0, 3.0]))
    topics = [t for t in TOPIC_MESSAGES if t != "kvdb/query"]
    sent = 0
    pace = threading.Event()
    for i in range(per_topic):
        if until.poll() is not None:
            break
        for t in topics:
            kind = i % 3
            if kind == 0:
                blob = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 400)))
            elif kind == 1:
                blob = good[: rng.randrange(1, len(good))]
            else:
                blob = good if t != "planning/goal" else b"\xc1"
            watch.bus.publish_bytes(t, blob)
            sent += 1
        watch.bus.get_bytes("kvdb/query", b"\xc1" * (i + 1), timeout_s=1.0)
        sent += 1
        pace.wait(0.02)  # spread over the run (a rate, not a synchronisation)
    return sent


def fault_run(
    out_dir: str | os.PathLike[str],
    *,
    source: str = "synthetic",
    frames: int = 150,
    victim: str | None = None,
    kill_at: int = 60,
    flood_qps: float | None = None,
    flood_nice: int = 0,
    query_via: str = "direct",
    probe_qps: float | None = None,
    probe_limit: int = 0,
    garbage: bool = False,
    rate: str = "1",
    config_file: str | None = None,
    overrides: tuple[str, ...] = (),
    timeout_s: float = 900.0,
) -> dict[str, Any]:
    """One realtime run with at most one kill and an optional query flood (module notes).

    ``probe_limit`` > 0 makes the probe ask for the whole map cut at that many features
    (replies of that size once the map holds them) instead of the benchmark's boxes."""
    import tomli_w

    from cans.config import load_config

    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    prune_off = any(o.replace(" ", "") == "slam.prune_after_s=0" for o in overrides)
    base = load_config(config_file, list(overrides))
    sup_ep = f"tcp/127.0.0.1:{_free_port()}"
    watch_ep = f"tcp/127.0.0.1:{_free_port()}"
    cfg_path = out.parent / f"{out.name}.toml"
    data = base.model_dump(mode="json", exclude_none=True)
    data["launch"]["zenoh"] = {"listen": [sup_ep], "connect": [watch_ep]}
    query_spec = data["launch"]["agents"].get("query")
    if query_spec is not None and query_spec.get("listen"):  # its own endpoint, a free port
        query_spec["listen"] = [f"tcp/127.0.0.1:{_free_port()}"]
    # the loader queries where `cans query` would: the query agent's own endpoint, else the
    # router
    if query_via not in ("direct", "router"):
        raise ValueError(f"query_via: expected 'direct' or 'router', got {query_via!r}")
    direct = query_via == "direct" and query_spec is not None and query_spec.get("enabled", True)
    query_ep = (query_spec.get("listen") if direct else None) or [sup_ep]
    cfg_path.write_text(tomli_w.dumps(data), encoding="utf-8")
    watch = _Watch(watch_ep, base.bus.robot)
    report: dict[str, Any] = {"victim": victim, "frames": frames, "rate": rate}
    loader = probe = None
    log = open(out.parent / f"{out.name}-launch.log", "wb")
    cmd = [sys.executable, "-m", "cans.agents.cli", "launch", "--config", str(cfg_path)]
    cmd += ["--out", str(out), "--source", source, "--rate", rate, "--frames", str(frames)]
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        enabled = list(base.launch.enabled())
        ok = watch.wait(lambda: {a for a, up, _ in watch.tokens if up} >= set(enabled), 120)
        report["all_started"] = ok
        from cans.agents.bench.bus import _Peer

        if flood_qps:
            loader = _Peer("zenoh-load", query_ep[0], flood_qps, timeout_s, session=True)
            if flood_nice:  # its own session, so its autogroup is its own to renice
                from cans.agents.runtime.process import set_niceness

                set_niceness(flood_nice, pid=loader.proc.pid)
            loader.go()
        if probe_qps:
            probe = _Peer("zenoh-probe", query_ep[0], probe_qps, timeout_s, probe_limit)
            probe.go()
        if garbage:
            report["garbage_sent"] = _inject_garbage(watch, until=proc)
        if victim is not None:

            def sensor_frames() -> int:
                """The sensor's position in the recording: frames published and frames its
                flow control skipped (docs/realtime.md)."""
                h = watch.health.get("sensor")
                if h is None:
                    return 0
                c = h.counters
                return sum(int(c.get(k, 0)) for k in ("frames", "skipped_busy", "skipped_late"))

            reached = watch.wait(
                lambda: sensor_frames() >= kill_at or proc.poll() is not None, timeout_s
            )
            if not reached or sensor_frames() < kill_at:
                raise TimeoutError(f"the sensor never reached frame {kill_at} of the recording")
            sup = watch.health.get("supervisor")
            pid = int(sup.counters[f"{victim}.pid"])
            confirmed, tentative = _confirmed_ids(out / "map.sqlite")
            t_kill = time.monotonic()
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:  # the health report came late: the run is over
                raise TimeoutError(
                    f"{victim} (pid {pid}) had exited before the kill: the sensor's position "
                    "reached the watcher too late; give the run more --frames"
                ) from None
            report["killed_pid"] = pid
            report["kill_frame"] = sensor_frames()
            up = watch.wait(
                lambda: any(a == victim and u and t > t_kill for a, u, t in watch.tokens), 60
            )
            t_up = next((t for a, u, t in watch.tokens if a == victim and u and t > t_kill), None)
            report["restart_s"] = None if not up or t_up is None else round(t_up - t_kill, 3)
            report["committed_confirmed_before_kill"] = len(confirmed)
            report["committed_before_kill"] = len(confirmed | tentative)
        rc = proc.wait(timeout_s)
        report["rc"] = rc
        if loader is not None:  # what the loader sent and got back while the run went on
            report["flood"] = {**loader.stop(), "endpoint": query_ep[0]}
        if probe is not None:  # query round trips while the run went on
            report["probe"] = {**probe.stop(), "endpoint": query_ep[0], "qps": probe_qps}
        report["frame_to_state_ms"] = watch.latency_ms()
        report["frame_to_features_ms"] = watch.latency_ms(to="features")
        if victim is not None:
            final_c, final_t = _confirmed_ids(out / "map.sqlite")
            final = final_c | final_t
            merged_into = _merges(out / "merges.jsonl")

            def kept(fid: int) -> bool:  # present, or merged (transitively) into a present one
                seen = set()
                while fid not in final and fid in merged_into and fid not in seen:
                    seen.add(fid)
                    fid = merged_into[fid]
                return fid in final

            report["confirmed_lost"] = sorted(f for f in confirmed if not kept(f))
            report["tentative_gone"] = len(tentative - final)
            report["features_at_end"] = len(final)
            report["merged_away"] = len((confirmed | tentative) - final) - sum(
                not kept(f) for f in (confirmed | tentative) - final
            )
            if prune_off:
                report["committed_lost"] = sorted(f for f in confirmed | tentative if not kept(f))
            # the store's own audit trail (issue 15 item 6): committed = present ∪ journaled
            from cans.kvdb.persist import unaccounted_ids

            report["unaccounted"] = [
                int(i) for i in unaccounted_ids(out / "map.sqlite", sorted(confirmed | tentative))
            ]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        for peer in (loader, probe):
            if peer is not None:
                peer.proc.kill()
                peer.close()
        log.close()
        watch.close()
    summary = (
        json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    )
    agents = json.loads((out / "agents.json").read_text()) if (out / "agents.json").exists() else {}
    report["fps_while_running"] = summary.get("fps_while_running")
    report["stage_median_ms"] = summary.get("stage_median_ms", {})
    report["frames_seen"] = summary.get("frames")
    imaging = summary.get("agents", {}).get("imaging", {}).get("health", {}).get("counters", {})
    report["imaging_frames"] = imaging.get("frames")
    query = summary.get("agents", {}).get("query", {}).get("health", {}).get("counters", {})
    report["query_counters"] = {
        k: query[k] for k in ("queries", "query_overloaded", "query_errors") if k in query
    }
    report["states"] = {n: a["state"] for n, a in agents.items()}
    report["shm_left"], report["shm_held_by_harness"] = _shm_check(summary, base.bus.robot)
    if victim is not None:
        report["supervisor_restart_s"] = agents.get(victim, {}).get("restart_s")
    report["restarts"] = {n: a["restarts"] for n, a in agents.items() if a["restarts"]}
    report["bus_dropped"] = {
        n: a.get("health", {}).get("counters", {}).get("bus_dropped")
        for n, a in summary.get("agents", {}).items()
    }
    traj = out / "trajectory.tum"
    stamps = []
    if traj.exists():
        for ln in traj.read_text().splitlines():
            if ln and not ln.startswith("#"):
                stamps.append(float(ln.split()[0]))
    report["trajectory_lines"] = len(stamps)
    if len(stamps) > 1:
        gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
        report["max_gap_s"] = round(max(gaps), 4)
        report["median_gap_s"] = round(sorted(gaps)[len(gaps) // 2], 4)
        report["non_increasing"] = sum(g <= 0 for g in gaps)
    return report


#: Zenoh segment names of every run so far, removed by :func:`_release_harness_segments`.
_RUN_SEGMENTS: set[str] = set()


def _shm_check(summary: dict[str, Any], robot: str) -> tuple[list[str], list[str]]:
    """What the run left in ``/dev/shm`` once it ended and its helpers (load, probe) were
    killed: its store segments, its lease and the Zenoh segments it recorded
    (``summary.json``: ``shared_memory``), after the clean-up a next start would do. Segments
    this harness's own watcher still holds are returned apart: they go at the harness's end."""
    from cans.agents.runtime import segments
    from cans.kvdb import shm

    run_id = summary.get("run_id")
    if not run_id:
        return ["(no summary: the run's segments are unknown)"], []
    segments.clean_dead_runs(robot)  # a lease kept because the load still held a segment
    recorded = set(summary.get("shared_memory", {}).get("zenoh_segments", []))
    _RUN_SEGMENTS.update(recorded)
    held = segments.holders(recorded)
    mine = sorted(n for n, who in held.items() if who == {os.getpid()})
    left = sorted(n for n in held if n not in mine)
    left += shm.list_segments(run_id)
    if (segments.SHM_DIR / segments.lease_name(run_id)).exists() and not mine:
        left.append(segments.lease_name(run_id))  # (kept on purpose for the ones we hold)
    return left, mine


def _release_harness_segments(robot: str) -> list[str]:
    """At the harness's end: the runs' segments its own watcher held (nothing else will use
    Zenoh in this process), then what a dead run of the robot still left."""
    from cans.agents.runtime import segments

    report = segments.remove_held_only_by(_RUN_SEGMENTS, [os.getpid()])
    segments.clean_dead_runs(robot)
    _RUN_SEGMENTS.clear()
    return report.in_use + report.refused


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``cans bench faults`` (and of ``python -m cans.agents.faults``)."""
    p.add_argument("--source", default="synthetic")
    p.add_argument("--frames", type=int, default=150)
    p.add_argument(
        "--kill-at",
        type=int,
        default=60,
        help="the sensor's position in the recording at the kill, frames",
    )
    p.add_argument("--victims", default=",".join(AGENTS), help="comma-separated agents")
    p.add_argument(
        "--garbage", action="store_true", help="also a run with garbage injected on every topic"
    )
    p.add_argument("--rate", choices=["1", "max"], default="1")
    p.add_argument("--out", required=True)
    p.add_argument("--config")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument(
        "--keep-pruning",
        action="store_true",
        help="leave dbutil's pruning of one-off features on (by default it is switched off, "
        "slam.prune_after_s=0, so that every committed feature must survive a kill)",
    )


def main(args: argparse.Namespace) -> int:
    """Run the fault runs the options name; print a line (or JSON) per run."""
    overrides = list(args.overrides)
    if not args.keep_pruning:
        overrides.append("slam.prune_after_s=0")
    out = Path(args.out)
    results = []
    victims = [v for v in args.victims.split(",") if v]
    for v in victims:
        r = fault_run(
            out / f"kill-{v}", source=args.source, frames=args.frames, victim=v,
            kill_at=args.kill_at, rate=args.rate, config_file=args.config,
            overrides=tuple(overrides),
        )  # fmt: skip
        results.append(r)
        if not args.json:
            print(json.dumps(r), flush=True)
    if args.garbage:
        r = fault_run(
            out / "garbage", source=args.source, frames=args.frames, garbage=True,
            rate=args.rate, config_file=args.config, overrides=tuple(overrides),
        )  # fmt: skip
        results.append(r)
        if not args.json:
            print(json.dumps(r), flush=True)
    from cans.config import load_config

    still = _release_harness_segments(load_config(args.config, overrides).bus.robot)
    if args.json:
        print(json.dumps(results, indent=2))
    leaks = [r["victim"] or "garbage" for r in results if r.get("shm_left")]
    lost = [r["victim"] for r in results if r.get("unaccounted")]
    if lost:
        print(
            f"committed features neither in map.sqlite nor in its removal journal after a kill "
            f"of: {lost}",
            file=sys.stderr,
        )
    if leaks or still:
        print(
            f"shared memory left in /dev/shm after: {leaks or 'none'}; still held at the "
            f"harness's end: {still or 'none'}",
            file=sys.stderr,
        )
    return 1 if leaks or still or lost else 0


def cli(argv: list[str] | None = None) -> int:
    """``python -m cans.agents.faults`` (the old path of ``cans bench faults``)."""
    p = argparse.ArgumentParser(prog="cans bench faults", description=__doc__)
    p.add_argument("--json", action="store_true")
    add_arguments(p)
    return main(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(cli())
