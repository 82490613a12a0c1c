"""The lockstep loop agent (``slam.loop_closure``): it only reads, so the published poses are
those of a run without it (``trajectory_online.tum``), and ``trajectory.tum`` holds a corrected
pose per frame; deterministic."""

from __future__ import annotations

import json

from cans.agents.runtime.lockstep import run_lockstep
from cans.config import load_config
from cans.imaging.sources.synthetic import SyntheticSource
from cans.slam.evaluation import read_tum_trajectory

N = 12


def _config(*extra: str):
    return load_config(
        overrides=[
            "imaging.predicates.min_pixels=14",
            "imaging.predicates.max_pixels=500",
            "imaging.extraction.min_patch_points=10",
            *extra,
        ],
        env={},
    )


def _src():
    return SyntheticSource(1, frames=N, width=160, height=120)


def test_the_loop_agent_keeps_the_online_poses_and_writes_corrected_ones(tmp_path):
    plain, looped, again = tmp_path / "plain", tmp_path / "loop", tmp_path / "again"
    run_lockstep(_src(), plain, _config(), progress=False, read_ahead=0)
    for out in (looped, again):
        run_lockstep(_src(), out, _config("slam.loop_closure=true"), progress=False,
                     read_ahead=0)  # fmt: skip
    online = (looped / "trajectory_online.tum").read_bytes()
    assert online == (plain / "trajectory.tum").read_bytes()
    assert len(read_tum_trajectory(looped / "trajectory.tum")) == N
    assert (looped / "trajectory.tum").read_bytes() == (again / "trajectory.tum").read_bytes()
    loop = json.loads((looped / "summary.json").read_text())["agents"]["loop"]["counters"]
    assert loop["keyframes"] >= 2
    assert not (plain / "trajectory_online.tum").exists()
