"""Bus: RGB-D frame hop, feature throughput and query round trips, Zenoh against TCP + msgpack.

Every figure is measured between two processes on loopback in the same run as its baseline, a
plain TCP socket carrying the same msgpack bytes (4-byte length prefix), so the ratios mean
something on a loaded machine:

- ``frame_hop``: a 640x480 :class:`~cans.agents.runtime.messages.RGBDFrameMsg` (about 2.1 MB) sent
  and echoed back, one at a time; the hop is half the round trip. The sender encodes, the echo
  decodes (and sends the received bytes back), the sender decodes. Zenoh with its shared-memory
  transport (payloads over 3 KB go through ``/dev/shm``), without it, and through a router (the
  realtime layout: agent client -> supervisor router -> agent client), against TCP.
- ``features``: throughput of :class:`~cans.agents.runtime.messages.FeaturesMsg` of 30 features,
  encode and decode included, publisher with blocking congestion control (no drops).
- ``query``: round trip of a :class:`~cans.agents.runtime.messages.RangeQueryMsg` answered by
  :func:`cans.agents.nodes.query.answer_query` over a store of ``--store-size`` features
  (20 000 by default: about 400 matches, a 72 KB columnar reply; 2000 gives the 40 of issue
  7), idle and while another process sends a bounded open-loop load
  (``--load-qps`` for ``--load-s`` seconds); p50 and p99 of the answered probes, which go out
  at ``--probe-qps`` (spaced like a client's queries, not back to back). ``zenoh`` is the bare
  handler (its capacity), ``zenoh_query_agent`` the :class:`~cans.agents.nodes.query.QueryAgent`
  whose rate limit refuses the excess at once: refused probes are counted (with their own
  p50), not mixed into the percentiles. ``zenoh_raw`` is the floor in the same run: a bare
  Zenoh queryable returning fixed bytes of the reply's size and a bare ``session.get`` with the
  encoded query, no codec and no search; ``zenoh_raw_direct`` the same with its callback on the
  receiving thread (``indirect=False``), as the query agent's: the ratios are given against
  both. The load process shares the machine's cores with the
  server and the probe: its CPU use (``loader_cpu``, cores) and the server's (``server_cpu``)
  over the load phase are reported with each variant, and so is the server's and the client's
  CPU time per idle probe (``server_cpu_us`` from ``/proc``, ``client_cpu_us``).
- ``e2e``: a frame's way through the realtime pipeline, a whole ``cans launch`` run of
  ``--e2e-frames`` frames of ``--e2e-source`` at ``--rate 1`` (:func:`cans.agents.bench.faults.fault_run`,
  the default manifest): from the frame's publication to its SLAM state (slam's prediction
  after its visual odometry) and to imaging's features of it, both as a watcher process sees
  them. The peer in the same run is imaging's own step median from ``summary.json``:
  ``e2e_features_p50_over_imaging_step`` is what the bus, the hand-overs, the wait for the
  latest frame and the scheduling add to imaging's compute. slam's step median is printed
  beside the state's latency but is no peer (its steps are of several kinds: odometry on a
  frame, an update on matches). There is no TCP baseline for this part: no TCP pipeline
  exists.
- ``replay``: range queries of ``--replay-limit`` features (the whole map cut there), one at a
  time at 20/s, to the query agent's own endpoint during a whole realtime run replaying
  ``--replay-frames`` frames of ``--replay-source`` (default manifest, ``--rate 1``); the rate
  through imaging in the same run is printed beside them.
- ``breakdown``: the steps of that round trip in one process, back to back (process CPU time,
  medians): the query's encode and decode, the answer (``Store.search``, ``Store.get``, the
  reply's columns), the reply's encode and decode, with the pydantic model's decode as the peer
  of the hand-written one. Warm caches make these the floor of each step.

Run ``cans bench bus [--json] [--only query] [--load-qps Q] [--load-s S] [--probe-qps P]
[--agent-max-qps R] [--e2e-source SRC] [--e2e-frames N] [--replay-source SRC]
[--replay-frames N] [--replay-limit K]``. Peers are
``python -m cans.agents.bench.bus ROLE ...``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

_PING = "cans/bench/ping"
_PONG = "cans/bench/pong"


# --------------------------------------------------------------------------------------------
# payloads and small helpers
# --------------------------------------------------------------------------------------------


def _frame_msg(seed: int = 0) -> Any:
    import numpy as np

    from cans.agents.runtime.messages import IntrinsicsRecord, RGBDFrameMsg

    rng = np.random.default_rng(seed)
    h, w = 480, 640
    return RGBDFrameMsg(
        frame_index=1,
        stamp_s=1.0,
        rgb=rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
        depth_m=rng.uniform(0.5, 4.0, size=(h, w)).astype(np.float32),
        intrinsics=IntrinsicsRecord(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=w, height=h),
    )


def _features_msg(n: int = 30, seed: int = 0) -> Any:
    import numpy as np

    from cans.agents.runtime.messages import FeatureRecord, FeaturesMsg

    rng = np.random.default_rng(seed)
    feats = [
        FeatureRecord(
            kind="ellipsoid",
            centroid_m=rng.normal(size=3),
            axes_m=rng.uniform(0.05, 0.5, 3),
            quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
            means={"L": 50.0, "u": 1.0, "v": 2.0, "R": 100.0, "G": 120.0, "B": 90.0},
            sigmas={"L": 3.0, "u": 1.0, "v": 1.0},
            n_pixels=1000,
        )
        for _ in range(n)
    ]
    return FeaturesMsg(stamp_s=1.0, frame_index=1, features=feats)


def _store(n: int, seed: int = 0) -> Any:
    import numpy as np

    from cans.config.kvdb import KvdbConfig
    from cans.kvdb.store import Store

    metrics = KvdbConfig().metrics
    rng = np.random.default_rng(seed)
    s = Store(metrics)
    s.add(rng.uniform(-5, 5, size=(n, len(metrics))), None, "ellipsoid")
    return s


def _query(i: int) -> Any:
    from cans.agents.runtime.messages import RangeQueryMsg

    c = (i % 17) * 0.5 - 4.0
    # about 2 % of the store (40 features of 2000, 400 of 20 000); the limit never cuts it
    return RangeQueryMsg(bounds={"x": [c, c + 1.0], "y": [-1.0, 1.0]}, limit=100_000)


def _zconf(listen: Sequence[str], connect: Sequence[str], *, mode: str = "peer", shm: bool = True):
    from cans.agents.runtime.bus import zenoh_config
    from cans.config.bus import BusConfig

    c = zenoh_config(BusConfig(mode=mode), listen=listen, connect=connect)
    c.insert_json5("transport/shared_memory/enabled", "true" if shm else "false")
    return c


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _send(sock: socket.socket, data: bytes) -> None:
    sock.sendall(struct.pack("<I", len(data)))
    sock.sendall(data)


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            raise ConnectionError("peer closed")
        got += k
    return bytes(buf)


def _recv(sock: socket.socket) -> bytes:
    (n,) = struct.unpack("<I", _recv_exact(sock, 4))
    return _recv_exact(sock, n)


def _pct(values: list[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def _cpu_s(pid: int) -> float:
    """User plus system CPU time of process ``pid`` so far, seconds (NaN without ``/proc``)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def _wait_matching(entity: Any, timeout: float = 10.0) -> bool:
    ev = threading.Event()
    listener = entity.declare_matching_listener(lambda st: st.matching and ev.set())
    try:
        return entity.matching_status.matching or ev.wait(timeout)
    finally:
        listener.undeclare()


