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


def test_a_closure_is_published_as_a_correction_and_recorded_in_loops_jsonl(tmp_path):
    """The agent's glue on a simulated orbit of 1.2 laps (the closer itself is tested in
    tests/slam/test_loop.py): online poses 2 % short and turning 0.3° a step too far, the
    camera-frame ellipsoids of a fixed scene, tiny images; the image check is left out."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from cans.agents.nodes.loop import LoopAgent
    from cans.agents.runtime.agent import RunContext
    from cans.agents.runtime.bus import InProcessBus, Topic
    from cans.agents.runtime.messages import FeaturesMsg, RGBDFrameMsg, SlamStateMsg
    from cans.imaging.features import Feature
    from cans.imaging.frames import Intrinsics, RGBDFrame
    from cans.slam.loop import LoopCloser, LoopParams

    n_lap = 60

    def pose(k):
        a = 2 * np.pi * k / n_lap
        p = np.array([1.6 * np.cos(a), 1.6 * np.sin(a), 1.2])
        z = -p / np.linalg.norm(p)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
        T[:3, 3] = p
        return T

    rng = np.random.default_rng(4)
    c = np.column_stack([rng.uniform(-0.8, 0.8, 24), rng.uniform(-0.8, 0.8, 24),
                         rng.uniform(0.0, 0.9, 24)])  # fmt: skip
    ax = rng.uniform(0.04, 0.15, size=(24, 3))
    luv = np.column_stack([rng.uniform(20, 90, 24), rng.uniform(-80, 80, (24, 2))])
    cfg = _config()
    bus = InProcessBus(cfg.bus)
    agent = LoopAgent(bus, RunContext(config=cfg, out_dir=tmp_path))
    agent.closer = LoopCloser(LoopParams(keyframe_m=0.05))
    agent.setup()
    corrections = []
    bus.subscribe(Topic.CORRECTION, lambda key, msg: corrections.append(msg))
    intr = Intrinsics(80.0, 80.0, 40.0, 30.0, 80, 60)
    T_on = pose(0)
    for k in range(n_lap + 12):  # a lap and a fifth: the start is revisited
        if k:
            rel = np.linalg.inv(pose(k - 1)) @ pose(k)
            rel[:3, 3] *= 0.98
            rel[:3, :3] = Rotation.from_rotvec([0, np.radians(0.3), 0]).as_matrix() @ rel[:3, :3]
            T_on = T_on @ rel
        t = k / 30.0
        T = pose(k)
        Xc = (c - T[:3, 3]) @ T[:3, :3]
        vis = (
            (Xc[:, 2] > 0.3)
            & (np.abs(Xc[:, 0]) < 0.6 * Xc[:, 2])
            & (np.abs(Xc[:, 1]) < 0.5 * Xc[:, 2])
        )
        feats = [
            Feature(kind="ellipsoid", centroid_m=Xc[i] + rng.normal(scale=0.005, size=3),
                    axes_m=ax[i], quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
                    means=dict(zip("Luv", luv[i], strict=True)))
            for i in np.flatnonzero(vis)
        ]  # fmt: skip
        frame = RGBDFrame(index=k, stamp_s=t, rgb=np.zeros((60, 80, 3), np.uint8),
                          depth_m=np.ones((60, 80), np.float32), intrinsics=intr)  # fmt: skip
        bus.publish(Topic.RGBD, RGBDFrameMsg.from_frame(frame))
        bus.publish(
            Topic.STATE,
            SlamStateMsg(stamp_s=t, position_m=T_on[:3, 3], velocity_mps=np.zeros(3),
                         quat_xyzw=Rotation.from_matrix(T_on[:3, :3]).as_quat(),
                         angular_rate_rps=np.zeros(3), covariance=np.eye(12) * 1e-4),
        )  # fmt: skip
        bus.publish(Topic.FEATURES, FeaturesMsg.from_features(t, k, feats))
        agent.step(t)
    closures = agent.closer.closures
    assert closures, "the second lap revisits the first: loops close"
    recs = [json.loads(x) for x in (tmp_path / "loops.jsonl").read_text().splitlines()]
    assert [(r["key"], r["anchor"]) for r in recs] == [(cl.key, cl.anchor) for cl in closures]
    assert all(r["stamp_s"] == round(r["key"] / 30.0, 6) for r in recs)
    # one correction per keyframe from the first closure on, each the closer's at that time
    first = closures[0].key
    assert corrections and corrections[0].keyframe == first
    assert all(m.closures >= 1 for m in corrections)
    C = agent.closer.correction()
    np.testing.assert_allclose(corrections[-1].position_m, C[:3, 3], atol=1e-9)
    # the correction moves the online pose toward the truth
    T_last = pose(n_lap + 11)
    assert np.linalg.norm((C @ T_on)[:3, 3] - T_last[:3, 3]) < 0.5 * np.linalg.norm(
        T_on[:3, 3] - T_last[:3, 3]
    )
