"""What a realtime run leaves in ``/dev/shm``, and how the supervisor removes it.

Two kinds of shared-memory segments appear during a run:

- the store's, ``cans_<run>_<agent>_*`` (:mod:`cans.kvdb.shm`), named per run and agent and
  removed by name (:func:`cans.kvdb.shm.cleanup_run`);
- Zenoh's own, ``<number>.zenoh``: its shared-memory transport (``transport/shared_memory``,
  on by default in eclipse-zenoh 1.x) makes each process that sends a payload over 3 KB a
  16 MiB pool, a 1.25 MiB header segment and a 12 KiB one for the link's authentication, and
  the receivers map them. The names carry no run or robot. Every process that maps one holds a
  shared ``flock`` on it for as long as it lives (closing the session does not release it),
  and zenoh-python 1.10 leaves at least the header segment behind even after a clean exit;
  after a SIGKILL it leaves all of them.

So the supervisor keeps a **lease** for its run, ``/dev/shm/cans-lease_<run>``: a
small JSON file (robot, run id, pid, run folder, the Zenoh segments the run's processes map)
on which it holds an exclusive ``flock`` while it runs. The kernel drops the lock when the
supervisor dies, however it dies, so a lease that can be locked belongs to a dead run. At the
start of a run (:func:`clean_dead_runs`) and at its end, the supervisor removes, for every dead
lease of the same robot, the run's store segments, the Zenoh segments it recorded that no live
process holds any more, and the lease itself; at the end of its own run it also removes its
own recorded segments (:meth:`Lease.remove_segments`).

"No live process holds it" is Zenoh's own test for an orphaned segment (upstream's
``cleanup_orphaned_shm_segments``): an exclusive, non-blocking ``flock`` succeeds only when no
process holds the shared one. A segment some other program still uses is never removed, and
one that cannot be opened (another user's) is counted as refused, never an error.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "Lease",
    "SweepReport",
    "clean_dead_runs",
    "holders",
    "lease_name",
    "remove_held_only_by",
    "remove_unheld",
    "zenoh_segments_of",
]

_log = logging.getLogger(__name__)

#: Where POSIX shared memory lives on Linux.
SHM_DIR = Path("/dev/shm")
_ZENOH = re.compile(r"^[0-9]+\.zenoh$")
_LEASE = re.compile(r"^cans-lease_([A-Za-z0-9][A-Za-z0-9.-]{0,63})$")


def lease_name(run_id: str) -> str:
    """The lease file's name of run ``run_id`` (in :data:`SHM_DIR`); outside the store's
    ``cans_<run>_`` names, so that removing the run's store segments leaves it."""
    from cans.kvdb.shm import segment_prefix

    segment_prefix(run_id, "x")  # the same rule for run ids; raises InputError
    return f"cans-lease_{run_id}"


def zenoh_segments_of(pids: Any) -> set[str]:
    """Names of the Zenoh segments (``<number>.zenoh``) mapped by the processes ``pids``.

    A process that is gone or cannot be read is skipped.
    """
    out: set[str] = set()
    for pid in pids:
        if pid is None:
            continue
        try:
            with open(f"/proc/{int(pid)}/maps", encoding="utf-8", errors="replace") as f:
                for line in f:
                    if ".zenoh" not in line:
                        continue
                    path = line.split(None, 5)[-1].strip()
                    name = path.removesuffix(" (deleted)").rsplit("/", 1)[-1]
                    if path.startswith(str(SHM_DIR)) and _ZENOH.match(name):
                        out.add(name)
        except OSError:
            continue
    return out


@dataclass
class SweepReport:
    """What a removal did: names removed, still held by a live process, refused (errors)."""

    removed: list[str] = field(default_factory=list)
    in_use: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)

    def extend(self, other: SweepReport) -> None:
        self.removed += other.removed
        self.in_use += other.in_use
        self.refused += other.refused