# --------------------------------------------------------------------------------------------
# peer roles (each prints "ready" once set up, then serves until its stdin closes)
# --------------------------------------------------------------------------------------------


def _peer_zenoh_echo(endpoint: str, mode: str, shm: bool) -> None:
    import zenoh

    from cans.agents.runtime import messages

    with zenoh.open(_zconf([], [endpoint], mode=mode, shm=shm)) as s:
        pub = s.declare_publisher(_PONG, congestion_control=zenoh.CongestionControl.BLOCK)
        count = [0]

        def on(sample: Any) -> None:
            data = sample.payload.to_bytes()
            msg = messages.decode(data)
            count[0] += 1
            if msg.kind == "rgbd_frame" or msg.kind == "health":
                pub.put(data)

        s.declare_subscriber(_PING, on)
        print("ready", flush=True)
        sys.stdin.readline()
        print(count[0], flush=True)


def _peer_tcp_echo(port: int) -> None:
    from cans.agents.runtime import messages

    with socket.create_server(("127.0.0.1", port)) as srv:
        print("ready", flush=True)
        conn, _ = srv.accept()
        with conn:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            count = 0
            while True:
                try:
                    data = _recv(conn)
                except ConnectionError:
                    break
                msg = messages.decode(data)
                count += 1
                if msg.kind in ("rgbd_frame", "health"):
                    _send(conn, data)


def _peer_zenoh_query(endpoint: str, n: int, agent: bool = False, max_qps: float = 0.0) -> None:
    """A queryable over a store of ``n`` features: the bare handler, or the QueryAgent (with
    its rate limit, ``launch.agents.query.max_queries_per_s``, or ``max_qps`` when > 0)."""
    from cans.agents.nodes.query import answer_query
    from cans.agents.runtime.bus import Topic, ZenohBus
    from cans.config.bus import BusConfig

    store = _store(n)
    lock = threading.Lock()

    def handler(_key: str, request: Any) -> Any:
        with lock:
            return answer_query(store, request)

    with ZenohBus(BusConfig(mode="client", listen=[], connect=[endpoint])) as bus:
        if agent:
            from cans.agents.nodes.query import QueryAgent
            from cans.agents.runtime.agent import RunContext
            from cans.config import CansConfig

            cfg = CansConfig()
            spec = None
            if max_qps > 0:
                spec = cfg.launch.agents["query"].model_copy(update={"max_queries_per_s": max_qps})
            qa = QueryAgent(bus, RunContext(config=cfg, store=store, agent_spec=spec))
            qa.setup()
        else:
            bus.declare_queryable(Topic.QUERY, handler)
        print("ready", flush=True)
        sys.stdin.readline()


def _raw_reply_bytes(n: int) -> bytes:
    """The encoded answer to :func:`_query` ``(0)`` over the benchmark store of ``n`` features."""
    from cans.agents.nodes.query import answer_query
    from cans.agents.runtime import messages

    return messages.encode(answer_query(_store(n), _query(0)))


def _reply_features(n: int) -> float:
    """Median features in the replies to the 17 queries of :func:`_query` over the benchmark
    store of ``n`` features."""
    from cans.agents.nodes.query import answer_query

    store = _store(n)
    sizes = sorted(len(answer_query(store, _query(i))) for i in range(17))
    return float(sizes[8])


def _peer_zenoh_raw_query(endpoint: str, n: int, direct: bool = False) -> None:
    """A bare Zenoh queryable answering every query with the same bytes (no codec, no search):
    zenoh-python's default callback (run on a Python thread it hands each query to), or with
    ``direct`` on the receiving thread (``indirect=False``, as the query agent's)."""
    import zenoh

    data = _raw_reply_bytes(n)
    key = "cans/r0/kvdb/query"
    with zenoh.open(_zconf([], [endpoint], mode="client")) as s:

        def on(query: Any) -> None:
            with query:
                query.reply(key, data)

        s.declare_queryable(key, zenoh.handlers.Callback(on, indirect=False) if direct else on)
        print("ready", flush=True)
        sys.stdin.readline()


