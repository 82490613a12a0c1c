"""``cans query``: a range query on a running map over Zenoh (the query agent answers)."""

from __future__ import annotations

import argparse
import math
from typing import Any

from cans.agents.cli import add_config_options, config_from_args
from cans.config.errors import InputError


def parse_range(text: str) -> tuple[str, float | None, float | None]:
    """Parse ``metric=lo:hi`` (a missing or empty side is unbounded: ``x=:1``, ``y=0:``).

    Raises
    ------
    InputError
        Not of that form, a bound that is not a number, or ``lo > hi``.
    """
    name, eq, rest = str(text).partition("=")
    name = name.strip()
    if not eq or not name or ":" not in rest:
        raise InputError(f"--range {text!r}: expected metric=lo:hi, e.g. x=-1:1 or z=:2")
    lo_s, _, hi_s = rest.partition(":")
    bounds: list[float | None] = []
    for side, s in (("lo", lo_s.strip()), ("hi", hi_s.strip())):
        if s == "":
            bounds.append(None)
            continue
        try:
            v = float(s)
        except ValueError:
            raise InputError(f"--range {text!r}: {side} {s!r} is not a number") from None
        if math.isnan(v):
            raise InputError(f"--range {text!r}: {side} is NaN; leave the side empty instead")
        bounds.append(None if math.isinf(v) else v)
    lo, hi = bounds
    if lo is not None and hi is not None and lo > hi:
        raise InputError(f"--range {text!r}: lo {lo} > hi {hi}")
    return name, lo, hi


def add_client_options(p: argparse.ArgumentParser) -> None:
    """``--connect`` (repeatable) and ``--robot`` for Zenoh clients."""
    from cans.config.launch import ZenohEndpoints

    router = ZenohEndpoints().listen[0]
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint of the run (repeatable; default: the configured router, "
        f"launch.zenoh.listen, i.e. {router}; cans query tries the query agent's own "
        "endpoint, launch.agents.query.listen, first)",
    )
    p.add_argument("--robot", help="robot name (default: bus.robot of the configuration)")


def client_bus(args: argparse.Namespace, config: Any, *, direct: str | None = None) -> Any:
    """A client :class:`~cans.agents.runtime.bus.ZenohBus` connecting to ``args.connect``.

    Without ``--connect``: the run's router (``launch.zenoh.listen``), preceded, with
    ``direct`` (a queryable topic), by the own endpoints of the agents answering it
    (``listen`` of their manifest entries). A Zenoh client connects to the first endpoint that
    answers, so a query goes to the query agent in one hop when it listens, and through the
    router otherwise.

    Raises
    ------
    BusError
        Nothing answers at the endpoints (the message names them).
    """
    from cans.agents.runtime.bus import BusError, ZenohBus
    from cans.config.bus import BusConfig

    connect = args.connect
    if not connect:
        first = config.launch.query_endpoints(direct) if direct is not None else []
        connect = first + [e for e in config.launch.zenoh.listen if e not in first]
    cfg = BusConfig(
        robot=args.robot or config.bus.robot,
        mode="client",
        listen=[],
        connect=connect,
        max_message_bytes=config.bus.max_message_bytes,
    )
    try:
        # a one-shot client: no shared memory, so it leaves no segment in /dev/shm
        return ZenohBus(cfg, shared_memory=False)
    except BusError as exc:
        raise BusError(
            f"cannot reach a CANS run at {connect} (is `cans launch` running there?): {exc}"
        ) from None


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``query`` command."""
    p = sub.add_parser(
        "query",
        help="range query on the map of a running system over Zenoh",
        description="Send a range query (closed interval per metric) to the query agent of a "
        "running system and print the matching features. Exit 2 when no query agent answers.",
    )
    p.add_argument(
        "--range",
        dest="ranges",
        action="append",
        default=[],
        type=str,
        metavar="METRIC=LO:HI",
        help="bounds on one metric, e.g. x=-1:1, z=:2 (repeatable)",
    )
    p.add_argument(
        "--kind", choices=["ellipsoid", "prism", "area"], help="only features of this kind"
    )
    p.add_argument(
        "--class",
        dest="area_class",
        metavar="NAME",
        help="only areas of interest of this class (imaging.areas.classes, e.g. flat; implies "
        "--kind area): the range area_class=CODE:CODE",
    )
    p.add_argument("--limit", type=int, default=1000, help="most features returned (1000)")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="seconds (2)")
    p.add_argument("--json", action="store_true", help='print {"features": [...]} as JSON')
    p.add_argument(
        "--local",
        nargs="?",
        const="",
        default=None,
        metavar="RUN_ID",
        help="read the map of a run on this host from shared memory (cans.kvdb.attach), not "
        "over Zenoh; RUN_ID: which run (default: the only one running)",
    )
    add_client_options(p)
    add_config_options(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``cans query``."""

    from cans.agents.runtime.bus import BusError, Topic, key_expr
    from cans.agents.runtime.messages import MAX_QUERY_LIMIT, RangeQueryMsg

    bounds = {}
    for r in args.ranges:
        name, lo, hi = parse_range(r)
        if name in bounds:
            raise InputError(f"--range: metric {name!r} given twice")
        bounds[name] = [lo, hi]
    config = config_from_args(args)
    kind = args.kind
    if args.area_class is not None:
        if kind not in (None, "area"):
            raise InputError(f"--class: only areas have a class, not --kind {kind}")
        if "area_class" in bounds:
            raise InputError("--class and --range area_class=...: give one of them")
        try:
            code = float(config.imaging.areas.code(args.area_class))
        except ValueError as exc:
            raise InputError(f"--class: {exc}") from None
        bounds["area_class"] = [code, code]
        kind = args.kind = "area"
    if not 1 <= args.limit <= MAX_QUERY_LIMIT:
        raise InputError(f"--limit: expected 1 .. {MAX_QUERY_LIMIT}, got {args.limit}")
    if not args.timeout > 0:
        raise InputError(f"--timeout: expected seconds > 0, got {args.timeout}")
    try:
        request = RangeQueryMsg(bounds=bounds, feature_kind=kind, limit=args.limit)
    except ValueError as exc:
        raise InputError(f"invalid query: {exc}") from None
    if args.local is not None:
        features, truncated = _local(args, bounds)
        return _print(args, features, truncated)
    with client_bus(args, config, direct=Topic.QUERY) as bus:
        key = key_expr(bus.robot, Topic.QUERY)
        if not bus.wait_for_queryable(Topic.QUERY, args.timeout):
            raise BusError(
                f"no query agent answers {key} via {bus.connect} within {args.timeout} s"
            )
        replies = bus.get(Topic.QUERY, request, timeout_s=args.timeout)
    if not replies:
        raise BusError(f"no reply to the query on {key} within {args.timeout} s")
    features: list[dict] = []
    truncated = False
    for rep in replies:
        if rep.error is not None and rep.error.startswith("a reply of another version"):
            raise BusError(
                f"the query agent at {key} is of another build: {rep.error}; update one of them"
            )
        if rep.error is not None or rep.message is None:
            raise InputError(f"the query agent refused the query: {rep.error}")
        if rep.message.error is not None:
            raise InputError(f"the query agent refused the query: {rep.message.error}")
        features += rep.message.as_dicts()
        truncated |= rep.message.truncated
    return _print(args, features, truncated)


