"""Relocalisation of a run that starts on a stored map (issue 14, item 3, ``--resume``): the first
frames are placed in the stored map's frame by place recognition, or, on a map of another
scene, the run says so and goes on from its initial pose, never at a guessed one."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from cans.agents.runtime.lockstep import run_lockstep
from cans.config import load_config
from cans.imaging.frames import Source
from cans.imaging.sources.synthetic import SyntheticSource
from cans.slam.evaluation import read_tum_trajectory, umeyama_alignment

W, H = 320, 240


class _Stretch(Source):
    """Frames ``start .. start + n`` of ``SyntheticSource(seed)`` at 320 × 240."""

    def __init__(self, seed: int, start: int, n: int) -> None:
        self.base = SyntheticSource(seed, frames=300, width=W, height=H)
        self.intrinsics = self.base.intrinsics
        self.range = range(start, start + n)

    def __len__(self) -> int:
        return len(self.range)

    def __iter__(self):
        for k in self.range:
            yield self.base.frame(k)


def _config(*extra: str):
    # 320 x 240: the pixel-count predicates scaled by the area ratio (1/4) of 640 x 480
    return load_config(
        overrides=[
            "imaging.predicates.min_pixels=57",
            "imaging.predicates.max_pixels=2000",
            *extra,
        ],
        env={},
    )


@pytest.fixture(scope="module")
def saved_map(tmp_path_factory):
    out = tmp_path_factory.mktemp("saved") / "run"
    run_lockstep(_Stretch(0, 0, 60), out, _config(), progress=False, read_ahead=0)
    return out


def _truth_in_map(saved, seed, frames):
    """Ground-truth poses of ``frames`` moved into the saved run's world (Umeyama over it)."""
    traj = read_tum_trajectory(saved / "trajectory.tum")
    src = SyntheticSource(seed, frames=300, width=W, height=H)
    poses, _ = src.trajectory()
    R, t, _ = umeyama_alignment(poses[: len(traj), :3, 3], traj.positions_m)
    return poses[frames, :3, 3] @ R.T + t


def test_a_resumed_run_is_placed_in_the_stored_map(saved_map, tmp_path):
    out = tmp_path / "resume"
    shutil.copytree(saved_map, out)
    run_lockstep(_Stretch(0, 40, 15), out, _config(), resume=True, progress=False, read_ahead=0)
    s = json.loads((out / "summary.json").read_text())["slam"]
    assert s["relocalised"] == 1 and s["relocalisation_failed"] == 0
    assert s["relocalised_after_tries"] <= 5
    traj = read_tum_trajectory(out / "trajectory.tum")
    assert len(traj) == 15
    truth = _truth_in_map(saved_map, 0, np.arange(40, 55))
    err = np.linalg.norm(traj.positions_m - truth, axis=1)
    # without relocalisation the run would start at the origin of a new frame (metres off)
    # measured: placed on the first try, 3.6 cm at the first frame, 5.6 cm at the last
    assert np.max(err) < 0.15, err


def test_a_map_of_another_scene_is_not_a_place(saved_map, tmp_path):
    out = tmp_path / "other"
    shutil.copytree(saved_map, out)
    n_before = len(json.loads((out / "map.json").read_text())["features"])
    cfg = _config("slam.relocalise_within_frames=5")
    run_lockstep(_Stretch(3, 0, 12), out, cfg, resume=True, progress=False, read_ahead=0)
    summary = json.loads((out / "summary.json").read_text())
    s = summary["slam"]
    assert s["relocalised"] == 0 and s["relocalisation_failed"] == 1
    traj = read_tum_trajectory(out / "trajectory.tum")
    assert len(traj) == 12 and np.all(np.isfinite(traj.positions_m))
    # the frames before it gave up wrote nothing to the map; the run then maps anew
    assert summary["agents"]["slam"]["counters"]["frames_before_relocalisation"] >= 5
    assert summary["features"]["map_total"] >= n_before