def _peer_tcp_query(port: int, n: int) -> None:
    from cans.agents.nodes.query import answer_query
    from cans.agents.runtime import messages

    store = _store(n)
    lock = threading.Lock()

    def serve(conn: socket.socket) -> None:
        with conn:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while True:
                try:
                    data = _recv(conn)
                    with lock:
                        reply = answer_query(store, messages.decode(data))
                    _send(conn, messages.encode(reply))
                except (ConnectionError, OSError):
                    return

    with socket.create_server(("127.0.0.1", port)) as srv:
        print("ready", flush=True)
        while True:
            conn, _ = srv.accept()
            threading.Thread(target=serve, args=(conn,), daemon=True).start()


def _ready_go_stop() -> threading.Event:
    """A peer's protocol on stdin: say "ready", wait for a line ("go"), then return an event
    that is set by the next line (or the end of stdin)."""
    print("ready", flush=True)
    sys.stdin.readline()
    stop = threading.Event()

    def until_told() -> None:
        sys.stdin.readline()
        stop.set()

    threading.Thread(target=until_told, daemon=True).start()
    return stop


def _peer_zenoh_load(endpoint: str, qps: float, seconds: float) -> None:
    """Send ``qps`` queries a second for ``seconds`` (asynchronous gets, paced by a timer), or
    until a line (or the end) on stdin; then print ``{"sent", "replies", "qps"}``.

    Replies are counted on Zenoh's own thread (``indirect=False``: no hand-over to a Python
    thread per reply), the cheapest a Python client gets: 0.34 instead of 0.57 of a core at
    2000 queries/s here.
    """
    import zenoh

    from cans.agents.runtime import messages

    payloads = [messages.encode(_query(i)) for i in range(17)]
    done = [0]
    lock = threading.Lock()

    def on_reply(_r: Any) -> None:
        with lock:
            done[0] += 1

    with zenoh.open(_zconf([], [endpoint], mode="client")) as s:
        key = "cans/r0/kvdb/query"
        stop = _ready_go_stop()
        t0 = time.monotonic()
        sent = 0
        while not stop.is_set():
            now = time.monotonic() - t0
            if now >= seconds:
                break
            due = int(now * qps)
            while sent < due:
                handler = zenoh.handlers.Callback(on_reply, indirect=False)
                s.get(key, handler, payload=payloads[sent % 17], timeout=2.0)
                sent += 1
            stop.wait(max(0.0, (sent + 1) / qps - (time.monotonic() - t0)))
        elapsed = time.monotonic() - t0
        t_last = time.monotonic() + 2.5  # the last replies, at most the gets' timeout later
        while time.monotonic() < t_last:
            with lock:
                replies = done[0]
            if replies >= sent:
                break
            time.sleep(0.01)
        print(json.dumps({"sent": sent, "replies": replies, "qps": sent / elapsed}), flush=True)


def _peer_zenoh_probe(endpoint: str, qps: float, seconds: float, limit: int = 0) -> None:
    """Range queries at ``qps`` through :class:`ZenohBus` (``get`` and the decoded reply), one
    at a time, for ``seconds`` or until a line on stdin; then print the round trips of the
    answered ones (``p50_us``, ``p99_us``, ``max_us``, ``answered``), the median features per
    answered reply (``features_p50``) and the count of the others (``refused``: an error reply
    such as ``overloaded`` or ``no map yet``; ``failed``: no reply).

    The queries are the boxes of :func:`_query`, or with ``limit`` > 0 the whole map cut at
    ``limit`` features (``RangeQueryMsg(limit=limit)``: replies of ``limit`` features once the
    map holds that many, whatever its extent)."""
    from cans.agents.runtime.bus import ZenohBus
    from cans.agents.runtime.messages import RangeQueryMsg
    from cans.config.bus import BusConfig

    queries = [RangeQueryMsg(limit=limit)] if limit > 0 else [_query(i) for i in range(17)]
    sizes: list[int] = []
    with ZenohBus(BusConfig(mode="client", listen=[], connect=[endpoint])) as bus:
        stop = _ready_go_stop()
        pacer = _Pacer(qps)
        probes: list[Probe] = []
        t_end = time.monotonic() + seconds
        while not stop.is_set() and time.monotonic() < t_end:
            pacer.wait()
            probes.append(_bus_probe(bus, queries[len(probes) % len(queries)], sizes))
    split = _split(probes)
    rtts = split["rtts"]
    res = {
        "answered": len(rtts),
        "refused": split["refused"],
        "failed": split["failed"],
        "p50_us": round(1e6 * _pct(rtts, 50)) if rtts else None,
        "p99_us": round(1e6 * _pct(rtts, 99)) if rtts else None,
        "max_us": round(1e6 * max(rtts)) if rtts else None,
        "features_p50": _pct(sizes, 50) if sizes else None,
    }
    print(json.dumps(res), flush=True)


def _peer_tcp_load(port: int, qps: float, seconds: float) -> None:
    from cans.agents.runtime import messages

    payloads = [messages.encode(_query(i)) for i in range(17)]
    with socket.create_connection(("127.0.0.1", port)) as conn:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        replies = [0]

        def reader() -> None:  # open loop like the Zenoh loader: replies read on their own
            try:
                while True:
                    _recv(conn)
                    replies[0] += 1
            except (ConnectionError, OSError):
                return

        print("ready", flush=True)
        sys.stdin.readline()
        threading.Thread(target=reader, daemon=True).start()
        t0 = time.monotonic()
        sent = 0
        stop = threading.Event()
        while time.monotonic() - t0 < seconds:
            due = int((time.monotonic() - t0) * qps)
            while sent < due:
                _send(conn, payloads[sent % 17])
                sent += 1
            stop.wait(max(0.0, (sent + 1) / qps - (time.monotonic() - t0)))
        elapsed = time.monotonic() - t0
        print(json.dumps({"sent": sent, "replies": replies[0], "qps": sent / elapsed}), flush=True)


