"""The dbutil agent keeps the space the camera went through out of the map."""

from __future__ import annotations

import json

import numpy as np

from cans.agents.nodes.dbutil import DbUtilAgent
from cans.agents.runtime.agent import RunContext
from cans.agents.runtime.bus import InProcessBus, Topic
from cans.agents.runtime.convert import buffer_message
from cans.agents.runtime.messages import SlamStateMsg
from cans.config import load_config
from cans.kvdb.store import Store


def _state(stamp_s: float, position) -> SlamStateMsg:
    return SlamStateMsg(
        stamp_s=stamp_s,
        position_m=np.asarray(position, float),
        velocity_mps=np.zeros(3),
        quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
        angular_rate_rps=np.zeros(3),
        covariance=np.eye(12) * 1e-4,
    )


def test_a_prism_reaching_into_a_camera_position_is_cut_back(tmp_path):
    cfg = load_config(env={})
    store = Store(cfg.kvdb.metrics, cfg.kvdb)
    bus = InProcessBus(cfg.bus)
    agent = DbUtilAgent(bus, RunContext(config=cfg, store=store, out_dir=tmp_path))
    agent.setup()
    metrics = list(cfg.kvdb.metrics)
    v = np.zeros((1, len(metrics)))
    slab = {"x": 0.0, "y": 0.0, "z": 0.0, "a": 1.0, "b": 0.8, "c": 0.3, "qw": 1.0}
    for n, x in slab.items():
        v[0, metrics.index(n)] = x
    msg = buffer_message(0.0, metrics, np.array([-1]), ["prism"], v, np.full_like(v, 0.01))
    bus.publish(Topic.BUFFER, msg)
    bus.publish(Topic.STATE, _state(0.0, [0.0, 0.0, 0.25]))  # inside the slab, near its top
    assert agent.step(0.0)
    r = store.get(store.ids())
    z, c = r.values[0, metrics.index("z")], r.values[0, metrics.index("c")]
    # cut at z = 0.25 - 0.1 (slam.carve_radius_m): z in [-0.3, 0.15]
    assert np.isclose(c, 0.225) and np.isclose(z, -0.075)
    assert agent.counters["carved"] == 1
    line = json.loads((tmp_path / "carves.jsonl").read_text().splitlines()[0])
    assert line == {"stamp_s": 0.0, "id": int(r.ids[0]), "action": "cut"}
    # a position far from everything changes nothing; states alone still make a cycle
    bus.publish(Topic.STATE, _state(0.1, [5.0, 5.0, 5.0]))
    assert agent.step(0.1) and agent.counters["carved"] == 1
    agent.finish()
