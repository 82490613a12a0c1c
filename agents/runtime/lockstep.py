"""The lockstep runtime: every agent in one process on an in-process bus, stepped in a fixed
order once per frame, so that the same input gives byte-identical trajectories, maps and
feature dumps (timings aside).

Order per frame (DESIGN.md): sensor publishes the frame and its IMU samples → slam predicts to
the frame time (visual odometry) → imaging extracts features → match associates them with the
store → slam updates and fills the buffer → dbutil applies the buffer to the store and commits
→ planner, at its own rate in frame time, replans → mission (with ``mission``), at its own
rate, chooses the next goal.

With a mission on ``synthetic[:SEED]`` the source is the active one
(:class:`~cans.imaging.sources.synthetic.active.ActiveSource`): the camera follows the newest
``planning/trajectory`` (the runner hands each one to the source as it is published), so frame
k+1 depends on the agents' work on frame k and the read-ahead thread is off. ``summary.json``
then has ``mission`` (the mission agent's final status and decision times) and ``active``
(collisions, distance travelled; :meth:`ActiveSource.report`).

:func:`run_lockstep` writes into the run folder: ``trajectory.tum``, ``map.sqlite``,
``map.json``, ``timing.csv`` (``frame,stage,ms`` with a ``total`` row per frame),
``summary.json`` and, when asked, ``features.jsonl``.

With ``read_ahead`` (the default) the source is wrapped in an
:class:`~cans.agents.runtime.prefetch.ImagingPrefetcher`: a thread reads frame k+1 and runs the imaging
module on it while the agents step through frame k. The imaging module is a pure function of
the frame, so the outputs are the same byte for byte as without read-ahead; the step order the
agents see is unchanged. Timing rows then mean: ``imaging`` the time the imaging agent held up
the frame (waiting for the thread, publishing), ``imaging.compute`` (and ``imaging.channels``,
``.segment``, ``.extract``) the work itself, done in the thread; ``total`` is the wall time of
the frame in the stepping thread.
"""

from __future__ import annotations

import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cans.agents.runtime.agent import RunContext
from cans.agents.runtime.bus import InProcessBus
from cans.agents.runtime.registry import agent_class
from cans.agents.runtime.run_folder import (
    RunError,
    open_features_file,
    prepare_run_dir,
    write_summary,
    write_timing_csv,
)
from cans.config import CansConfig
from cans.imaging.frames import Source
from cans.imaging.io import features_line

__all__ = ["run_lockstep"]


@dataclass
class _Timing:
    rows: list[tuple[int, str, float]] = field(default_factory=list)
    frame: int = 0

    def __call__(self, stage: str, ms: float) -> None:
        self.rows.append((self.frame, stage, float(ms)))


def _timed(timing: _Timing, stage: str, fn, *args) -> Any:
    t0 = time.perf_counter()
    out = fn(*args)
    timing(stage, (time.perf_counter() - t0) * 1e3)
    return out


