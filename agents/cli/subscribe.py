"""``cans subscribe``: print the live messages of a topic of a running system."""

from __future__ import annotations

import argparse
from typing import Any

from cans.agents.cli import add_config_options, config_from_args
from cans.agents.cli.query import add_client_options, client_bus
from cans.config.errors import InputError

#: Short names accepted for TOPIC.
ALIASES = {
    "rgbd": "sensor/rgbd",
    "imu": "sensor/imu",
    "features": "imaging/features",
    "matches": "match/matches",
    "state": "slam/state",
    "buffer": "kvdb/buffer",
    "goal": "planning/goal",
    "trajectory": "planning/trajectory",
    "health": "health/*",
}
#: Arrays up to this many entries are printed in full, larger ones as dtype and shape.
SMALL = 16


def summarise(value: Any) -> Any:
    """A JSON-ready summary of a message field: small arrays as lists, big ones as
    ``{"dtype", "shape"}`` (plus min/max when numeric), records as dicts, long lists counted."""
    import numpy as np

    from cans.agents.runtime.messages import BaseRecord

    if isinstance(value, np.ndarray):
        if value.size <= SMALL:
            return value.tolist()
        out: dict[str, Any] = {"dtype": str(value.dtype), "shape": list(value.shape)}
        if value.dtype.kind in "iuf":
            finite = value[np.isfinite(value)] if value.dtype.kind == "f" else value
            if finite.size:
                out["min"] = float(finite.min())
                out["max"] = float(finite.max())
        return out
    if isinstance(value, BaseRecord):
        return {n: summarise(getattr(value, n)) for n in type(value).model_fields}
    if isinstance(value, (list, tuple)):
        if len(value) > SMALL:
            return {"count": len(value), "first": summarise(value[0])}
        return [summarise(v) for v in value]
    if isinstance(value, dict):
        return {str(k): summarise(v) for k, v in value.items()}
    if isinstance(value, float) and value != value:
        return None
    return value


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``subscribe`` command."""
    p = sub.add_parser(
        "subscribe",
        help="print live messages of a topic (features, state, trajectory, ...)",
        description="Subscribe to a topic of a running system over Zenoh and print each "
        "message on one line (arrays summarised). TOPIC is a topic such as slam/state (wildcards "
        f"* and ** allowed) or a short name: {', '.join(ALIASES)}.",
    )
    p.add_argument("topic", metavar="TOPIC")
    p.add_argument("--count", type=int, metavar="N", help="stop after N messages")
    p.add_argument("--timeout", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    add_client_options(p)
    add_config_options(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``cans subscribe``; exit 0, or 2 when ``--count`` was not reached in ``--timeout``."""
    import json
    import queue
    import time

    from cans.agents.runtime.bus import key_pattern

    topic = ALIASES.get(args.topic, args.topic)
    if args.count is not None and args.count < 1:
        raise InputError(f"--count: expected N >= 1, got {args.count}")
    if args.timeout is not None and not args.timeout > 0:
        raise InputError(f"--timeout: expected seconds > 0, got {args.timeout}")
    config = config_from_args(args)
    q: queue.Queue = queue.Queue(maxsize=1000)

    def on_msg(key: str, msg: Any) -> None:
        try:
            q.put_nowait((key, msg))
        except queue.Full:
            pass

    n = 0
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    with client_bus(args, config) as bus:
        pattern = key_pattern(bus.robot, topic)
        bus.subscribe(topic, on_msg)
        while args.count is None or n < args.count:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                break
            try:
                key, msg = q.get(timeout=left)
            except queue.Empty:
                break
            n += 1
            fields = {f: summarise(getattr(msg, f)) for f in type(msg).model_fields}
            if args.json:
                print(json.dumps({"key": key, **fields}), flush=True)
            else:
                body = " ".join(f"{k}={json.dumps(v)}" for k, v in fields.items() if k != "kind")
                print(f"{key} {msg.kind} {body}", flush=True)
    if args.count is not None and n < args.count:
        raise InputError(f"received {n} of {args.count} messages on {pattern} in {args.timeout} s")
    return 0
