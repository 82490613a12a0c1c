"""The mission library (issue 16 item 4): goal choice, reassessment and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from cans.config.errors import ConfigError, InputError
from cans.config.mission import parse_mission
from cans.planning.freespace import FreeSpace
from cans.planning.mission import Area, MapSnapshot, Mission, PlanFeedback, check_mission
from cans.planning.obstacles import Obstacle

ROOM = """
[mission]
bounds_lo_m = [-3.0, -3.0, -1.0]
bounds_hi_m = [3.0, 3.0, 2.0]
"""


def _mission(tasks: str, extra: str = "") -> Mission:
    return Mission(parse_mission(ROOM + extra + tasks))


def _ball(c, r=0.2, id=0) -> Obstacle:
    return Obstacle("ellipsoid", np.array(c, float), np.full(3, r), id=id)


def test_visit_point_reached_then_return_home() -> None:
    m = _mission('[[task]]\ntype = "visit"\npoint_m = [1.0, 0.0, 0.0]\n[[task]]\ntype = "return"\n')
    d = m.step(0.0, [0.0, 0.0, 0.0], MapSnapshot())
    np.testing.assert_allclose(d.goal_m, [1, 0, 0])
    assert d.status.state == "running" and d.status.task_index == 0
    d = m.step(1.0, [0.95, 0.0, 0.0], MapSnapshot())  # within 10 cm: done, next task: home
    assert m.tasks[0].state == "done"
    np.testing.assert_allclose(d.goal_m, [0, 0, 0])
    d = m.step(2.0, [0.02, 0.0, 0.0], MapSnapshot())
    assert d.goal_m is None and d.status.state == "done"
    assert d.status.reason == "every task done"


def test_visit_standoff_faces_the_robot() -> None:
    m = _mission('[[task]]\ntype = "visit"\npoint_m = [2.0, 0.0, 0.0]\nstandoff_m = 0.5\n')
    d = m.step(0.0, [0.0, 0.0, 0.0], MapSnapshot())
    np.testing.assert_allclose(d.goal_m, [1.5, 0.0, 0.0], atol=1e-9)


def test_visit_inside_an_obstacle_fails_with_the_reason_and_the_mission_goes_on() -> None:
    m = _mission('[[task]]\ntype = "visit"\npoint_m = [1.0, 0.0, 0.0]\n[[task]]\ntype = "return"\n')
    snap = MapSnapshot((_ball([1.0, 0.0, 0.0]),), np.array([5]))
    d = m.step(0.0, [0.0, 0.0, 0.0], snap)
    assert m.tasks[0].state == "failed"
    assert "mapped obstacle" in m.tasks[0].reason
    assert d.goal_m is None or np.linalg.norm(d.goal_m) < 1e-9  # home is where it stands
    d = m.step(0.5, [0.0, 0.0, 0.0], snap)
    assert d.status.state == "finished" and "task 0 (visit)" in d.status.reason


def test_unreachable_goal_is_dropped_not_looped_on() -> None:
    m = _mission('[[task]]\ntype = "visit"\npoint_m = [1.0, 0.0, 0.0]\n', "max_plan_failures = 2\n")
    d = m.step(0.0, [0.0, 0.0, 0.0], MapSnapshot())
    g = d.goal_m
    fails = [PlanFeedback(g, False, "start inside obstacle")] * 2
    d = m.step(0.5, [0.0, 0.0, 0.0], MapSnapshot(), fails)
    assert m.tasks[0].state == "failed"
    assert "unreachable" in m.tasks[0].reason
    assert m.tasks[0].unreachable == 1
    assert d.status.state == "finished"


def test_blocked_path_and_new_obstacle_on_the_goal_are_reassessments() -> None:
    m = _mission(
        '[[task]]\ntype = "visit"\npoint_m = [2.0, 0.0, 0.0]\nstandoff_m = 0.5\n',
        "max_plan_failures = 3\n",
    )
    d = m.step(0.0, [0.0, 0.0, 0.0], MapSnapshot(version=1))
    g = d.goal_m
    m.step(0.5, [0.1, 0, 0], MapSnapshot(version=1), [PlanFeedback(g, True)])
    m.step(1.0, [0.2, 0, 0], MapSnapshot(version=1), [PlanFeedback(g, False, "blocked")])
    assert m.reassessments == 1  # success then failure: the path got blocked
    # a new obstacle on the goal: another stand-off point around the target
    snap = MapSnapshot((_ball(g, 0.15, id=9),), np.array([3]), version=2)
    d = m.step(1.5, [0.3, 0, 0], snap)
    assert m.map_changes == 1 and m.reassessments == 2
    assert d.goal_m is not None and np.linalg.norm(d.goal_m - g) > 0.2
    assert abs(np.linalg.norm(d.goal_m - [2.0, 0, 0]) - 0.5) < 1e-9


def _free_half() -> FreeSpace:
    fs = FreeSpace([-3, -3, -1], [3, 3, 2], 0.1)
    fs.touched[:30] = True  # x < 0 seen free, x >= 0 unknown
    fs.odds[:30] = -5
    return fs


def test_explore_goes_to_a_frontier_and_ends_on_coverage() -> None:
    m = _mission(
        '[[task]]\ntype = "explore"\nbox_lo_m = [-3, -3, -1]\nbox_hi_m = [3, 3, 2]\n'
        "coverage = 0.9\n"
    )
    fs = _free_half()
    d = m.step(0.0, [-1.0, 0.0, 0.0], MapSnapshot(free=fs))
    assert d.goal_m is not None
    assert -0.2 < d.goal_m[0] < 0.0  # the edge of the free half
    assert d.goal_m[2] == 0.0  # at the cruise height (home's)
    assert 0.45 < m.tasks[0].coverage < 0.55
    fs.touched[:] = True
    fs.odds[:] = -5
    d = m.step(1.0, [-0.5, 0.0, 0.0], MapSnapshot(free=fs))
    assert m.tasks[0].state == "done" and d.status.state == "done"


def test_explore_without_a_record_or_past_its_time_fails_saying_why() -> None:
    m = _mission('[[task]]\ntype = "explore"\nbox_lo_m = [-1, -1, -1]\nbox_hi_m = [1, 1, 1]\n')
    d = m.step(0.0, [0.0, 0.0, 0.0], MapSnapshot())
    assert m.tasks[0].state == "failed" and "free-space record" in m.tasks[0].reason
    m = _mission(
        '[[task]]\ntype = "explore"\nbox_lo_m = [-3, -3, -1]\nbox_hi_m = [3, 3, 2]\n'
        "time_limit_s = 5\n"
    )
    fs = _free_half()
    assert m.step(0.0, [-1.0, 0.0, 0.0], MapSnapshot(free=fs)).goal_m is not None
    d = m.step(5.0, [-1.0, 0.0, 0.0], MapSnapshot(free=fs))
    assert m.tasks[0].state == "failed" and "time limit" in m.tasks[0].reason
    assert d.status.state == "finished"


def test_inspect_visits_every_feature_of_the_kind() -> None:
    m = _mission(
        '[[task]]\ntype = "inspect"\nkind = "ellipsoid"\nstandoff_m = 0.5\nmin_observations = 2\n'
    )
    obs = (_ball([1.0, 0, 0], 0.1, 1), _ball([-1.0, 1.0, 0], 0.1, 2), _ball([0, -2, 0], 0.1, 3))
    snap = MapSnapshot(obs, np.array([3, 3, 1]))  # id 3 seen once: skipped
    pos = np.zeros(3)
    visited = []
    for k in range(6):
        d = m.step(float(k), pos, snap)
        if d.goal_m is None:
            break
        visited.append(d.goal_m.copy())
        pos = d.goal_m.copy()  # arrive
    assert m.tasks[0].state == "done" and m.tasks[0].reached == 2
    assert len(visited) == 2
    assert abs(np.linalg.norm(visited[0] - [1.0, 0, 0]) - 0.5) < 1e-9  # nearest first


def test_inspect_on_an_empty_map_waits_then_fails() -> None:
    m = _mission('[[task]]\ntype = "inspect"\nkind = "prism"\nwait_s = 3\n')
    d = m.step(0.0, [0, 0, 0], MapSnapshot())
    assert d.goal_m is None and m.tasks[0].state == "waiting"
    d = m.step(3.0, [0, 0, 0], MapSnapshot())
    assert m.tasks[0].state == "failed" and "no prism in the map" in m.tasks[0].reason


def test_priority_a_new_area_preempts_the_lower_task() -> None:
    m = _mission(
        '[[task]]\ntype = "visit"\npoint_m = [-2.0, 0.0, 0.0]\npriority = 0\n'
        '[[task]]\ntype = "visit"\narea_class = "flat"\nstandoff_m = 0.5\npriority = 5\n',
        'order = "priority"\n',
    )
    d = m.step(0.0, [0, 0, 0], MapSnapshot())
    assert d.status.task_index == 0  # no flat area yet: the lower task runs
    assert m.tasks[1].state == "waiting"
    snap = MapSnapshot(areas=(Area(7, "flat", np.array([1.0, 1.0, 0.0]), 3),), version=3)
    d = m.step(0.5, [0, 0, 0], snap)
    assert d.status.task_index == 1
    assert m.tasks[0].state == "pending" and m.reassessments == 1


def test_bad_mission_files_are_clear_errors() -> None:
    cases = {
        '[[task]]\ntype = "fly"\n': "unknown task type 'fly'",
        '[[task]]\ntype = "inspect"\nkind = "cube"\n': "kind",
        '[[task]]\ntype = "inspect"\narea_class = "shiny"\n': "area_class",
        '[[task]]\ntype = "visit"\npoint_m = [9, 0, 0]\n': "outside the room",
        '[[task]]\ntype = "visit"\npoint_m = [1, 0, 0]\narea_class = "flat"\n': "exactly one",
        '[[task]]\ntype = "return"\nspeed = 3\n': "speed",
        "[mission]\n": "task",
        "[[task]\n": "not valid TOML",
    }
    for text, want in cases.items():
        with pytest.raises(ConfigError, match=want):
            parse_mission(text if text.startswith("[mission]") else ROOM + text)
    with pytest.raises(InputError):
        Mission("not a mission")  # type: ignore[arg-type]


def test_check_mission_against_a_map() -> None:
    mf = parse_mission(
        ROOM + '[[task]]\ntype = "visit"\npoint_m = [1.0, 0.0, 0.0]\n'
        '[[task]]\ntype = "inspect"\nkind = "prism"\n'
    )
    assert check_mission(mf) == []
    probs = check_mission(mf, MapSnapshot((_ball([1.0, 0, 0]),), np.array([4])))
    assert any("task[0] (visit)" in p and "obstacle" in p for p in probs)
    assert any("the map has no prism" in p for p in probs)
    assert any("empty" in p for p in check_mission(mf, MapSnapshot()))


def test_explore_probes_when_no_frontier_is_far_enough() -> None:
    m = _mission(
        '[[task]]\ntype = "explore"\nbox_lo_m = [-3, -3, -1]\nbox_hi_m = [3, 3, 2]\n'
        "min_goal_distance_m = 0.5\n"
    )
    fs = FreeSpace([-3, -3, -1], [3, 3, 2], 0.1)
    fs.touched[28:33, 28:33, :] = True  # a small seen-free cube about the robot
    fs.odds[28:33, 28:33, :] = -5
    d = m.step(0.0, [0.05, 0.05, 0.0], MapSnapshot(free=fs))
    assert d.goal_m is not None and "probing" in m.tasks[0].reason
    assert np.hypot(*(d.goal_m[:2] - 0.05)) == pytest.approx(0.8)


def test_snapshot_reads_the_stores_areas_and_a_visit_goes_to_the_nearest_of_its_class() -> None:
    from cans.config.metrics import STORE_DEFAULT
    from cans.kvdb.store import Store

    m = list(STORE_DEFAULT)
    jc = m.index("area_class")

    def row(c, code):
        v = np.zeros(len(m))
        v[0:3] = c
        v[3:6] = (0.5, 0.4, 0.01)
        v[9] = 1.0
        v[jc] = code
        return v

    s = Store(m)
    s.add(np.array([row([2.0, 0, 0], 0), row([1.0, 1.0, 0], 0), row([-1, 0, 0], 2),
                    row([0, -2, 0], 9), row([0.5, -1.5, 0.0], -1)]), None,
          ["area", "area", "area", "area", "ellipsoid"])  # fmt: skip
    snap = MapSnapshot.from_rows(s.rows(), s.metrics)
    # areas by class name (a code outside imaging.areas.classes is left out); not obstacles
    assert [(a.id, a.area_class) for a in snap.areas] == [(0, "flat"), (1, "flat"), (2, "steep")]
    assert [o.id for o in snap.obstacles] == [4]
    own = MapSnapshot.from_rows(s.rows(), s.metrics, classes=["a", "b", "c"])
    assert [a.area_class for a in own.areas] == ["a", "a", "c"]
    mission = _mission('[[task]]\ntype = "visit"\narea_class = "flat"\nstandoff_m = 0.5\n')
    d = mission.step(0.0, [0.0, 0.0, 0.0], snap)
    # the nearest flat area is the one at (1, 1, 0): the goal 0.5 m from it, on the robot's side
    assert np.linalg.norm(d.goal_m - np.array([1.0, 1.0, 0.0])) == pytest.approx(0.5, abs=1e-6)
    assert np.linalg.norm(d.goal_m) < np.sqrt(2.0)
