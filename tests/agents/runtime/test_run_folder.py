"""The run folder of ``cans run``: ``--force`` replaces a run, ``--resume`` continues its map
(ids continue, nothing committed is lost), and the same input gives byte-identical outputs, on
a real TUM recording too."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cans.agents.runtime.lockstep import run_lockstep
from cans.agents.runtime.run_folder import RunError
from cans.config import load_config
from cans.imaging.sources.synthetic import SyntheticSource
from cans.kvdb.store import Store

FRAMES = 4
COMPARED = ("trajectory.tum", "map.json", "features.jsonl")


def _config(*extra: str):
    # 160 x 120 frames: the pixel-count predicates scaled by the area ratio (1/16) of 640 x 480
    return load_config(
        overrides=[
            "imaging.predicates.min_pixels=14",
            "imaging.predicates.max_pixels=500",
            "imaging.extraction.min_patch_points=10",
            *extra,
        ],
        env={},
    )


#: Neither merging nor pruning removes features, so every committed feature must survive.
KEEP_ALL = ("slam.merge_reach=0", "slam.prune_after_s=0")


def _source() -> SyntheticSource:
    return SyntheticSource(1, frames=FRAMES, width=160, height=120)


def _run(out, *extra: str, **kw) -> dict:
    return run_lockstep(_source(), out, _config(*extra), progress=False, **kw)


def _store_rows(out, cfg) -> dict[int, int]:
    """``{id: n_obs}`` read back from ``map.sqlite`` (not from map.json)."""
    store = Store.open(out / "map.sqlite", cfg.kvdb.metrics, cfg.kvdb)
    try:
        rows = store.rows()
        return {int(i): int(n) for i, n in zip(rows.ids, rows.n_obs, strict=True)}
    finally:
        store.close()


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("first") / "run"
    _run(out, *KEEP_ALL, dump_features=True)
    return out, {name: (out / name).read_bytes() for name in COMPARED}


def test_an_existing_folder_needs_resume_or_force(first_run):
    out, files = first_run
    with pytest.raises(RunError, match="--resume to continue from its map or --force"):
        _run(out, *KEEP_ALL)
    with pytest.raises(RunError, match="exclude each other"):
        _run(out, *KEEP_ALL, resume=True, force=True)
    assert {name: (out / name).read_bytes() for name in COMPARED} == files  # untouched


def test_force_replaces_the_outputs(first_run, tmp_path):
    _, files = first_run
    out = tmp_path / "run"
    _run(out, *KEEP_ALL, frames=2)  # another run in the folder: a smaller map
    (out / "notes.txt").write_text("mine\n")
    _run(out, *KEEP_ALL, dump_features=True, force=True)
    # a fresh run: had the old map been extended, map.json would differ
    assert {name: (out / name).read_bytes() for name in COMPARED} == files
    assert (out / "notes.txt").read_text() == "mine\n"  # not a run output: left alone
    _run(out, *KEEP_ALL, force=True)
    assert not (out / "features.jsonl").exists()  # a stale dump does not survive a forced run


def test_resume_keeps_the_map_and_continues_its_ids(first_run, tmp_path):
    src, _ = first_run
    out = tmp_path / "run"
    out.mkdir()
    for name in ("map.sqlite", "trajectory.tum", "map.json"):
        (out / name).write_bytes((src / name).read_bytes())
    cfg = _config(*KEEP_ALL)
    before = _store_rows(out, cfg)
    assert before
    summary = _run(out, *KEEP_ALL, resume=True)
    after = _store_rows(out, cfg)
    # nothing committed is lost, and the same frames seen again confirm what they saw
    assert set(before) <= set(after)
    assert all(after[i] >= n for i, n in before.items())
    assert sum(after[i] for i in before) > sum(before.values())
    assert summary["agents"]["dbutil"]["counters"]["updated"] > 0
    new = sorted(set(after) - set(before))
    assert all(i > max(before) for i in new)
    # map.json is the store; the other outputs start anew
    doc = json.loads((out / "map.json").read_text())
    assert {f["id"]: f["n_obs"] for f in doc["features"]} == after
    assert len((out / "trajectory.tum").read_text().splitlines()) == FRAMES


def test_resume_with_the_default_upkeep_continues_ids(tmp_path):
    # merging and pruning may remove features; ids are still never reused
    out = tmp_path / "run"
    _run(out)
    cfg = _config()
    before = _store_rows(out, cfg)
    _run(out, resume=True)
    after = _store_rows(out, cfg)
    kept = set(before) & set(after)
    assert len(kept) >= len(before) // 2
    assert sum(after[i] for i in kept) > sum(before[i] for i in kept)  # seen again, not anew
    assert all(i > max(before) for i in set(after) - set(before))


def test_same_tum_input_gives_identical_outputs(shared_data, tmp_path):
    src = f"tum:{shared_data / 'tum_fr1_desk'}"
    cfg = load_config(env={})
    for name in ("a", "b"):
        run_lockstep(src, tmp_path / name, cfg, frames=5, dump_features=True, progress=False)
    for name in COMPARED:
        a, b = (tmp_path / "a" / name).read_bytes(), (tmp_path / "b" / name).read_bytes()
        assert a == b, name
    assert len((tmp_path / "a" / "trajectory.tum").read_text().splitlines()) == 5
    assert json.loads((tmp_path / "a" / "map.json").read_text())["features"]


def test_a_bad_source_leaves_the_folder_untouched(first_run, tmp_path):
    from cans.config import CansError

    src, files = first_run
    out = tmp_path / "run"
    out.mkdir()
    for name in COMPARED + ("map.sqlite",):
        (out / name).write_bytes((src / name).read_bytes())
    with pytest.raises(CansError, match="nothing-here"):
        run_lockstep(f"tum:{tmp_path / 'nothing-here'}", out, _config(), force=True, progress=False)
    assert {name: (out / name).read_bytes() for name in COMPARED} == files
    assert (out / "map.sqlite").read_bytes() == (src / "map.sqlite").read_bytes()


def test_a_restarted_slam_agent_resumes_from_the_last_whole_trajectory_line(tmp_path):
    # realtime: a slam agent killed while writing a line resumes from the last whole one
    from scipy.spatial.transform import Rotation

    from cans.agents.nodes.slam import SlamAgent
    from cans.agents.runtime.agent import RunContext
    from cans.agents.runtime.bus import InProcessBus

    q = Rotation.from_euler("z", 30, degrees=True).as_quat()
    good = f"1.5 0.1 0.2 0.3 {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
    path = tmp_path / "trajectory.tum"
    path.write_text("1.0 0 0 0 0 0 0 1\n" + good + "1.6 0.1 0.2 nan 0 0 0 1\n1.7 0.1 0.2 0.3 0 0")
    cfg = load_config(env={})
    bus = InProcessBus(cfg.bus)
    agent = SlamAgent(bus, RunContext(config=cfg, out_dir=tmp_path))
    agent.setup()
    try:
        stamp, T = agent._resume
        assert stamp == 1.5
        np.testing.assert_allclose(T[:3, 3], [0.1, 0.2, 0.3])
        np.testing.assert_allclose(T[:3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-8)
    finally:
        agent.finish()
        bus.close()
    # the cut line is gone, so what is appended next starts on a line of its own
    assert path.read_text() == "1.0 0 0 0 0 0 0 1\n" + good + "1.6 0.1 0.2 nan 0 0 0 1\n"