_ROLES = {
    "zenoh-echo": lambda a: _peer_zenoh_echo(a[0], a[1], a[2] == "1"),
    "tcp-echo": lambda a: _peer_tcp_echo(int(a[0])),
    "zenoh-query": lambda a: _peer_zenoh_query(a[0], int(a[1]), a[2] == "1", float(a[3])),
    "zenoh-raw-query": lambda a: _peer_zenoh_raw_query(a[0], int(a[1]), a[2] == "1"),
    "tcp-query": lambda a: _peer_tcp_query(int(a[0]), int(a[1])),
    "zenoh-load": lambda a: _peer_zenoh_load(a[0], float(a[1]), float(a[2])),
    "tcp-load": lambda a: _peer_tcp_load(int(a[0]), float(a[1]), float(a[2])),
    "zenoh-probe": lambda a: _peer_zenoh_probe(
        a[0], float(a[1]), float(a[2]), int(a[3]) if len(a) > 3 else 0
    ),
}


class _Peer:
    """A peer process; ``start`` waits for its "ready" line."""

    def __init__(self, role: str, *args: Any, session: bool = False) -> None:
        cmd = [sys.executable, "-m", "cans.agents.bench.bus", role, *map(str, args)]
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
            start_new_session=session,  # a session (and scheduling autogroup) of its own
        )
        line = self.proc.stdout.readline().strip()
        if line != "ready":
            self.close()
            from cans.config.errors import CansError

            raise CansError(f"bench peer {role} did not start (said {line!r})")

    def go(self) -> None:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def result(self, timeout: float = 60.0) -> str:
        return self.proc.stdout.readline().strip()

    def stop(self) -> dict[str, Any]:
        """Tell a peer started with :func:`_ready_go_stop` to stop; its JSON result."""
        self.proc.stdin.write("stop\n")
        self.proc.stdin.flush()
        out = json.loads(self.result())
        self._note_segments()
        return out

    def _note_segments(self) -> None:
        """Remember the Zenoh segments the peer maps (while it still lives)."""
        from cans.agents.runtime.segments import zenoh_segments_of

        self.__dict__.setdefault("segments", set()).update(zenoh_segments_of([self.proc.pid]))

    def close(self) -> None:
        """End the peer, then remove the Zenoh segments it mapped that no process holds any
        more (Zenoh leaves them even after a clean exit). Those this process maps stay until
        it exits: some of them may be its own, which a later peer still needs."""
        if self.proc.poll() is None:
            self._note_segments()
        try:
            if self.proc.stdin and not self.proc.stdin.closed:
                self.proc.stdin.close()
        except BrokenPipeError:
            pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        if self.proc.stdout:
            self.proc.stdout.close()
        from cans.agents.runtime.segments import remove_unheld

        remove_unheld(self.__dict__.get("segments", ()))


# --------------------------------------------------------------------------------------------
# measurements
# --------------------------------------------------------------------------------------------


def _zenoh_pingpong(msg: Any, n: int, *, shm: bool, router: bool) -> list[float]:
    """Round trips (s) of ``msg`` to an echo process over Zenoh."""
    import zenoh

    from cans.agents.runtime import messages

    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    sessions = []
    if router:
        sessions.append(zenoh.open(_zconf([ep], [], mode="router", shm=shm)))
        main = zenoh.open(_zconf([], [ep], mode="client", shm=shm))
        mode = "client"
    else:
        main = zenoh.open(_zconf([ep], [], mode="peer", shm=shm))
        mode = "peer"
    sessions.append(main)
    peer = None
    try:
        got = threading.Event()
        box: list[bytes] = []

        def on(sample: Any) -> None:
            box.append(sample.payload.to_bytes())
            got.set()

        main.declare_subscriber(_PONG, on)
        pub = main.declare_publisher(_PING, congestion_control=zenoh.CongestionControl.BLOCK)
        peer = _Peer("zenoh-echo", ep, mode, int(shm))
        _wait_matching(pub)
        rtts = []
        for i in range(n + 3):
            got.clear()
            box.clear()
            t0 = time.perf_counter()
            pub.put(messages.encode(msg))
            if not got.wait(10):
                raise TimeoutError("no echo")
            messages.decode(box[0])
            if i >= 3:  # warm-up
                rtts.append(time.perf_counter() - t0)
        return rtts
    finally:
        if peer is not None:
            peer.close()
        for s in reversed(sessions):
            s.close()


def _tcp_pingpong(msg: Any, n: int) -> list[float]:
    from cans.agents.runtime import messages

    port = _free_port()
    peer = _Peer("tcp-echo", port)
    try:
        with socket.create_connection(("127.0.0.1", port)) as c:
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            rtts = []
            for i in range(n + 3):
                t0 = time.perf_counter()
                _send(c, messages.encode(msg))
                messages.decode(_recv(c))
                if i >= 3:
                    rtts.append(time.perf_counter() - t0)
        return rtts
    finally:
        peer.close()


def _zenoh_throughput(msg: Any, n: int) -> dict[str, float]:
    import zenoh

    from cans.agents.runtime import messages
    from cans.agents.runtime.messages import HealthMsg

    ep = f"tcp/127.0.0.1:{_free_port()}"
    main = zenoh.open(_zconf([ep], []))
    peer = None
    try:
        done = threading.Event()
        main.declare_subscriber(_PONG, lambda _s: done.set())
        pub = main.declare_publisher(_PING, congestion_control=zenoh.CongestionControl.BLOCK)
        peer = _Peer("zenoh-echo", ep, "peer", 1)
        _wait_matching(pub)
        end = messages.encode(HealthMsg(agent="bench", state="end", pid=0))
        t0 = time.perf_counter()
        for _ in range(n):
            pub.put(messages.encode(msg))
        pub.put(end)  # echoed once everything before it was decoded
        if not done.wait(120):
            raise TimeoutError("no end echo")
        dt = time.perf_counter() - t0
        peer.go()
        received = int(peer.result()) - 1
        return {"msgs_per_s": n / dt, "received": received, "sent": n}
    finally:
        if peer is not None:
            peer.close()
        main.close()


