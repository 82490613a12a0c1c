"""The mission agent in lockstep on the active synthetic camera (issue 16 items 4-5)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cans.agents.runtime.agent import RunContext
from cans.agents.runtime.bus import InProcessBus, Topic
from cans.agents.runtime.lockstep import run_lockstep
from cans.agents.runtime.registry import agent_class
from cans.config import ConfigError, load_config
from cans.config.mission import parse_mission
from cans.imaging.sources.synthetic.active import ActiveSource


def _config():
    # 160 x 120 frames: the pixel-count predicates scaled by the area ratio (1/16)
    return load_config(
        overrides=[
            "imaging.predicates.min_pixels=14",
            "imaging.predicates.max_pixels=500",
            "imaging.extraction.min_patch_points=10",
            "imaging.sources.synthetic.rate_hz=10",
            "planning.duration_s=3",
        ],
        env={},
    )


MISSION = """
[active]
duration_s = 4.0
tracking_error_m = 0.0
[[task]]
type = "visit"
point_m = [0.4, 0.0, 0.0]
[[task]]
type = "return"
"""


def test_agent_needs_a_mission() -> None:
    cfg = _config()
    with pytest.raises(ConfigError, match="mission file"):
        agent_class("mission")(InProcessBus(cfg.bus), RunContext(config=cfg))


def test_closed_loop_visit_in_lockstep(tmp_path) -> None:
    mf = parse_mission(MISSION)
    cfg = _config()
    src = ActiveSource(0, cfg, active=mf.active, width=160, height=120)
    seen = []
    s = run_lockstep(src, tmp_path / "run", cfg, progress=False, mission=mf,
                     observer=lambda k, now, ctx: seen.append(k))  # fmt: skip
    assert seen == list(range(40))
    m = s["mission"]
    assert m["decisions"] >= 5 and m["plans"] >= 1
    st = m["status"]
    assert st["tasks"][0]["goals"] == 1
    assert s["active"]["collisions"] == 0
    assert s["active"]["distance_m"] > 0.1  # the camera followed the plans
    assert s["agents"]["mission"]["counters"]["frames_integrated"] == s["frames"]
    assert s["frames"] == 40
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert saved["mission"]["status"]["state"] == st["state"]


def test_status_messages_on_the_bus() -> None:
    from cans.agents.runtime.messages import SlamStateMsg

    mf = parse_mission(MISSION)
    cfg = _config()
    bus = InProcessBus(cfg.bus)
    got = []
    goals = []
    bus.subscribe(Topic.MISSION_STATUS, lambda k, m: got.append(m))
    bus.subscribe(Topic.GOAL, lambda k, m: goals.append(m))
    agent = agent_class("mission")(bus, RunContext(config=cfg, mission=mf))
    agent.setup()
    assert not agent.step(0.0)  # no state yet
    st = SlamStateMsg(
        stamp_s=0.0, position_m=np.zeros(3), velocity_mps=np.zeros(3),
        quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), angular_rate_rps=np.zeros(3),
        covariance=np.eye(12),
    )  # fmt: skip
    bus.publish(Topic.STATE, st)
    assert agent.step(0.0)
    assert got[-1].state == "running" and got[-1].task_index == 0
    np.testing.assert_allclose(goals[-1].position_m, [0.4, 0.0, 0.0])
    bus.publish(Topic.STATE, st.model_copy(update={"position_m": np.array([0.38, 0.0, 0.0])}))
    agent.step(1.0)  # task 0 reached: the next goal is home
    tasks = json.loads(got[-1].tasks_json)
    assert tasks[0]["state"] == "done" and got[-1].task_index == 1
    np.testing.assert_allclose(goals[-1].position_m, [0.0, 0.0, 0.0])
    bus.close()


def test_a_realtime_sensor_steers_the_synthetic_camera_along_the_plans(tmp_path) -> None:
    """Realtime missions: the sensor opens the mission's active source itself and moves it
    along each plan on planning/trajectory before making the next frame; it writes the
    source's report to active.json for the supervisor."""
    from cans.agents.runtime.messages import TrajectoryMsg

    mf = parse_mission(MISSION)
    # no consumer processes on an in-process bus: no wait for their tokens, no flow control
    cfg = _config().model_copy(deep=True)
    launch = cfg.launch.model_copy(update={"sensor_ready_timeout_s": 0.0,
                                           "sensor_flow_topic": None})  # fmt: skip
    cfg = cfg.model_copy(update={"launch": launch})
    bus = InProcessBus(cfg.bus)
    ctx = RunContext(config=cfg, mission=mf, source="synthetic:0", out_dir=tmp_path,
                     runtime="realtime")  # fmt: skip
    sensor = agent_class("sensor")(bus, ctx)
    sensor.setup()
    src = sensor._source
    assert isinstance(src, ActiveSource)
    assert sensor.step(0.0)  # frame 0: no plan yet, the robot stands
    t = np.linspace(0.0, 2.0, 21)
    plan = TrajectoryMsg(stamp_s=0.0, success=True, t_s=t,
                         position_m=np.column_stack([0.3 * t, 0 * t, 0 * t]),
                         velocity_mps=np.tile([0.3, 0.0, 0.0], (21, 1)))  # fmt: skip
    bus.publish(Topic.TRAJECTORY, plan)
    for _ in range(10):  # 1 s at 10 Hz
        assert sensor.step(0.0)
    assert sensor.counters["plans_followed"] == 1
    moved = np.linalg.norm(src.positions[-1] - src.positions[0])
    assert 0.1 < moved < 0.4  # about 0.3 m/s for 1 s, within the acceleration limit
    sensor.finish()
    report = json.loads((tmp_path / "active.json").read_text())
    assert report["collisions"] == 0 and report["distance_m"] > 0.1
    bus.close()
