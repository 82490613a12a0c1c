"""Benchmark of the message codec: encode and decode times against plain msgpack, same run.

``python -m cans.agents.bench.codec [--json] [--repeat N]`` (also usable as a ``cans bench``
module: :func:`add_arguments` and :func:`main`). For each message (a 640×480 RGB-D frame, 100
features, a 1000-feature range reply, a SLAM state, a range query) it reports the encoded size,
the median time of :func:`~cans.agents.runtime.messages.encode` and :func:`~cans.agents.runtime.messages.decode`
and their ratio to plain ``msgpack.packb`` / ``msgpack.unpackb`` of the same wire map (the
peer: no validation, no numpy). On a shared machine the absolute times are noisy; the ratios
are what to compare.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from typing import Any

from cans.config.metrics import GEOMETRY

__all__ = ["add_arguments", "main", "run"]


def _median_us(fn: Callable[[], Any], repeat: int, number: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return statistics.median(times) * 1e6


def _samples() -> dict[str, Any]:
    import numpy as np

    from cans.agents.runtime import messages as M

    rng = np.random.default_rng(0)
    k = M.IntrinsicsRecord(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)
    frame = M.RGBDFrameMsg(
        frame_index=0,
        stamp_s=1.0,
        rgb=rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
        depth_m=rng.uniform(0.5, 4.5, (480, 640)).astype(np.float32),
        intrinsics=k,
        T_world_camera_gt=np.eye(4),
    )
    chans = "R G B L u v".split()
    rec = M.FeatureRecord(
        kind="ellipsoid",
        centroid_m=rng.normal(size=3),
        axes_m=rng.uniform(0.05, 0.5, 3),
        quat_xyzw=[0.0, 0.0, 0.0, 1.0],
        means={c: 100.0 for c in chans},
        spreads={c: 5.0 for c in chans},
        sigmas={c: 0.1 for c in list(GEOMETRY) + chans},
        n_pixels=400,
    )
    n = 1000
    reply = M.RangeReplyMsg.from_table(
        np.arange(n), ["prism"] * n, np.ones(n, np.int64), list("xyzabc"), rng.normal(size=(n, 6))
    )
    state = M.SlamStateMsg(
        stamp_s=1.0,
        position_m=np.zeros(3),
        velocity_mps=np.zeros(3),
        quat_xyzw=[0.0, 0.0, 0.0, 1.0],
        angular_rate_rps=np.zeros(3),
        covariance=np.eye(12),
    )
    return {
        "rgbd_640x480": frame,
        "features_100": M.FeaturesMsg(stamp_s=1.0, frame_index=0, features=[rec] * 100),
        "range_reply_1000": reply,
        "slam_state": state,
        "range_query": M.RangeQueryMsg(bounds={"x": (-1.0, 1.0), "y": (0.0, 2.0)}),
    }


def run(repeat: int = 7) -> dict[str, dict[str, float]]:
    """Measure every sample message; return ``{name: {bytes, encode_us, decode_us, ...}}``."""
    import msgpack

    from cans.agents.runtime import messages as M

    out = {}
    for name, msg in _samples().items():
        data = M.encode(msg)
        plain = msgpack.unpackb(data)
        number = max(1, int(2e5 // max(len(data), 1000)))
        enc = _median_us(lambda m=msg: M.encode(m), repeat, number)
        dec = _median_us(lambda d=data: M.decode(d), repeat, number)
        pack = _median_us(lambda p=plain: msgpack.packb(p), repeat, number)
        unpack = _median_us(lambda d=data: msgpack.unpackb(d), repeat, number)
        out[name] = {
            "bytes": len(data),
            "encode_us": round(enc, 1),
            "decode_us": round(dec, 1),
            "plain_pack_us": round(pack, 1),
            "plain_unpack_us": round(unpack, 1),
            "encode_ratio": round(enc / pack, 2),
            "decode_ratio": round(dec / unpack, 2),
        }
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the codec benchmark."""
    parser.add_argument("--repeat", type=int, default=7, help="timing repeats (median)")
    if not any("--json" in a.option_strings for a in parser._actions):
        parser.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    """Run and print the benchmark; return 0."""
    res = run(max(1, int(args.repeat)))
    if args.json:
        print(json.dumps(res, sort_keys=True))
        return 0
    print(
        f"{'message':18s} {'bytes':>9s} {'encode µs':>10s} {'× packb':>8s} "
        f"{'decode µs':>10s} {'× unpackb':>9s}"
    )
    for name, r in res.items():
        print(
            f"{name:18s} {r['bytes']:9d} {r['encode_us']:10.1f} {r['encode_ratio']:8.2f} "
            f"{r['decode_us']:10.1f} {r['decode_ratio']:9.2f}"
        )
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="python -m cans.agents.bench.codec", description=__doc__)
    add_arguments(p)
    raise SystemExit(main(p.parse_args()))