def _tcp_throughput(msg: Any, n: int) -> dict[str, float]:
    from cans.agents.runtime import messages
    from cans.agents.runtime.messages import HealthMsg

    port = _free_port()
    peer = _Peer("tcp-echo", port)
    try:
        with socket.create_connection(("127.0.0.1", port)) as c:
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            end = messages.encode(HealthMsg(agent="bench", state="end", pid=0))
            t0 = time.perf_counter()
            for _ in range(n):
                _send(c, messages.encode(msg))
            _send(c, end)
            _recv(c)
            dt = time.perf_counter() - t0
        return {"msgs_per_s": n / dt, "received": n, "sent": n}
    finally:
        peer.close()


class _Pacer:
    """``wait()`` returns at most ``rate`` times a second (``rate`` 0: at once), so that the
    probes arrive spaced like a client's queries rather than back to back."""

    def __init__(self, rate: float) -> None:
        self.period = 1.0 / rate if rate > 0 else 0.0
        self.next = 0.0
        self._event = threading.Event()

    def wait(self) -> None:
        if self.period:
            now = time.perf_counter()
            if self.next > now:
                self._event.wait(self.next - now)
                now = time.perf_counter()
            self.next = max(self.next + self.period, now)


#: A probe's round trip, seconds, and how it ended: ``ok`` (answered), ``refused`` (an
#: ``overloaded`` reply) or ``failed`` (a timeout or an error reply: no latency).
Probe = tuple[float, str]


def _zenoh_queries(
    n: int,
    store_n: int,
    load_qps: float,
    load_s: float,
    pacer: _Pacer,
    *,
    server: str = "bus",
    max_qps: float = 0,
) -> dict[str, Any]:
    """Query round trips over Zenoh. ``server``: ``raw`` (fixed bytes, bare ``session.get``;
    ``raw_direct`` with the callback on the receiving thread), ``bus`` (the bare handler behind
    :class:`ZenohBus`) or ``agent`` (the QueryAgent)."""
    import zenoh

    from cans.agents.runtime import messages
    from cans.agents.runtime.bus import Topic, ZenohBus
    from cans.config.bus import BusConfig

    ep = f"tcp/127.0.0.1:{_free_port()}"
    out: dict[str, Any] = {}
    with ZenohBus(BusConfig(mode="router", listen=[ep])) as bus:
        if server in ("raw", "raw_direct"):
            peer = _Peer("zenoh-raw-query", ep, store_n, int(server == "raw_direct"))
        else:
            peer = _Peer("zenoh-query", ep, store_n, int(server == "agent"), max_qps)
        try:
            if not bus.wait_for_queryable(Topic.QUERY, 10):
                raise TimeoutError("no queryable")
            queries = [_query(i) for i in range(17)]
            raw_payloads = [messages.encode(q) for q in queries]
            session = bus.session
            key = "cans/r0/kvdb/query"
            none, every = zenoh.ConsolidationMode.NONE, zenoh.QueryTarget.ALL

            def measure_raw(count: int) -> list[Probe]:
                probes = []
                for i in range(count):
                    pacer.wait()
                    t0 = time.perf_counter()
                    got = list(
                        session.get(
                            key, payload=raw_payloads[i % 17], timeout=2.0, consolidation=none,
                            target=every,
                        )
                    )  # fmt: skip
                    dt = time.perf_counter() - t0
                    probes.append(
                        (dt, "ok" if len(got) == 1 and got[0].ok is not None else "failed")
                    )
                return probes

            def measure_bus(count: int) -> list[Probe]:
                probes = []
                for i in range(count):
                    pacer.wait()
                    probes.append(_bus_probe(bus, queries[i % 17]))
                return probes

            measure = measure_raw if server.startswith("raw") else measure_bus
            loader = _Peer("zenoh-load", ep, load_qps, load_s)
            _idle_and_load(out, measure, n, loader, load_s, peer.proc.pid)
        finally:
            peer.close()
    return out


def _bus_probe(bus: Any, query: Any, sizes: list[int] | None = None) -> Probe:
    """One range query through ``bus`` (a :class:`ZenohBus`), timed to the decoded reply, and
    how it ended: ``ok``, ``refused`` (an error reply such as ``overloaded``) or ``failed``;
    the features of an answered reply are appended to ``sizes``."""
    from cans.agents.runtime.bus import Topic

    t0 = time.perf_counter()
    replies = bus.get(Topic.QUERY, query, timeout_s=2.0)
    dt = time.perf_counter() - t0
    if len(replies) != 1 or not replies[0].ok:
        return dt, "failed"
    if replies[0].message.error is not None:
        return dt, "refused"
    if sizes is not None:
        sizes.append(len(replies[0].message))
    return dt, "ok"


def _split(probes: list[Probe]) -> dict[str, Any]:
    ok = [t for t, how in probes if how == "ok"]
    refused = [t for t, how in probes if how == "refused"]
    return {
        "rtts": ok,
        "refused": len(refused),
        "failed": sum(how == "failed" for _, how in probes),
        "refused_p50": _pct(refused, 50),
    }


def _idle_and_load(
    out: dict[str, Any], measure, n: int, loader: _Peer, load_s: float, server_pid: int
) -> None:
    """The query protocol of every variant: warm up, ``n`` idle round trips, then round trips
    while ``loader`` floods the server; fills ``idle`` and ``load`` (answered probes, refused
    and failed counts) and ``load_info`` (the loader's figures, with the CPU the server and the
    loader used, in cores), and the server's and the client's CPU time per idle probe."""
    measure(20)
    s0, c0 = _cpu_s(server_pid), time.process_time()
    out["idle"] = _split(measure(n))
    out["server_cpu_us"] = 1e6 * (_cpu_s(server_pid) - s0) / n
    out["client_cpu_us"] = 1e6 * (time.process_time() - c0) / n
    try:
        loader.go()
        t0 = time.monotonic()
        s0, l0 = _cpu_s(server_pid), _cpu_s(loader.proc.pid)
        t_end = t0 + load_s * 0.9
        loaded: list[Probe] = []
        while time.monotonic() < t_end:
            loaded += measure(10)
        dt = time.monotonic() - t0
        server_cpu = (_cpu_s(server_pid) - s0) / dt
        loader_cpu = (_cpu_s(loader.proc.pid) - l0) / dt
        out["load"] = _split(loaded)
        out["load_info"] = json.loads(loader.result())
        out["load_info"]["server_cpu"] = server_cpu
        out["load_info"]["loader_cpu"] = loader_cpu
    finally:
        loader.close()


