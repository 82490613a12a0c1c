"""The active synthetic camera (issue 16 item 5): it follows plans, stays smooth, stops on a
failed plan, and reports collisions against the scene's truth."""

from __future__ import annotations

import numpy as np
import pytest

from cans.config.errors import InputError
from cans.config.mission import ActiveConfig
from cans.imaging.sources.synthetic import Scene, SceneObject
from cans.imaging.sources.synthetic.active import (
    ActivePath,
    ActiveSource,
    scene_collision,
    sweep_path,
)


def _line_plan(speed=0.2, duration=5.0, n=51):
    t = np.linspace(0.0, duration, n)
    p = np.stack([speed * t, 0 * t, 0 * t], axis=1)
    v = np.tile([speed, 0.0, 0.0], (n, 1))
    return t, p, v


def test_path_follows_a_plan_within_the_speed_limit() -> None:
    cfg = ActiveConfig(tracking_error_m=0.0, speed_limit_mps=0.3)
    path = ActivePath(cfg)
    t, p, v = _line_plan(speed=0.5)  # asks for more than the limit
    path.follow(0.0, t, p, v, True)
    path.advance(3.0)
    end = path.position_at(3.0)
    assert 0.6 < end[0] - cfg.start_m[0] <= 0.3 * 3.0 + 1e-9
    steps = np.linalg.norm(np.diff(path._p[: path._n], axis=0), axis=1)
    assert steps.max() <= 0.3 * 1e-3 + 1e-12
    T = path.poses(np.array([3.0]))[0]
    np.testing.assert_allclose(T[:3, 3], end)
    np.testing.assert_allclose(T[:3, 2], [1.0, 0.0, 0.0], atol=1e-6)  # looks along the motion


def test_plans_are_in_the_run_world_and_carried_from_the_true_position() -> None:
    cfg = ActiveConfig(start_yaw_rad=np.pi / 2, tracking_error_m=0.0)  # run x = scene +y
    path = ActivePath(cfg)
    t, p, v = _line_plan()
    path.follow(0.0, t, p + 10.0, v, True)  # an offset start: only the displacement counts
    path.advance(8.0)
    moved = path.position_at(8.0) - np.array(cfg.start_m)
    np.testing.assert_allclose(moved, [0.0, 1.0, 0.0], atol=0.02)
    np.testing.assert_allclose(path.to_run(path.to_scene([[1.0, 2.0, 3.0]])), [[1, 2, 3]])


def test_a_failed_plan_stops_the_robot() -> None:
    path = ActivePath(ActiveConfig(tracking_error_m=0.0))
    t, p, v = _line_plan()
    path.follow(0.0, t, p, v, True)
    path.advance(2.0)
    path.follow(2.0, t, p, v, False)
    path.advance(4.0)
    a, b = path.position_at(3.5), path.position_at(4.0)
    assert np.linalg.norm(b - a) < 1e-9  # braked (0.8 m/s^2 stops 0.2 m/s in 0.25 s)


def test_source_frames_and_imu_are_consistent_with_the_motion() -> None:
    src = ActiveSource(0, active=ActiveConfig(duration_s=1.0), width=64, height=48)
    hs = src.handles()
    h0 = next(hs)
    src.follow(0.0, *_line_plan(), True)
    frames = [h0.load()] + [h.load() for h in hs]
    assert len(frames) == 30 and len(src.positions) == 30
    assert frames[-1].T_world_camera_gt[0, 3] > frames[0].T_world_camera_gt[0, 3]
    acc = np.concatenate([f.imu for f in frames])[:, 4:7]
    assert np.all(np.abs(np.linalg.norm(acc, axis=1) - 9.81) < 1.5)  # no spikes
    poses, stamps = src.trajectory()
    assert poses.shape == (30, 4, 4) and stamps[-1] == pytest.approx(29 / 30)
    assert src.report()["collisions"] == 0


def test_collisions_are_checked_against_the_truth() -> None:
    box = SceneObject(0, "box", np.array([0.0, 0.0, 1.0]), np.array([0.2, 0.2, 0.2]),
                      np.array([0.0, 0.0, 0.0, 1.0]))  # fmt: skip
    scene = Scene(objects=(box,), table=False)
    assert scene_collision(scene, [0.0, 0.0, 1.0], 0.1) == "object 0"
    assert scene_collision(scene, [0.35, 0.0, 1.0], 0.2) == "object 0"
    assert scene_collision(scene, [0.45, 0.0, 1.0], 0.2) == ""
    assert scene_collision(scene, [2.9, 0.0, 1.0], 0.2) == "wall"
    table = Scene(table=True)
    assert scene_collision(table, [0.0, 0.0, 0.72], 0.05) == "table"
    cfg = ActiveConfig(start_m=[-1.0, 0.0, 1.0], tracking_error_m=0.0, duration_s=6.0)
    src = ActiveSource(0, active=cfg, scene=scene, width=32, height=24)
    src.fixed = True
    t, p, v = _line_plan(speed=0.3, duration=6.0)
    src.path.follow_scene(0.0, t, p + [-1.0, 0.0, 1.0], v)  # straight into the box
    for _h in src.handles():
        pass
    rep = src.report()
    assert rep["collisions"] > 0 and rep["collision_frames"][0]["with"] == "object 0"
    with pytest.raises(InputError, match="starts in collision"):
        ActiveSource(0, active=ActiveConfig(start_m=[0.0, 0.0, 1.0]), scene=scene)


def test_sweep_covers_the_box_at_constant_speed() -> None:
    t, p, v = sweep_path([-1, -1], [1, 1], 1.0, 1.0, 0.5, [-2.0, -1.0, 1.0])
    assert p[:, 0].min() >= -2.0 - 1e-9 and p[:, 0].max() <= 1.0 + 1e-9
    assert set(np.round(p[-20:, 1], 6)) <= {1.0}
    sp = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(t)
    assert np.all(sp <= 0.5 + 1e-9)
    assert np.isclose(t[-1] * 0.5, 1.0 + 3 * 2.0 + 2 * 1.0, atol=0.05)  # approach, lanes, turns