def run_lockstep(
    source: str | Source,
    out_dir: str | Path,
    config: CansConfig | None = None,
    *,
    frames: int | None = None,
    dump_features: bool = False,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    read_ahead: int = 2,
    mission: Any = None,
    prewarm_kernels: bool = True,
    observer: Any = None,
) -> dict[str, Any]:
    """Run the whole system over a source in lockstep; return the summary (also in the folder).

    Parameters
    ----------
    source : str or Source
        A ``SRC`` string (``tum:PATH``, ``oni:FILE``, ``mat:FILE``, ``synthetic[:SEED]``) or an
        opened source.
    out_dir : path
        The run folder (see :func:`prepare_run_dir`).
    config : CansConfig, optional
    frames : int, optional
        Process at most this many frames.
    dump_features : bool
        Also write ``features.jsonl``.
    resume, force : bool
        Continue from the folder's map, or replace the folder's outputs.
    progress : bool
        Show a progress bar on stderr (only on a terminal).
    read_ahead : int
        Frames the imaging thread may run ahead of the agents (0: no thread, imaging runs in
        the imaging agent's step). Outputs do not depend on it.
    mission : MissionFile, optional
        Run the mission agent after the planner (:mod:`cans.agents.nodes.mission`); a
        ``synthetic[:SEED]`` source becomes the active one (module docstring).
    prewarm_kernels : bool
        When numba's cache lacks the kernels (a first run), compile them in two processes
        before the first frame (:mod:`cans.agents.runtime.prewarm`); the outputs are the same
        either way.
    observer : callable, optional
        ``observer(frame_index, stamp_s, context)`` after every frame's agents (benchmarks).
    """
    from cans.kvdb.store import Store

    cfg = config or CansConfig()
    if mission is not None:
        from cans.config.mission import with_mission

        cfg = with_mission(cfg, mission)
    if isinstance(read_ahead, bool) or not isinstance(read_ahead, int) or read_ahead < 0:
        raise RunError(f"read_ahead: expected an int >= 0, got {read_ahead!r}")
    if frames is not None and int(frames) < 1:
        raise RunError(f"--frames: expected a positive number, got {frames!r}")
    if prewarm_kernels:
        from cans.agents.runtime.prewarm import prewarm

        # a first run compiles in two processes before the first frame (one line says so)
        prewarm(cfg, writable_frames=read_ahead > 0 and mission is None)
    active = None
    if isinstance(source, str) and mission is not None:
        from cans.imaging.sources.synthetic.active import mission_source

        active = mission_source(source, cfg, mission)
    if active is not None:
        src_name, src = source, active
    elif isinstance(source, str):
        from cans.imaging.sources import open_source

        src_name = source
        src = open_source(source, cfg, frames=frames)  # first: a bad SRC leaves DIR untouched
    else:
        src_name = type(source).__name__
        src = source
    try:
        out = prepare_run_dir(out_dir, resume=resume, force=force)
    except BaseException:
        if src is not source:
            src.close()
        raise
    store = Store.open(out / "map.sqlite", cfg.kvdb.metrics, cfg.kvdb)
    timing = _Timing()
    feat_file = open_features_file(out) if dump_features else None

    def sink(stamp_s: float, feats: list) -> None:
        if feat_file is not None:
            feat_file.write(features_line(stamp_s, feats))

    ctx = RunContext(
        config=cfg,
        out_dir=out,
        run_id="lockstep",
        store=store,
        source=src_name,
        timing=timing,
        frame_source=src,
        features_sink=sink,
        resume_trajectory=False,
        mission=mission,
    )
    if callable(getattr(src, "follow", None)):
        read_ahead = 0  # the next frame depends on this frame's plan
    bus = InProcessBus(cfg.bus)
    sensor = agent_class("sensor")(bus, ctx)
    slam = agent_class("slam")(bus, ctx)
    imaging = agent_class("imaging")(bus, ctx)
    if read_ahead:  # before any setup(): the sensor opens its frame source there
        from cans.agents.runtime.prefetch import ImagingPrefetcher

        # the imaging agent's own (stateless) pipeline, so the results are the ones it computes
        pre = ImagingPrefetcher(src, imaging.pipeline, depth=read_ahead)
        ctx.frame_source = ctx.imaging_prefetch = pre
    match = agent_class("match")(bus, ctx)
    dbutil = agent_class("dbutil")(bus, ctx)
    planner = agent_class("planner")(bus, ctx)
    agents = [sensor, slam, imaging, match, dbutil, planner]
    mission_agent = None
    if mission is not None:
        mission_agent = agent_class("mission")(bus, ctx)
        agents.append(mission_agent)
    if callable(getattr(src, "follow", None)):
        from cans.agents.runtime.bus import Topic

        def _follow(key: str, msg: Any) -> None:
            src.follow(msg.stamp_s, msg.t_s, msg.position_m, msg.velocity_mps, msg.success)

        bus.subscribe(Topic.TRAJECTORY, _follow)
    loop = None
    if cfg.slam.loop_closure:
        # lockstep only (no realtime loop process yet), so not in the registry
        from cans.agents.nodes.loop import LoopAgent

        loop = LoopAgent(bus, ctx)
        agents.append(loop)  # last: it reads the frame's final state, and finishes last
    for a in agents:
        a.setup()
    try:
        total = len(src)
    except TypeError:
        total = None
    if frames is not None and total is not None:
        total = min(total, int(frames))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="frame", file=sys.stderr, disable=None, desc="cans run")
    n = 0
    wall0 = time.perf_counter()
    observed = []
    error: BaseException | None = None
    try:
        while frames is None or n < int(frames):
            timing.frame = n
            t0 = time.perf_counter()
            if not _timed(timing, "sensor", sensor.step, 0.0):
                timing.rows = [r for r in timing.rows if r[0] != n]
                break
            now = sensor.last_stamp_s
            _timed(timing, "slam.predict", slam.step, now)
            _timed(timing, "imaging", imaging.step, now)
            _timed(timing, "match", match.step, now)
            _timed(timing, "slam.update", slam.step, now)
            _timed(timing, "dbutil", dbutil.step, now)
            _timed(timing, "planner", planner.step, now)
            if mission_agent is not None:
                _timed(timing, "mission", mission_agent.step, now)
            if loop is not None:
                _timed(timing, "loop", loop.step, now)
            timing("total", (time.perf_counter() - t0) * 1e3)
            res = imaging.last_result
            observed.append(0 if res is None else len(res.features))
            n += 1
            if observer is not None:
                observer(n - 1, now, ctx)
            if bar is not None:
                bar.update(1)
    except BaseException as exc:  # the outputs so far are still written, then it is re-raised
        error = exc
    finally:
        if bar is not None:
            bar.close()
        for a in agents:
            a.finish()
        if feat_file is not None:
            feat_file.close()
    wall_s = time.perf_counter() - wall0
    write_timing_csv(out, timing.rows)
    per_stage: dict[str, list[float]] = defaultdict(list)
    for _, stage, ms in timing.rows:
        per_stage[stage].append(ms)
    rows = store.rows()
    kinds = list(rows.kinds)
    summary = {
        "mode": "lockstep",
        "read_ahead": int(read_ahead),
        "source": src_name,
        "frames": n,
        "wall_s": round(wall_s, 3),
        "fps": round(n / wall_s, 3) if wall_s > 0 else 0.0,
        "stage_median_ms": {k: round(float(np.median(v)), 3) for k, v in sorted(per_stage.items())},
        "features": {
            "map_total": len(rows),
            "map_ellipsoids": kinds.count("ellipsoid"),
            "map_prisms": kinds.count("prism"),
            "map_areas": kinds.count("area"),
            "observed_per_frame_mean": round(float(np.mean(observed)), 3) if observed else 0.0,
        },
        "skipped_frames": {
            "non_monotonic": int(sensor.counters["non_monotonic"]),
            "intrinsics_changed": int(sensor.counters["intrinsics_changed"]),
            "unreadable": int(getattr(src, "skipped", 0)),
        },
        "dropped_messages": bus.drop_summary(),
        "agents": {a.name: a.stats() for a in agents},
        "slam": slam.run_summary(),
        "store": {
            "static_rebuilds": int(store.stats.total_static_rebuilds),
            "dynamic_inserts": int(store.stats.total_dynamic_inserts),
        },
    }
    if mission_agent is not None:
        summary["mission"] = mission_agent.run_summary()
    if callable(getattr(src, "report", None)):
        summary["active"] = src.report()
    if error is not None:
        summary["error"] = f"{type(error).__name__}: {error}"
    write_summary(out, summary)
    store.close()
    bus.close()
    if error is not None:
        raise error
    return summary