def _tcp_queries(
    n: int, store_n: int, load_qps: float, load_s: float, pacer: _Pacer
) -> dict[str, Any]:
    from cans.agents.runtime import messages

    port = _free_port()
    out: dict[str, Any] = {}
    server = _Peer("tcp-query", port, store_n)
    try:
        with socket.create_connection(("127.0.0.1", port)) as c:
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            queries = [_query(i) for i in range(17)]

            def measure(count: int) -> list[Probe]:
                probes = []
                for i in range(count):
                    pacer.wait()
                    t0 = time.perf_counter()
                    _send(c, messages.encode(queries[i % 17]))
                    messages.decode(_recv(c))
                    probes.append((time.perf_counter() - t0, "ok"))
                return probes

            loader = _Peer("tcp-load", port, load_qps, load_s)
            _idle_and_load(out, measure, n, loader, load_s, server.proc.pid)
    finally:
        server.proc.kill()
        server.close()
    return out


# --------------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------------


#: The parts of the benchmark, for ``--only``.
PARTS = ("frames", "features", "query", "e2e", "breakdown", "replay")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``cans bench bus``."""
    parser.add_argument("--frames", type=int, default=60, help="RGB-D round trips per variant")
    parser.add_argument(
        "--feature-msgs", type=int, default=3000, help="FeaturesMsg sent per variant"
    )
    parser.add_argument("--queries", type=int, default=500, help="idle query round trips")
    parser.add_argument(
        "--store-size",
        type=int,
        default=20000,
        help="features in the store (20000: the probes' replies hold about 400 features)",
    )
    parser.add_argument("--load-qps", type=float, default=2000.0, help="load, queries/s")
    parser.add_argument("--load-s", type=float, default=3.0, help="load duration, s")
    parser.add_argument(
        "--probe-qps",
        type=float,
        default=200.0,
        help="pace of the measured queries, queries/s (0: back to back)",
    )
    parser.add_argument(
        "--agent-max-qps",
        type=float,
        default=0.0,
        help="rate limit of the query agent, queries/s (default: the manifest's "
        "launch.agents.query.max_queries_per_s)",
    )
    parser.add_argument(
        "--e2e-source", default="synthetic", help="what the e2e part's run replays (synthetic)"
    )
    parser.add_argument("--e2e-frames", type=int, default=90, help="frames of the e2e run (90)")
    parser.add_argument(
        "--replay-source",
        default="synthetic",
        help="what the replay part's realtime run replays (synthetic; a TUM folder as tum:DIR)",
    )
    parser.add_argument(
        "--replay-frames", type=int, default=300, help="frames of the replay part's run (300)"
    )
    parser.add_argument(
        "--replay-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a setting of the replay part's run (repeatable), e.g. launch.agents.query.nice=0",
    )
    parser.add_argument(
        "--replay-limit",
        type=int,
        default=400,
        help="features asked by each probe of the replay part (400: the whole map cut at 400)",
    )
    parser.add_argument(
        "--only",
        action="append",
        choices=PARTS,
        help="run only this part (repeatable): " + ", ".join(PARTS),
    )


def _frame_part(args: argparse.Namespace, res: dict[str, Any]) -> None:
    from cans.agents.runtime import messages

    frame = _frame_msg()
    res["frame_bytes"] = len(messages.encode(frame))
    hop = {
        "zenoh_shm": _zenoh_pingpong(frame, args.frames, shm=True, router=False),
        "zenoh_no_shm": _zenoh_pingpong(frame, args.frames, shm=False, router=False),
        "zenoh_shm_router": _zenoh_pingpong(frame, args.frames, shm=True, router=True),
        "tcp_msgpack": _tcp_pingpong(frame, args.frames),
    }
    h = res["frame_hop_ms"] = {
        k: {"p50": 500 * _pct(v, 50), "p99": 500 * _pct(v, 99)} for k, v in hop.items()
    }
    res["ratios"].update(
        {
            "frame_hop_zenoh_shm_over_tcp": h["zenoh_shm"]["p50"] / h["tcp_msgpack"]["p50"],
            "frame_hop_zenoh_no_shm_over_tcp": h["zenoh_no_shm"]["p50"] / h["tcp_msgpack"]["p50"],
            "frame_hop_router_over_direct": h["zenoh_shm_router"]["p50"] / h["zenoh_shm"]["p50"],
        }
    )


def _features_part(args: argparse.Namespace, res: dict[str, Any]) -> None:
    from cans.agents.runtime import messages

    fm = _features_msg()
    res["feature_msg_bytes"] = len(messages.encode(fm))
    f = res["features"] = {
        "zenoh": _zenoh_throughput(fm, args.feature_msgs),
        "tcp_msgpack": _tcp_throughput(fm, args.feature_msgs),
    }
    res["ratios"]["features_zenoh_over_tcp"] = (
        f["zenoh"]["msgs_per_s"] / f["tcp_msgpack"]["msgs_per_s"]
    )


def _e2e_part(args: argparse.Namespace, res: dict[str, Any]) -> None:
    """A frame's latency to its SLAM state and to its features through a whole realtime run,
    against the step medians of slam and imaging in the same run (module notes)."""
    import tempfile
    from pathlib import Path

    from cans.agents.bench.faults import fault_run

    with tempfile.TemporaryDirectory(prefix="cans-bench-e2e-") as tmp:
        r = fault_run(Path(tmp) / "run", source=args.e2e_source, frames=args.e2e_frames)
    state, feats = r.get("frame_to_state_ms"), r.get("frame_to_features_ms")
    if r.get("rc") != 0 or not state or not feats:
        raise RuntimeError(
            f"the e2e run did not complete (exit {r.get('rc')}, agents {r.get('states')}, "
            f"frame to state {state}, frame to features {feats})"
        )
    stages = r.get("stage_median_ms") or {}
    res["e2e"] = {
        "source": args.e2e_source,
        "frames": args.e2e_frames,
        "fps_while_running": r.get("fps_while_running"),
        "frame_to_state_ms": state,
        "frame_to_features_ms": feats,
        "step_ms_median": {a: stages.get(a) for a in ("imaging", "slam")},
    }
    if stages.get("imaging"):  # slam's steps are of several kinds: its median is no peer
        res["ratios"]["e2e_features_p50_over_imaging_step"] = feats["p50"] / stages["imaging"]


def _replay_part(args: argparse.Namespace, res: dict[str, Any]) -> None:
    """Range queries of ``--replay-limit`` features, one at a time at 20/s, to the query
    agent's own endpoint while a whole realtime run (default manifest, ``--rate 1``) replays
    ``--replay-frames`` frames of ``--replay-source``; the peer in the same run is the rate
    through imaging (the pipeline the queries share the cores with)."""
    import tempfile
    from pathlib import Path

    from cans.agents.bench.faults import fault_run

    with tempfile.TemporaryDirectory(prefix="cans-bench-replay-") as tmp:
        r = fault_run(
            Path(tmp) / "run",
            source=args.replay_source,
            frames=args.replay_frames,
            probe_qps=20.0,
            probe_limit=args.replay_limit,
            overrides=tuple(args.replay_set),
        )
    probe = r.get("probe") or {}
    if r.get("rc") != 0 or not probe.get("answered"):
        raise RuntimeError(
            f"the replay run did not complete (exit {r.get('rc')}, agents {r.get('states')}, "
            f"probe {probe})"
        )
    res["replay"] = {
        "settings": list(args.replay_set),
        "source": args.replay_source,
        "frames": args.replay_frames,
        "fps_while_running": r.get("fps_while_running"),
        "probe": probe,
    }


def _cpu_us(fn, number: int = 2000, repeat: int = 5) -> float:
    """Median over ``repeat`` rounds of the process CPU time of one ``fn()``, microseconds."""
    rounds = []
    for _ in range(repeat):
        t0 = time.process_time()
        for _ in range(number):
            fn()
        rounds.append((time.process_time() - t0) / number)
    return 1e6 * sorted(rounds)[repeat // 2]


def _breakdown_part(args: argparse.Namespace, res: dict[str, Any]) -> None:
    """The steps of a query round trip in one process, back to back (warm caches: the floor of
    each step; in a real round trip each costs more), with the model's decode as the peer."""
    import numpy as np

    from cans.agents.nodes.query import answer_query, reply_from_store
    from cans.agents.runtime import messages

    store = _store(args.store_size)
    queries = [_query(i) for i in range(17)]
    qbytes = [messages.encode(q) for q in queries]
    replies = [answer_query(store, q) for q in queries]
    rbytes = [messages.encode(r) for r in replies]
    lo = np.full(len(store.metrics), np.nan)
    hi = lo.copy()
    lo[:2], hi[:2] = (-0.5, -1.0), (0.5, 1.0)
    ids = store.search(lo, hi)
    i = [0]

    def nxt() -> int:
        i[0] = (i[0] + 1) % 17
        return i[0]

    def model_decode(data: bytes) -> Any:
        saved, messages._FAST_DECODE = messages._FAST_DECODE, {}
        try:
            return messages.decode(data)
        finally:
            messages._FAST_DECODE = saved

    steps = {
        "client_encode_query": lambda: messages.encode(queries[nxt()]),
        "server_decode_query": lambda: messages.decode(qbytes[nxt()]),
        "server_decode_query_model": lambda: model_decode(qbytes[nxt()]),
        "server_answer_query": lambda: answer_query(store, queries[nxt()]),
        "store_search": lambda: store.search(lo, hi),
        "store_get": lambda: store.get(ids),
        "reply_from_store": lambda: reply_from_store(store, ids),
        "server_encode_reply": lambda: messages.encode(replies[nxt()]),
        "client_decode_reply": lambda: messages.decode(rbytes[nxt()]),
        "client_decode_reply_model": lambda: model_decode(rbytes[nxt()]),
    }
    b = res["breakdown_us"] = {name: _cpu_us(fn) for name, fn in steps.items()}
    res["ratios"]["decode_query_fast_over_model"] = (
        b["server_decode_query"] / b["server_decode_query_model"]
    )
    res["ratios"]["decode_reply_fast_over_model"] = (
        b["client_decode_reply"] / b["client_decode_reply_model"]
    )


