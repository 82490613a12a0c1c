"""Shared memory: writer and readers in separate processes, never a torn read, cleanup."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from cans.config.errors import InputError
from cans.kvdb.errors import StoreError
from cans.kvdb.shm import (
    SharedStoreReader,
    SharedStoreWriter,
    cleanup_run,
    list_segments,
    segment_prefix,
)
from cans.kvdb.store import Store

M = ["x", "y", "z", "L"]

# The content of generation g is a pure function of g, so a reader can check a copy exactly.
_EXPECTED = textwrap.dedent(
    """
    import numpy as np
    def expected(g, m=4):
        n = 20 + (g * 37) % 3000
        base = np.arange(n, dtype=np.int64)
        return {
            "ids": base * 3 + g,
            "kinds": ((base + g) % 2).astype(np.int8),
            "n_obs": base + 1,
            "last_seen": np.full(n, float(g)),
            "values": (g + 1e-3 * np.arange(n * m)).reshape(n, m),
            "sigmas": np.full((n, m), 0.5 * g),
            "next_id": np.array([3 * n + g], dtype=np.int64),
        }
    """
)
_ns: dict = {}
exec(_EXPECTED, _ns)
expected = _ns["expected"]


def _run_id() -> str:
    return f"t{os.getpid()}-{np.random.default_rng().integers(1 << 30)}"


def test_prefix_and_validation():
    assert segment_prefix("run1", "dbutil") == "cans_run1_dbutil"
    with pytest.raises(InputError, match="run_id"):
        segment_prefix("a/b", "dbutil")
    with pytest.raises(InputError, match="agent"):
        segment_prefix("run", "")
    with pytest.raises(StoreError, match="no shared store"):
        SharedStoreReader("nothing-here", "dbutil")


def test_publish_store_and_read_back_in_process():
    run = _run_id()
    rng = np.random.default_rng(0)
    s = Store(M)
    s.add(rng.uniform(0, 5, (300, 4)), None, ["prism"] * 300)
    s.remove([3, 4])
    with SharedStoreWriter(run, "dbutil", M) as w:
        r = SharedStoreReader(run, "dbutil")
        with pytest.raises(StoreError, match="nothing published"):
            r.read()
        assert w.publish(s) == 1
        view = r.store()
        assert view.ids().tolist() == s.ids().tolist() and view.next_id == s.next_id
        c = np.array([2.5] * 4)
        assert view.search(c - 1, c + 1).tolist() == s.search(c - 1, c + 1).tolist()
        assert r.store() is view  # same generation: cached
        s.add(rng.uniform(0, 5, (10000, 4)), None, "ellipsoid")  # grows past the slot
        assert w.publish(s) == 2 and len(r.store()) == len(s)
        assert len(list_segments(run)) == 3
        r.close()
    assert list_segments(run) == []


_WRITER = _EXPECTED + textwrap.dedent(
    """
    import sys
    from cans.kvdb.shm import SharedStoreWriter
    w = SharedStoreWriter(sys.argv[1], "dbutil", ["x", "y", "z", "L"])
    print("ready", flush=True)
    sys.stdin.readline()  # the readers are attached
    for g in range(1, int(sys.argv[2]) + 1):
        w.publish_arrays(expected(g))
    print("done", flush=True)
    sys.stdin.readline()  # keep the segments until the parent says so
    w.close()
    """
)

_READER = _EXPECTED + textwrap.dedent(
    """
    import sys
    import numpy as np
    from cans.kvdb.shm import SharedStoreReader
    r = SharedStoreReader(sys.argv[1], "dbutil")
    print("attached", flush=True)
    last, reads, gens = 0, 0, set()
    final = int(sys.argv[2])
    while last < final:
        if r.generation == 0:
            continue
        snap = r.read()
        exp = expected(snap.generation)
        for k, v in exp.items():
            if not np.array_equal(snap.arrays[k], v):
                print("TORN", snap.generation, k, flush=True)
                sys.exit(3)
        assert snap.generation >= last
        last = snap.generation
        gens.add(last)
        reads += 1
    r.close()
    print(reads, len(gens), r.retries, flush=True)
    """
)


def test_writer_and_readers_in_processes_under_churn_never_tear():
    run = _run_id()
    final = 400
    env = dict(os.environ)
    w = subprocess.Popen([sys.executable, "-c", _WRITER, run, str(final)], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, env=env)  # fmt: skip
    readers = []
    try:
        assert w.stdout.readline().strip() == "ready"
        for _ in range(2):
            p = subprocess.Popen([sys.executable, "-c", _READER, run, str(final)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
            assert p.stdout.readline().strip() == "attached"
            readers.append(p)
        w.stdin.write("go\n")
        w.stdin.flush()
        assert w.stdout.readline().strip() == "done"
        for p in readers:
            out, err = p.communicate(timeout=60)
            assert p.returncode == 0, (out, err)
            reads, distinct, _ = (int(x) for x in out.split())
            assert reads >= 1 and distinct >= 1
            assert "leaked" not in err  # readers unregistered their segments
        # the readers have exited: the segments are still there (not unlinked by them)
        r = SharedStoreReader(run, "dbutil")
        snap = r.read()
        assert snap.generation == final
        assert all(np.array_equal(snap.arrays[k], v) for k, v in expected(final).items())
        r.close()
        w.stdin.write("bye\n")
        w.stdin.flush()
        w.wait(timeout=30)
        assert w.returncode == 0
    finally:
        for p in [w, *readers]:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=30)
            for f in (p.stdin, p.stdout, p.stderr):
                if f is not None:
                    f.close()
        cleanup_run(run)
    assert list_segments(run) == []


def test_cleanup_run_removes_segments_of_a_killed_writer():
    run = _run_id()
    code = (
        "import sys, os, signal\nfrom cans.kvdb.shm import SharedStoreWriter\n"
        "w = SharedStoreWriter(sys.argv[1], 'dbutil', ['x'])\n"
        "w2 = SharedStoreWriter(sys.argv[1], 'planner', ['x'])\n"
        "import numpy as np\n"
        "a = {'ids': np.arange(3), 'kinds': np.zeros(3, np.int8), 'n_obs': np.ones(3, np.int64),"
        " 'last_seen': np.zeros(3), 'values': np.zeros((3, 1)), 'sigmas': np.zeros((3, 1))}\n"
        "w.publish_arrays(a)\nw2.publish_arrays(a)\nprint('ok', flush=True)\nsys.stdin.readline()\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code, run], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert p.stdout.readline().strip() == "ok"
        names = list_segments(run)
        assert len(names) == 4 and len(list_segments(run, "dbutil")) == 2
        r = SharedStoreReader(run, "dbutil")
        assert len(r.read()) == 3
        r.close()
        removed = cleanup_run(run)
        assert sorted(removed) == names and list_segments(run) == []
    finally:
        p.kill()
        p.communicate(timeout=30)


def test_a_reader_racing_the_writers_creation_gets_a_store_error():
    # the writer creates the control block (empty, then sized), fills it and writes the
    # magic last: a reader in between must see "no store yet", never crash
    prefix = segment_prefix("race" + os.urandom(3).hex(), "dbutil")
    run, agent = prefix.split("_")[1], "dbutil"
    path = f"/dev/shm/{prefix}_ctl"
    fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o600)  # created, not yet sized
    try:
        with pytest.raises(StoreError, match="being created"):
            SharedStoreReader(run, agent)
        os.ftruncate(fd, 4096)  # sized, still zeros: no magic yet
        with pytest.raises(StoreError, match="still creating it"):
            SharedStoreReader(run, agent)
    finally:
        os.close(fd)
        os.unlink(path)
    assert not os.path.exists(path)