def _local(args: argparse.Namespace, bounds: dict) -> tuple[list[dict], bool]:
    """The query answered from this host's shared store (``--local``): the features as the
    query agent's reply gives them (``RangeReplyMsg.as_dicts``), and whether cut at --limit."""
    import numpy as np

    from cans.agents.runtime.messages import RangeReplyMsg
    from cans.kvdb.errors import StoreError
    from cans.kvdb.shm import attach, shared_stores

    run = args.local
    if not run:
        runs = shared_stores()
        if len(runs) != 1:
            raise StoreError(
                "--local: "
                + (f"several runs share a map here ({', '.join(runs)}): name one" if runs else
                   "no running map on this host (no cans_<run>_dbutil_ctl in /dev/shm)")
            )  # fmt: skip
        run = runs[0]
    with attach(run) as view:
        ids = view.search_ranges({k: tuple(v) for k, v in bounds.items()})
        rows = view.get(ids)
        metrics = list(view.metrics)
    keep = [i for i in range(len(rows)) if args.kind is None or rows.kinds[i] == args.kind]
    truncated = len(keep) > args.limit
    keep = np.array(keep[: args.limit], dtype=np.int64)
    # the same records as a reply over Zenoh (RangeReplyMsg.as_dicts), built the same way
    reply = RangeReplyMsg.from_table(
        np.ascontiguousarray(rows.ids[keep], dtype=np.int64),
        [rows.kinds[i] for i in keep.tolist()],
        np.ascontiguousarray(rows.n_obs[keep], dtype=np.int64),
        metrics,
        np.asarray(rows.values, dtype=np.float64)[keep],
        truncated=truncated,
    )
    return reply.as_dicts(), truncated


def _print(args: argparse.Namespace, features: list[dict], truncated: bool) -> int:
    import json

    if args.json:
        print(json.dumps({"features": features, "truncated": truncated}))
        return 0
    print(f"{len(features)} features" + (" (truncated)" if truncated else ""))
    for f in features:
        c = ", ".join(f"{v:.3f}" for v in f["centroid"])
        a = ", ".join(f"{v:.3f}" for v in f["axes"])
        print(f"  {f['id']:>6}  {f['kind']:<9}  centroid ({c})  axes ({a})  n_obs {f['n_obs']}")
    return 0