def _query_part(args: argparse.Namespace, res: dict[str, Any]) -> None:
    common = (args.queries, args.store_size, args.load_qps, args.load_s, _Pacer(args.probe_qps))
    runs = {
        "zenoh_raw": _zenoh_queries(*common, server="raw"),
        "zenoh_raw_direct": _zenoh_queries(*common, server="raw_direct"),
        "zenoh": _zenoh_queries(*common, server="bus"),
        "zenoh_query_agent": _zenoh_queries(*common, server="agent", max_qps=args.agent_max_qps),
        "tcp_msgpack": _tcp_queries(*common),
    }
    res["query_reply_bytes"] = len(_raw_reply_bytes(args.store_size))
    res["query_reply_features"] = _reply_features(args.store_size)
    q = res["query_us"] = {
        name: {
            "idle_p50": 1e6 * _pct(r["idle"]["rtts"], 50),
            "idle_p99": 1e6 * _pct(r["idle"]["rtts"], 99),
            "load_p50": 1e6 * _pct(r["load"]["rtts"], 50),
            "load_p99": 1e6 * _pct(r["load"]["rtts"], 99),
            "server_cpu_us": r["server_cpu_us"],
            "client_cpu_us": r["client_cpu_us"],
            "load": r["load_info"],
            "probes": {
                phase: {
                    "answered": len(r[phase]["rtts"]),
                    "refused": r[phase]["refused"],
                    "failed": r[phase]["failed"],
                    "refused_p50": 1e6 * r[phase]["refused_p50"],
                }
                for phase in ("idle", "load")
            },
        }
        for name, r in runs.items()
    }
    res["ratios"].update(
        {
            "query_idle_p50_agent_over_raw": (
                q["zenoh_query_agent"]["idle_p50"] / q["zenoh_raw"]["idle_p50"]
            ),
            "query_load_p50_agent_over_raw": (
                q["zenoh_query_agent"]["load_p50"] / q["zenoh_raw"]["load_p50"]
            ),
            "query_idle_p50_agent_over_raw_direct": (
                q["zenoh_query_agent"]["idle_p50"] / q["zenoh_raw_direct"]["idle_p50"]
            ),
            "query_load_p50_agent_over_raw_direct": (
                q["zenoh_query_agent"]["load_p50"] / q["zenoh_raw_direct"]["load_p50"]
            ),
            "query_idle_p50_zenoh_over_tcp": q["zenoh"]["idle_p50"] / q["tcp_msgpack"]["idle_p50"],
            "query_load_p99_zenoh_over_tcp": q["zenoh"]["load_p99"] / q["tcp_msgpack"]["load_p99"],
            "query_load_p99_agent_over_tcp": (
                q["zenoh_query_agent"]["load_p99"] / q["tcp_msgpack"]["load_p99"]
            ),
        }
    )