def _remove_if_unheld(path: Path) -> str:
    """``"removed"``, ``"in_use"``, ``"gone"`` or ``"refused"`` (see the module notes)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except FileNotFoundError:
        return "gone"
    except OSError:  # another user's segment, a symlink, ...: not ours to judge
        return "refused"
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            return "in_use" if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN) else "refused"
        held, named = os.fstat(fd), None
        with contextlib.suppress(FileNotFoundError):
            named = os.stat(path, follow_symlinks=False)
        if named is None:
            return "gone"
        if (held.st_dev, held.st_ino) != (named.st_dev, named.st_ino):
            return "in_use"  # replaced under the same name meanwhile: a new, live one
        try:
            os.unlink(path)
        except FileNotFoundError:
            return "gone"
        except OSError:
            return "refused"
        return "removed"
    finally:
        os.close(fd)


def holders(names: Any, *, shm_dir: Path = SHM_DIR) -> dict[str, set[int]]:
    """The processes holding a ``flock`` on each of the segments ``names`` (``/proc/locks``);
    a name that does not exist is left out, one nobody holds maps to an empty set."""
    inodes: dict[tuple[int, int, int], str] = {}
    out: dict[str, set[int]] = {}
    for name in set(names):
        try:
            st = os.stat(Path(shm_dir) / name, follow_symlinks=False)
        except OSError:
            continue
        inodes[(os.major(st.st_dev), os.minor(st.st_dev), st.st_ino)] = name
        out[name] = set()
    try:
        with open("/proc/locks", encoding="ascii", errors="replace") as f:
            lines = f.readlines()
    except OSError:
        return out
    for line in lines:
        parts = line.split()
        # "1: FLOCK  ADVISORY  READ  1234 00:1a:5678 0 EOF" (blocked waiters add "->")
        if "->" in parts or len(parts) < 6 or parts[1] != "FLOCK":
            continue
        try:
            pid = int(parts[4])
            major, minor, ino = parts[5].split(":")
            key = (int(major, 16), int(minor, 16), int(ino))
        except ValueError:
            continue
        if key in inodes:
            out[inodes[key]].add(pid)
    return out


def remove_unheld(names: Any, *, shm_dir: Path = SHM_DIR) -> SweepReport:
    """Remove the Zenoh segments ``names`` that no live process holds (module notes)."""
    report = SweepReport()
    for name in sorted(set(names)):
        if not _ZENOH.match(name):
            continue
        outcome = _remove_if_unheld(shm_dir / name)
        if outcome == "removed":
            report.removed.append(name)
        elif outcome == "in_use":
            report.in_use.append(name)
        elif outcome == "refused":
            report.refused.append(name)
    return report


def remove_held_only_by(names: Any, pids: Any, *, shm_dir: Path = SHM_DIR) -> SweepReport:
    """Remove the Zenoh segments ``names`` that no process holds but those of ``pids``.

    For a process that is done with Zenoh for good (the fault harness at its end): its own
    mappings stay valid after the unlink, and nobody else needs the names.
    """
    mine = {int(p) for p in pids}
    report = SweepReport()
    for name, who in sorted(holders(names, shm_dir=shm_dir).items()):
        if who - mine:
            report.in_use.append(name)
            continue
        try:
            os.unlink(Path(shm_dir) / name)
            report.removed.append(name)
        except FileNotFoundError:
            pass
        except OSError:
            report.refused.append(name)
    return report


class Lease:
    """The lease of a running supervisor (module notes).

    Parameters
    ----------
    run_id, robot : str
        The run and its robot name.
    out_dir : path
        The run folder (recorded for the message of a later clean-up).
    shm_dir : path
        Where the lease lives (default ``/dev/shm``).

    Notes
    -----
    Creating it never raises: when the file cannot be written (a full ``/dev/shm``, no
    permission) the run goes on without one, with one warning, and :attr:`ok` is False.
    """

    def __init__(self, run_id: str, robot: str, out_dir: Any, *, shm_dir: Path = SHM_DIR) -> None:
        self.run_id = run_id
        self.robot = robot
        self.path = Path(shm_dir) / lease_name(run_id)
        self.zenoh: set[str] = set()
        self._info = {
            "robot": robot,
            "run_id": run_id,
            "pid": os.getpid(),
            "out_dir": str(out_dir),
            "started": time.time(),
        }
        self._fd: int | None = None
        self._written: tuple[str, ...] = ()
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o600)
        except OSError as exc:
            _log.warning(
                "no lease for run %s (%s): a kill of this run is not cleaned up", run_id, exc
            )
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            _log.warning("lease %s is held by another process (%s)", self.path, exc)
            return
        self._fd = fd
        self._write()

    @property
    def ok(self) -> bool:
        """True while the lease is held."""
        return self._fd is not None

    def _write(self) -> None:
        if self._fd is None:
            return
        data = json.dumps({**self._info, "zenoh": sorted(self.zenoh)}).encode()
        try:
            os.lseek(self._fd, 0, os.SEEK_SET)
            os.ftruncate(self._fd, 0)
            os.write(self._fd, data)
        except OSError as exc:  # /dev/shm full: the lease keeps what it had
            _log.warning("lease %s not updated: %s", self.path, exc)
        self._written = tuple(sorted(self.zenoh))

    def record(self, names: Any) -> None:
        """Add Zenoh segment names the run's processes map (rewritten only when new)."""
        self.zenoh.update(n for n in names if _ZENOH.match(n))
        if tuple(sorted(self.zenoh)) != self._written:
            self._write()

    def remove_segments(self) -> SweepReport:
        """Remove the run's store segments and its recorded Zenoh segments that no live
        process holds (call once every process of the run has exited)."""
        from cans.kvdb import shm

        report = remove_unheld(self.zenoh, shm_dir=self.path.parent)
        with contextlib.suppress(Exception):
            report.removed += shm.cleanup_run(self.run_id)
        return report

    def release(self, *, keep: bool = False) -> None:
        """Drop the lock and remove the lease file; with ``keep`` the file stays, so that the
        next start of this robot removes the segments that were still in use now."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if not keep:
            with contextlib.suppress(OSError):
                os.unlink(self.path)
        os.close(fd)


def clean_dead_runs(robot: str, *, shm_dir: Path = SHM_DIR) -> list[dict[str, Any]]:
    """Remove what killed runs of ``robot`` left in ``shm_dir`` (module notes).

    Returns
    -------
    list of dict
        One entry per dead run cleaned: ``run_id``, ``pid`` (its supervisor), ``out_dir``,
        ``removed`` (names), ``in_use`` (recorded Zenoh segments a live process still holds,
        left in place) and ``refused``.
    """
    from cans.kvdb import shm

    out: list[dict[str, Any]] = []
    try:
        names = sorted(os.listdir(shm_dir))
    except OSError:
        return out
    for name in names:
        m = _LEASE.match(name)
        if m is None:
            continue
        path = Path(shm_dir) / name
        try:
            fd = os.open(path, os.O_RDWR | os.O_NOFOLLOW)
        except OSError:
            continue  # gone meanwhile, or another user's
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue  # its supervisor is alive
            try:
                info = json.loads(os.read(fd, 1 << 20) or b"{}")
            except ValueError:
                info = {}
            if info.get("robot", robot) != robot:
                continue  # another robot's dead run: its own next start cleans it
            run_id = m.group(1)
            report = remove_unheld(info.get("zenoh", []), shm_dir=Path(shm_dir))
            with contextlib.suppress(Exception):
                if Path(shm_dir) == SHM_DIR:  # where the store's segments are
                    report.removed += shm.cleanup_run(run_id)
            if not report.in_use:
                with contextlib.suppress(OSError):
                    os.unlink(path)
                    report.removed.append(name)
            out.append(
                {
                    "run_id": run_id,
                    "pid": info.get("pid"),
                    "out_dir": info.get("out_dir"),
                    "removed": report.removed,
                    "in_use": report.in_use,
                    "refused": report.refused,
                }
            )
        finally:
            os.close(fd)
    return out
