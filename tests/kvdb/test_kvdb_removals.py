"""The removal journal of a store file (issue 15, item 6): every removed id is recorded with
its reason, times and survivor, in the transaction that deletes it, so that ids ever committed
= ids present ∪ ids journaled, also across a SIGKILL of the writer."""

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from cans.config.errors import InputError
from cans.kvdb import REMOVAL_REASONS, Store, read_removals, unaccounted_ids
from cans.kvdb.errors import StoreError

METRICS = ["x", "y", "z"]


def test_removals_are_journaled_at_commit_with_reason_survivor_and_times(tmp_path):
    path = tmp_path / "map.sqlite"
    rng = np.random.default_rng(61)
    with Store.open(path, METRICS) as s:
        ids = s.add(rng.uniform(0, 1, (10, 3)), None, "ellipsoid")
        s.commit()
        t0 = time.time()
        s.remove(ids[:2], reason="prune", stamp_s=12.5)
        s.remove(ids[2:4], reason="merge", survivors=[ids[5], ids[6]], stamp_s=[13.0, 13.5])
        with s.deferred():
            s.remove(ids[4:5], reason="loop_merge", survivors=ids[6])
            s.remove(ids[7:8])
        assert len(read_removals(path)) == 0  # nothing committed yet
        s.commit()
    r = read_removals(tmp_path)  # a run folder holding map.sqlite works too
    assert r.ids.tolist() == ids[[0, 1, 2, 3, 4, 7]].tolist()
    assert r.reasons == ("prune", "prune", "merge", "merge", "loop_merge", "removed")
    assert r.survivors.tolist() == [-1, -1, ids[5], ids[6], ids[6], -1]
    assert r.stamp_s[:4].tolist() == [12.5, 12.5, 13.0, 13.5] and np.isnan(r.stamp_s[4:]).all()
    assert np.all((r.unix_s >= t0 - 1) & (r.unix_s <= time.time() + 1))
    assert unaccounted_ids(path, ids).size == 0
    # an id that was never journaled nor kept is reported
    assert unaccounted_ids(path, [*ids.tolist(), 99]).tolist() == [99]
    # the journal survives a reopen, and removals after it add to it
    with Store.open(path) as s:
        s.remove(ids[8:9], reason="prune")
    assert read_removals(path).ids.tolist() == ids[[0, 1, 2, 3, 4, 7, 8]].tolist()


def test_bad_removal_arguments_raise_and_change_nothing(tmp_path):
    with Store.open(tmp_path / "m.sqlite", METRICS) as s:
        ids = s.add(np.zeros((3, 3)), None, "prism")
        with pytest.raises(InputError, match="reason"):
            s.remove(ids[:1], reason="typo")
        with pytest.raises(InputError, match="survivors"):
            s.remove(ids[:1], reason="prune", survivors=[ids[2]])
        with pytest.raises(InputError, match="survivors"):
            s.remove(ids[:2], reason="merge", survivors=[ids[2]])
        with pytest.raises(InputError, match="itself"):
            s.remove(ids[:1], reason="merge", survivors=[ids[0]])
        with pytest.raises(InputError, match="stamp_s"):
            s.remove(ids[:1], stamp_s=np.nan)
        assert len(s) == 3 and s._journal == []
    assert set(REMOVAL_REASONS) == {"prune", "merge", "loop_merge", "removed"}


def test_a_file_from_before_the_journal_reads_empty_and_gets_the_table(tmp_path):
    path = tmp_path / "old.sqlite"
    with Store.open(path, METRICS) as s:
        s.add(np.zeros((2, 3)), None, "prism")
    con = sqlite3.connect(path)
    con.execute("DROP TABLE removals")
    con.commit()
    con.close()
    assert len(read_removals(path)) == 0
    with Store.open(path) as s:
        s.remove([0], reason="prune")
    assert read_removals(path).ids.tolist() == [0]
    with pytest.raises(StoreError, match="no such"):
        read_removals(tmp_path / "absent.sqlite")


def test_merge_duplicates_journals_each_merged_id_with_its_survivor(tmp_path):
    from cans.slam.mapping import merge_duplicates

    metrics = ["x", "y", "z", "a", "b", "c", "u", "v"]
    with Store.open(tmp_path / "map.sqlite", metrics) as s:
        v = np.array(
            [
                [0, 0, 0, 0.5, 0.5, 0.5, 100, 100],
                [0.1, 0, 0, 0.5, 0.5, 0.5, 101, 100],  # a duplicate of the first
                [5, 5, 0, 0.5, 0.5, 0.5, 100, 100],
            ],
            dtype=float,
        )
        ids = s.add(v, None, "ellipsoid", n_obs=[5, 2, 3])
        s.commit()
        pairs = []
        assert merge_duplicates(s, reach=1.0, log=pairs) == 1
        s.commit()
    r = read_removals(tmp_path)
    assert r.ids.tolist() == [ids[1]] and r.reasons == ("merge",)
    assert r.survivors.tolist() == [ids[0]] and pairs == [(ids[1], ids[0])]


_WRITER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from cans.kvdb import Store
    rng = np.random.default_rng(int(sys.argv[2]))
    with Store.open(sys.argv[1], ["x", "y", "z"]) as s:
        for cycle in range(100000):
            s.add(rng.uniform(0, 10, (50, 3)), None, "ellipsoid")
            live = s.ids()
            if live.shape[0] > 200:
                gone = rng.choice(live, 30, replace=False)
                s.remove(gone[:20], reason="prune", stamp_s=float(cycle))
                keep = int(np.setdiff1d(live, gone)[0])
                s.remove(gone[20:], reason="merge", survivors=np.full(10, keep))
            s.commit()
            # every id of this commit (added now or earlier) is committed from here on
            print(int(s.next_id), flush=True)
    """
)


@pytest.mark.parametrize("seed", [1, 2])
def test_identity_holds_after_a_sigkill_of_the_writer(tmp_path, seed):
    path = tmp_path / "map.sqlite"
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path), str(seed)],
        stdout=subprocess.PIPE,
        text=True,
    )
    committed = 0
    deadline = time.monotonic() + 60
    rng = np.random.default_rng(seed)
    stop_after = int(rng.integers(20, 60))
    n_lines = 0
    try:
        for line in proc.stdout:
            committed = int(line)
            n_lines += 1
            if n_lines >= stop_after or time.monotonic() > deadline:
                time.sleep(float(rng.uniform(0, 0.02)))  # kill somewhere inside a cycle
                os.kill(proc.pid, signal.SIGKILL)
                break
    finally:
        proc.kill()
        proc.wait(timeout=30)
        proc.stdout.close()
    assert committed > 0
    # every id the writer reported committed is in the file or in its journal
    assert unaccounted_ids(path, np.arange(committed)).size == 0
    r = read_removals(path)
    assert len(r) > 0 and set(r.reasons) <= {"prune", "merge"}
    with Store.open(path) as s:  # and the file still opens, with disjoint present and gone
        assert not np.isin(s.ids(), r.ids).any()