def main(args: argparse.Namespace) -> int:
    """Run the benchmark; print the figures (or one JSON object with ``--json``)."""
    from cans.config.errors import InputError

    for name in ("frames", "feature_msgs", "queries", "store_size", "e2e_frames", "replay_frames"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')}: expected >= 1")
    if not (args.load_qps > 0 and args.load_s > 0):
        raise InputError("--load-qps and --load-s: expected > 0")
    for name in ("agent_max_qps", "probe_qps"):
        if not getattr(args, name) >= 0:
            raise InputError(f"--{name.replace('_', '-')}: expected >= 0")
    parts = args.only or list(PARTS)
    res: dict[str, Any] = {"ratios": {}}
    if "frames" in parts:
        _frame_part(args, res)
    if "features" in parts:
        _features_part(args, res)
    if "query" in parts:
        _query_part(args, res)
    if "e2e" in parts:
        _e2e_part(args, res)
    if "breakdown" in parts:
        _breakdown_part(args, res)
    if "replay" in parts:
        _replay_part(args, res)
    res["cpus"] = os.cpu_count()
    res["loadavg_1min"] = os.getloadavg()[0]
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    if "frame_hop_ms" in res:
        print(
            f"RGB-D frame 640x480: {res['frame_bytes'] / 1e6:.2f} MB encoded; hop = round trip / 2"
        )
        for k, v in res["frame_hop_ms"].items():
            print(f"  {k:<18} p50 {v['p50']:8.2f} ms   p99 {v['p99']:8.2f} ms")
    if "features" in res:
        print(f"FeaturesMsg of 30 features ({res['feature_msg_bytes']} B):")
        for k, v in res["features"].items():
            print(
                f"  {k:<18} {v['msgs_per_s']:10.0f} msg/s ({v['received']}/{v['sent']} delivered)"
            )
    if "breakdown_us" in res:
        print("Query round trip steps in one process, back to back (CPU us):")
        for k, v in res["breakdown_us"].items():
            print(f"  {k:<26} {v:8.1f}")
    if "query_us" in res:
        print(
            f"Range query on {args.store_size} features (round trip; replies of "
            f"{res['query_reply_features']:.0f} features, {res['query_reply_bytes']} B; server "
            "CPU per idle query; load CPU in cores):"
        )
        for k, v in res["query_us"].items():
            ld, pi, pl = v["load"], v["probes"]["idle"], v["probes"]["load"]
            print(
                f"  {k:<17} idle p50 {v['idle_p50']:6.0f} p99 {v['idle_p99']:6.0f} us "
                f"(server CPU {v['server_cpu_us']:4.0f} us/probe; {pi['refused']} refused, "
                f"{pi['failed']} failed) | load {ld['qps']:.0f} q/s ({ld['replies']}/{ld['sent']} "
                f"answered; CPU server {ld['server_cpu']:.2f} loader {ld['loader_cpu']:.2f}): "
                f"p50 {v['load_p50']:6.0f} p99 {v['load_p99']:6.0f} us over {pl['answered']} "
                f"answered probes ({pl['refused']} refused, {pl['failed']} failed)"
            )
    if "e2e" in res:
        e = res["e2e"]
        print(
            f"Frame to SLAM state and to features, realtime run of {e['frames']} frames of "
            f"{e['source']} ({e['fps_while_running']} frames/s through imaging), as a watcher "
            "sees them:"
        )
        for what, agent in (("state", "slam"), ("features", "imaging")):
            lat = e[f"frame_to_{what}_ms"]
            print(
                f"  frame to {what:<9} p50 {lat['p50']:7.1f} p90 {lat['p90']:7.1f} ms "
                f"(n {lat['n']}); {agent} step median {e['step_ms_median'][agent]} ms"
            )
    if "replay" in res:
        rp = res["replay"]
        p = rp["probe"]
        print(
            f"Range queries during a realtime replay of {rp['frames']} frames of {rp['source']} "
            f"{' '.join(rp['settings'])} "
            f"({rp['fps_while_running']} frames/s through imaging): replies of "
            f"{p['features_p50']} features, p50 {p['p50_us']} p99 {p['p99_us']} max "
            f"{p['max_us']} us over {p['answered']} answered ({p['refused']} refused, "
            f"{p['failed']} failed)"
        )
    print("ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in res["ratios"].items()))
    print(f"(load average {res['loadavg_1min']:.1f} on {res['cpus']} CPUs)")
    return 0


if __name__ == "__main__":  # a peer process
    _ROLES[sys.argv[1]](sys.argv[2:])
