"""The database utility agent (thesis Fig. IV.4), the only writer of the store.

Every cycle it collapses the buffer (:func:`cans.kvdb.ops.dbutil_cycle`: merge the entries per
feature, update the matched features, add the new ones, re-sort or rebuild the indices that
need it, commit to ``map.sqlite``), then keeps the space the camera went through free (every
``slam/state`` position since the last cycle: :func:`cans.slam.mapping.carve_visited` cuts back
or removes a feature reaching into a ball of ``slam.carve_radius_m`` about it; logged to
``carves.jsonl``), merges duplicate ellipsoids
(:func:`cans.slam.mapping.merge_duplicates`) and prunes *tentative* features — seen once and not again for ``slam.prune_after_s`` seconds — so that
one-off segmentation artefacts do not clutter the map; the indices take the merges and the
pruning in one step. At the end of a run it flushes the buffer, commits and writes ``map.json``.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.run_folder import append_jsonl, write_map_json
from cans.kvdb.ops import Buffer, dbutil_cycle
from cans.slam.mapping import carve_visited, merge_areas, merge_duplicates

__all__ = ["DbUtilAgent"]


class DbUtilAgent(Agent):
    """Applies the buffer to the store at its own rate (module docstring)."""

    name = "dbutil"
    inputs = (Topic.BUFFER, Topic.STATE)
    outputs = ()

    def __init__(self, bus: Bus, context: RunContext) -> None:
        super().__init__(bus, context)
        self.store = context.store
        self.buffer: Buffer | None = None
        self._lock = threading.Lock()
        self.cycles = 0
        self.last_cycle: dict | None = None

    def setup(self) -> None:
        if self.store is None:
            from cans.kvdb.store import Store

            out = self.context.out_dir
            self.store = Store.open(
                Path(out) / "map.sqlite", self.config.kvdb.metrics, self.config.kvdb
            )
            self.context.store = self.store
        self.buffer = Buffer(self.store.metrics)
        self.bus.subscribe(Topic.BUFFER, self._on_buffer)
        # every camera position since the last cycle: the space the camera went through is
        # kept out of the map (carve_visited)
        self.states = self.queue(Topic.STATE, maxlen=100000)

    def _on_buffer(self, key: str, msg) -> None:
        metrics = list(self.store.metrics)
        ok = [e for e in msg.entries if list(e.metric_names) == metrics]
        if len(ok) < len(msg.entries):
            self.counters["buffer_wrong_metrics"] += len(msg.entries) - len(ok)
        if not ok:
            return
        # one buffer chunk per message (the entries stay in message order); an entry the store
        # cannot take (a NaN value or uncertainty) is counted and left out
        values = np.array([e.values for e in ok])
        sigmas = np.array([e.sigmas for e in ok])
        good = np.isfinite(values).all(axis=1) & np.isfinite(sigmas).all(axis=1)
        if not good.all():
            self.counters["buffer_bad_values"] += int((~good).sum())
            ok = [e for e, g in zip(ok, good, strict=True) if g]
            values, sigmas = values[good], sigmas[good]
            if not ok:
                return
        with self._lock:
            self.buffer.add(
                values,
                sigmas,
                [e.kind for e in ok],
                np.array([e.feature_id for e in ok], dtype=np.int64),
                stamp_s=msg.stamp_s,
            )
        self.counters["buffer_entries"] += len(ok)

    def warm_up(self) -> None:
        """Step a twin on a private bus with an in-memory store (no ``map.sqlite``): a cycle
        that adds features, one that updates them and merges, and one that prunes, so the
        kvdb kernels are loaded before the first real buffer."""
        from cans.agents.runtime.convert import buffer_message
        from cans.kvdb.store import Store

        kv = self.config.kvdb
        metrics = list(kv.metrics)
        m = len(metrics)
        values = np.zeros((3, m))
        values[:, metrics.index("x")] = [0.0, 0.02, 2.0]
        values[:, metrics.index("z")] = 1.5
        for n, v in (("a", 0.1), ("b", 0.08), ("c", 0.05), ("qw", 1.0)):
            values[:, metrics.index(n)] = v
        sigmas = np.full((3, m), 0.01)
        kinds = ["ellipsoid", "ellipsoid", "prism"]
        with self._shadow(Store(kv.metrics, kv)) as twin:
            for k, ids in enumerate(([-1, -1, -1], [0, 1, -1])):
                fids = np.array(ids, dtype=np.int64)
                twin.bus.publish(
                    Topic.BUFFER, buffer_message(float(k), metrics, fids, kinds, values, sigmas)
                )
                twin.step(float(k))
            twin.bus.publish(
                Topic.BUFFER,
                buffer_message(100.0, metrics, np.array([-1]), kinds[:1], values[:1], sigmas[:1]),
            )
            twin.step(100.0)

    def step(self, now_s: float) -> bool:
        positions = [m.position_m for m in self.states.drain()]
        with self._lock:
            if len(self.buffer) == 0 and not positions:
                return False
            res = dbutil_cycle(self.store, self.buffer) if len(self.buffer) else None
        self.cycles += 1
        if res is not None:
            self.counters["added"] += res["added"]
            self.counters["updated"] += res["updated"]
        # carving, merges and pruning change the indices in one step (Store.deferred) and go
        # to the file in one commit; merges take confirmed features only (seen at least
        # twice), pruning removes features seen once; carving first, so that nothing merged
        # or kept reaches into the space the camera went through
        pairs: list[tuple[int, int]] = []
        carved: list[tuple[int, str]] = []
        with self.store.deferred():
            radius = self.config.slam.carve_radius_m
            n_cut = n_gone = 0
            if positions and radius > 0:
                n_cut, n_gone = carve_visited(
                    self.store, np.array(positions), radius_m=radius, log=carved
                )
            reach = self.config.slam.merge_reach
            merged = 0
            if reach > 0:
                merged = merge_duplicates(
                    self.store, reach=reach, colour_tol=self.config.slam.merge_colour_tol, log=pairs
                )
            merged += merge_areas(self.store, log=pairs)
            pruned = self._prune(now_s)
            if merged or pruned or n_cut or n_gone:
                self.store.commit()
        if n_cut or n_gone:
            self.counters["carved"] += n_cut
            self.counters["carved_away"] += n_gone
            self._log_jsonl(
                "carves.jsonl",
                [{"stamp_s": round(now_s, 6), "id": i, "action": a} for i, a in carved],
            )
        if merged:
            self.counters["merged"] += merged
            self._log_merges(now_s, pairs)  # after their commit
        if res is not None:
            self.last_cycle = res
        return True

    def _log_jsonl(self, name: str, records: list[dict]) -> None:
        """Append ``records`` to ``name`` in the run folder, one JSON line each (after their
        commit)."""
        if self.context.out_dir is None or not records:
            return
        append_jsonl(self.context.out_dir, name, records)

    def _log_merges(self, now_s: float, pairs: list[tuple[int, int]]) -> None:
        """Append the merges of this cycle to ``merges.jsonl`` in the run folder (one line each:
        ``{"stamp_s", "removed", "into"}``), after their commit: a feature removed by a merge
        lives on in the one it was merged into."""
        if self.context.out_dir is None or not pairs:
            return
        append_jsonl(
            self.context.out_dir,
            "merges.jsonl",
            ({"stamp_s": round(now_s, 6), "removed": r, "into": i} for r, i in pairs),
        )

    def _prune(self, now_s: float) -> int:
        """Remove the tentative features gone stale (uncommitted); returns how many."""
        horizon = self.config.slam.prune_after_s
        if horizon <= 0 or len(self.store) == 0:
            return 0
        rows = self.store.rows()
        stale = rows.ids[(rows.n_obs <= 1) & (rows.last_seen < now_s - horizon)]
        if len(stale):
            self.store.remove(stale, reason="prune", stamp_s=now_s)  # journaled in map.sqlite
            self.counters["pruned"] += len(stale)
        return len(stale)

    def finish(self) -> None:
        with self._lock:
            if self.buffer is not None and len(self.buffer):
                dbutil_cycle(self.store, self.buffer)
        states = getattr(self, "states", None)
        positions = [m.position_m for m in states.drain()] if states is not None else []
        radius = self.config.slam.carve_radius_m
        if positions and radius > 0 and self.store is not None:
            carved: list[tuple[int, str]] = []
            cut, gone = carve_visited(self.store, np.array(positions), radius_m=radius, log=carved)
            self.counters["carved"] += cut
            self.counters["carved_away"] += gone
            self.store.commit()
            self._log_jsonl(
                "carves.jsonl",
                [{"stamp_s": None, "id": i, "action": a} for i, a in carved],
            )
        if self.store is not None:
            self.store.commit()
            if self.context.out_dir is not None:
                write_map_json(self.store, self.context.out_dir)
