"""The run's Zenoh router, a child process of the supervisor.

``python -m cans.agents.runtime.router --listen EP [--listen EP ...] [--connect EP ...]``

It opens a Zenoh session in router mode (shared-memory transport on, as the agents' sessions
have it) and prints one line on stdout: ``ready <pid>`` once the session is open, or
``error <text>`` (exit 2) when it cannot be (a port already taken). It then waits until its
stdin ends -- the supervisor closes it, or dies -- or a SIGTERM / SIGINT, and exits 0.

Why a process of its own: every process that maps a Zenoh shared-memory segment holds it until
it exits (closing the session does not release it), and a router maps the segments of every
agent whose large payloads it forwards. When the supervisor was the router, the segments of
its agents were therefore held by the supervisor itself until its very end, and nothing could
tell them from the supervisor's own ones, which a later run in the same process still needs.
With the router in a child, the supervisor's own session has no shared memory at all, and
once the router and the agents have exited every segment of the run is unheld and removed
(:mod:`cans.agents.runtime.segments`).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Sequence

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the router until stdin ends or a stop signal; return the exit code."""
    p = argparse.ArgumentParser(prog="python -m cans.agents.runtime.router")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    args = p.parse_args(argv)

    from cans.agents.runtime.bus import zenoh_config
    from cans.config.bus import BusConfig
    from cans.config.errors import CansError

    def on_signal(_signum: int, _frame: object) -> None:
        os.write(stop_w, b"\0")  # no lock taken in a handler (SignalRelay's reason)

    stop_r, stop_w = os.pipe()
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        import zenoh

        conf = zenoh_config(
            BusConfig(mode="router", listen=list(args.listen), connect=list(args.connect)),
            shared_memory=True,
        )
        session = zenoh.open(conf)
    except (CansError, Exception) as exc:  # one line for the supervisor, which raises it
        text = " ".join(str(exc).split())[:2000]
        print(f"error {type(exc).__name__}: {text}", flush=True)
        return 2
    print(f"ready {os.getpid()}", flush=True)

    def watch_stdin() -> None:
        try:
            while sys.stdin.buffer.read1(4096):
                pass
        except (OSError, ValueError):
            pass
        os.write(stop_w, b"\0")

    threading.Thread(target=watch_stdin, name="stdin-eof", daemon=True).start()
    os.read(stop_r, 1)  # a signal or the end of stdin
    try:
        session.close()
    finally:
        # no interpreter finalisation: nothing is left to flush, and zenoh's threads must not
        # hold the exit (docs/realtime.md, "Clean stops")
        sys.stdout.flush()
        os._exit(0)
    return 0  # pragma: no cover


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
