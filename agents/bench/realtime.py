"""Realtime run under a query flood: frame rate and query round trips, flood over baseline.

``cans bench realtime [--source SRC] [--frames N] [--flood-qps 2000] [--probe-qps 200]
[--pairs K] [--query-via direct|router] [--out DIR] [--json]`` runs K pairs of whole realtime
runs (``cans launch`` as a subprocess, the default manifest unless ``--config`` / ``--set`` say
otherwise; :func:`cans.agents.bench.faults.fault_run` does each run), alternating:

- **baseline**: the replay alone (with the probe, when ``--probe-qps`` > 0);
- **flood**: the same while an open-loop load process sends range queries at ``--flood-qps``
  for the whole run, in a session of its own at normal priority, to where ``cans query`` goes
  first (the query agent's own endpoint, ``launch.agents.query.listen``), or to the router
  with ``--query-via router``.

It reports the rate through imaging of each run (``fps_while_running`` of ``summary.json``),
the ratio ``flood_fps_over_baseline`` (issue 7 asks for more than 0.8 at 2000 q/s), the
query agent's answered and refused counts, what the load sent and got back, the latency from
a frame to its SLAM state and to its features (as ``cans bench bus --only e2e``), and, with a probe, the round trips of range queries sent one at a time while the pipeline runs (p50,
p99 of the answered ones).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path
from typing import Any

USES_CONFIG = True


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``cans bench realtime``."""
    parser.add_argument(
        "--source", default="synthetic", help="what the sensor replays (default synthetic)"
    )
    parser.add_argument("--frames", type=int, default=300, help="frames of each run (300)")
    parser.add_argument("--flood-qps", type=float, default=2000.0, help="load, queries/s")
    parser.add_argument(
        "--probe-qps",
        type=float,
        default=0.0,
        help="also time range queries sent one at a time at this rate in every run (0: off)",
    )
    parser.add_argument("--pairs", type=int, default=1, help="baseline/flood pairs (1)")
    parser.add_argument(
        "--query-via",
        choices=["direct", "router"],
        default="direct",
        help="where the load and the probe connect (default: the query agent's own endpoint)",
    )
    parser.add_argument(
        "--flood-nice",
        type=int,
        default=0,
        choices=range(20),
        metavar="0..19",
        help="niceness of the load process (0: a client on this host at normal priority; 19 "
        "stands in for one on another host)",
    )
    parser.add_argument("--rate", choices=["1", "max"], default="1", help="replay rate (1)")
    parser.add_argument("--out", help="folder for the runs (default: a temporary one)")


def _row(r: dict[str, Any]) -> dict[str, Any]:
    keep = (
        "fps_while_running",
        "imaging_frames",
        "rc",
        "restarts",
        "query_counters",
        "frame_to_state_ms",
        "frame_to_features_ms",
    )
    out = {k: r.get(k) for k in keep}
    for k in ("flood", "probe"):
        if k in r:
            out[k] = r[k]
    return out


def flood_ratios(runs: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """``flood_fps_over_baseline`` (median flooded rate over median baseline rate) and
    ``per_pair`` (each flooded run over the baseline run before it) of ``runs``
    (``{"baseline": [...], "flood": [...]}``, rows with ``fps_while_running``; a run without a
    rate counts as 0). NaN where a baseline rate is 0."""
    fps = {n: [r["fps_while_running"] or 0.0 for r in runs[n]] for n in ("baseline", "flood")}
    base, flood = fps["baseline"], fps["flood"]
    if len(base) != len(flood) or not base:
        raise ValueError(f"expected pairs of runs, got {len(base)} baselines, {len(flood)} floods")
    med = statistics.median(base)
    return {
        "flood_fps_over_baseline": statistics.median(flood) / med if med > 0 else float("nan"),
        "per_pair": [f / b if b > 0 else float("nan") for b, f in zip(base, flood, strict=True)],
    }


def main(args: argparse.Namespace) -> int:
    """Run the pairs; print a table (or one JSON object with ``--json``)."""
    from cans.agents.bench.faults import fault_run
    from cans.config.errors import InputError

    if args.frames < 1 or args.pairs < 1:
        raise InputError("--frames and --pairs: expected >= 1")
    if not args.flood_qps > 0:
        raise InputError(f"--flood-qps: expected > 0, got {args.flood_qps}")
    if not args.probe_qps >= 0:
        raise InputError(f"--probe-qps: expected >= 0, got {args.probe_qps}")
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="cans-bench-realtime-")
        out = Path(tmp.name)
    else:
        out = Path(args.out)
    runs: dict[str, list[dict[str, Any]]] = {"baseline": [], "flood": []}
    try:
        for k in range(args.pairs):
            for name, qps in (("baseline", None), ("flood", args.flood_qps)):
                r = fault_run(
                    out / f"{name}-{k}", source=args.source, frames=args.frames,
                    flood_qps=qps, flood_nice=args.flood_nice, query_via=args.query_via,
                    probe_qps=args.probe_qps or None, rate=args.rate,
                    config_file=args.config, overrides=tuple(args.overrides),
                )  # fmt: skip
                runs[name].append(_row(r))
    finally:
        if tmp is not None:
            tmp.cleanup()
    res: dict[str, Any] = {
        "source": args.source,
        "frames": args.frames,
        "flood_qps": args.flood_qps,
        "query_via": args.query_via,
        "runs": runs,
        "ratios": flood_ratios(runs),
    }
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(
        f"{args.source}, {args.frames} frames at --rate {args.rate}; load {args.flood_qps:g} q/s "
        f"to the {'query agent' if args.query_via == 'direct' else 'router'}"
    )
    for name, rs in runs.items():
        for r in rs:
            line = f"  {name:<8} {r['fps_while_running'] or 0:6.2f} frames/s through imaging"
            q = r.get("query_counters") or {}
            line += f"; query agent answered {q.get('queries', 0)}"
            line += f", refused {q.get('query_overloaded', 0)}"
            e2e = r.get("frame_to_state_ms")
            if e2e:
                line += f"; frame to state p50 {e2e['p50']} ms"
            if "flood" in r:
                line += f"; load sent {r['flood']['sent']}, got {r['flood']['replies']} back"
            if "probe" in r:
                p = r["probe"]
                line += f"; probe p50 {p['p50_us']} p99 {p['p99_us']} us ({p['answered']} answered)"
            if r["restarts"] or r["rc"] != 0:
                line += f"; restarts {r['restarts']}, exit {r['rc']}"
            print(line)
    ratios = res["ratios"]
    pairs = ", ".join(f"{x:.3f}" for x in ratios["per_pair"])
    print(f"ratios: flood_fps_over_baseline {ratios['flood_fps_over_baseline']:.3f} ({pairs})")
    return 0
