"""The SLAM and sensor agents on the in-process bus: late matches and a resumed sensor."""

from __future__ import annotations

import numpy as np
import pytest

from cans.agents.nodes.sensor import SensorAgent
from cans.agents.nodes.slam import SlamAgent
from cans.agents.runtime.agent import RunContext
from cans.agents.runtime.bus import InProcessBus, Topic
from cans.agents.runtime.messages import FeaturesMsg, MatchesMsg, RGBDFrameMsg
from cans.config import load_config
from cans.config.metrics import COLOUR, GIS
from cans.imaging.features import Feature
from cans.imaging.sources.synthetic import SyntheticSource
from cans.kvdb.store import Store


def _feature(x: float) -> Feature:
    return Feature(
        kind="ellipsoid",
        centroid_m=np.array([x, 0.0, 1.5]),
        axes_m=np.array([0.1, 0.05, 0.02]),
        quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
        # every channel the store keeps (colour and the GIS metrics): a feature lacking one is
        # left out of the buffer
        means={n: 100.0 for n in (*COLOUR, *GIS)},
        sigmas={"x": 0.01, "y": 0.01, "z": 0.01},
    )


def test_matches_after_the_filter_moved_on_still_fill_the_buffer():
    cfg = load_config(env={})
    store = Store(cfg.kvdb.metrics, cfg.kvdb)
    bus = InProcessBus(cfg.bus)
    ctx = RunContext(config=cfg, store=store)
    slam = SlamAgent(bus, ctx)
    slam.setup()
    got = []
    bus.subscribe(Topic.BUFFER, lambda key, msg: got.append(msg))
    frames = list(SyntheticSource(3, frames=2, width=160, height=120))
    for fr in frames:
        bus.publish(Topic.RGBD, RGBDFrameMsg.from_frame(fr))
        slam.step(fr.stamp_s)  # frame 1 arrives before frame 0's matches (realtime lag)
    feats = [_feature(0.1), _feature(-0.2)]
    bus.publish(Topic.FEATURES, FeaturesMsg.from_features(frames[0].stamp_s, 0, feats))
    bus.publish(
        Topic.MATCHES,
        MatchesMsg(stamp_s=frames[0].stamp_s, frame_index=0, pairs=np.zeros((0, 2), np.int64),
                   unmatched=np.array([0, 1], np.int64)),
    )  # fmt: skip
    slam.step(frames[1].stamp_s)
    assert slam.counters["late_matches"] == 1
    assert len(got) == 1 and [e.feature_id for e in got[0].entries] == [-1, -1]
    slam.finish()


def test_a_resumed_sensor_continues_after_its_last_frame():
    cfg = load_config(env={})
    src = SyntheticSource(3, frames=4, width=160, height=120)
    bus = InProcessBus(cfg.bus)
    stamps = []
    bus.subscribe(Topic.RGBD, lambda key, msg: stamps.append(msg.stamp_s))
    ctx = RunContext(config=cfg, frame_source=src, resume_stamp_s=float(src.stamps_s[1]))
    sensor = SensorAgent(bus, ctx)
    sensor.setup()
    while sensor.step(0.0):
        pass
    assert stamps == [float(t) for t in src.stamps_s[2:4]]
    assert sensor.counters["resume_skipped"] == 2 and sensor.counters["non_monotonic"] == 0


def test_feature_arrays_are_the_metric_values_of_the_features():
    from cans.agents.runtime.convert import feature_arrays

    rng = np.random.default_rng(5)
    metrics = load_config(env={}).kvdb.metrics + ["gis_a"]
    feats = []
    for k in range(6):
        q = rng.normal(size=4)
        feats.append(
            Feature(
                kind="prism" if k % 2 else "ellipsoid",
                centroid_m=rng.normal(size=3),
                axes_m=rng.uniform(0.01, 0.2, 3),
                quat_xyzw=q / np.linalg.norm(q),
                means={n: float(rng.uniform(0, 255)) for n in ("R", "G", "B", "L", "u")},
                sigmas={"x": 0.01, "z": 0.03, "R": 2.0},
            )
        )
    arr = feature_arrays(FeaturesMsg.from_features(1.0, 0, feats), metrics)
    want = np.array([f.metric_values(metrics) for f in feats])
    assert np.allclose(arr.values, want, atol=1e-15, equal_nan=True)
    assert np.isnan(arr.values[:, metrics.index("v")]).all()  # no "v" channel: NaN
    assert arr.sigmas.tolist() == [[f.sigmas.get(n, 0.0) for n in metrics] for f in feats]
    assert arr.kinds == tuple(f.kind for f in feats) and len(arr) == 6
    assert np.array_equal(arr.centroid_m, [f.centroid_m for f in feats])
    empty = feature_arrays(FeaturesMsg.from_features(1.0, 0, []), metrics)
    assert empty.values.shape == (0, len(metrics)) and len(empty) == 0


def test_buffer_message_equals_the_validated_message():
    from cans.agents.runtime.convert import buffer_message
    from cans.agents.runtime.messages import BufferEntry, BufferEntryMsg, decode, encode
    from cans.config import InputError

    rng = np.random.default_rng(6)
    metrics = load_config(env={}).kvdb.metrics
    ids = np.array([-1, 4, 7, -1], np.int64)
    kinds = ["prism", "ellipsoid", "ellipsoid", "prism"]
    vals = rng.normal(size=(4, len(metrics)))
    sigs = rng.uniform(0, 1, (4, len(metrics)))
    got = buffer_message(2.5, metrics, ids, kinds, vals, sigs)
    want = BufferEntryMsg(
        stamp_s=2.5,
        entries=[
            BufferEntry(feature_id=i, kind=k, metric_names=metrics, values=v, sigmas=s)
            for i, k, v, s in zip(ids, kinds, vals, sigs, strict=True)
        ],
    )
    assert encode(got) == encode(want)
    back = decode(encode(got))
    assert [e.feature_id for e in back.entries] == ids.tolist()
    assert np.array_equal(np.array([e.values for e in back.entries]), vals)
    bad = sigs.copy()
    bad[1, 2] = -0.1
    for args in (
        (ids, kinds, vals, bad),
        (ids, kinds, np.where(vals > 1.5, np.nan, vals), sigs),
        (ids, ["box"] * 4, vals, sigs),
        (ids - 5, kinds, vals, sigs),
    ):
        with pytest.raises(InputError, match="buffer_message"):
            buffer_message(2.5, metrics, *args)


def test_every_state_carries_the_latest_loop_correction():
    from cans.agents.runtime.messages import SlamCorrectionMsg

    cfg = load_config(env={})
    bus = InProcessBus(cfg.bus)
    slam = SlamAgent(bus, RunContext(config=cfg, store=Store(cfg.kvdb.metrics, cfg.kvdb)))
    slam.setup()
    states = []
    bus.subscribe(Topic.STATE, lambda key, msg: states.append(msg))
    frames = list(SyntheticSource(3, frames=3, width=160, height=120))
    q = np.array([0.0, 0.0, np.sin(0.05), np.cos(0.05)])
    for k, fr in enumerate(frames):
        if k == 1:  # a closure between frames 0 and 1
            bus.publish(
                Topic.CORRECTION,
                SlamCorrectionMsg(stamp_s=fr.stamp_s, keyframe=0, position_m=[0.1, -0.2, 0.0],
                                  quat_xyzw=q, closures=1),
            )  # fmt: skip
        bus.publish(Topic.RGBD, RGBDFrameMsg.from_frame(fr))
        bus.publish(Topic.FEATURES, FeaturesMsg.from_features(fr.stamp_s, k, []))
        slam.step(fr.stamp_s)
    by_stamp = {}
    for st in states:  # the last state of a stamp is the frame's final one
        by_stamp[st.stamp_s] = st
    first, *later = (by_stamp[fr.stamp_s] for fr in frames)
    np.testing.assert_array_equal(first.correction_position_m, np.zeros(3))
    np.testing.assert_array_equal(first.correction_quat_xyzw, [0.0, 0.0, 0.0, 1.0])
    for st in later:  # kept until the next correction
        np.testing.assert_array_equal(st.correction_position_m, [0.1, -0.2, 0.0])
        np.testing.assert_allclose(st.correction_quat_xyzw, q)
    assert slam.counters["corrections"] == 1
    slam.finish()


def test_map_pose_of_applies_the_correction_and_rotates_the_covariance():
    import numpy as np
    from scipy.spatial.transform import Rotation

    from cans.agents.runtime.convert import correction_of, map_pose_of, pose_of
    from cans.agents.runtime.messages import SlamStateMsg

    rng = np.random.default_rng(3)
    A = rng.normal(size=(12, 12))
    st = SlamStateMsg(
        stamp_s=1.0, position_m=[1.0, 2.0, 0.5], velocity_mps=[0.1, 0.0, 0.0],
        quat_xyzw=Rotation.from_euler("x", 20, degrees=True).as_quat(),
        angular_rate_rps=np.zeros(3), covariance=A @ A.T,
    )  # fmt: skip
    T, P = map_pose_of(st)  # no correction: the online pose, bit for bit
    assert correction_of(st) is None
    np.testing.assert_array_equal(T, pose_of(st))
    np.testing.assert_array_equal(P, st.covariance)
    Rc = Rotation.from_euler("z", 90, degrees=True)
    c = st.model_copy(update={"correction_position_m": np.array([0.0, 0.0, 1.0]),
                              "correction_quat_xyzw": Rc.as_quat()})  # fmt: skip
    T, P = map_pose_of(c)
    np.testing.assert_allclose(T[:3, 3], [-2.0, 1.0, 1.5], atol=1e-12)  # z-rotation, then +z
    np.testing.assert_allclose(T[:3, :3], Rc.as_matrix() @ pose_of(st)[:3, :3], atol=1e-12)
    R = Rc.as_matrix()
    np.testing.assert_allclose(P[:3, :3], R @ st.covariance[:3, :3] @ R.T, atol=1e-12)
    np.testing.assert_allclose(P[6:9, 6:9], R @ st.covariance[6:9, 6:9] @ R.T, atol=1e-12)
    np.testing.assert_allclose(P[9:, 9:], st.covariance[9:, 9:], atol=1e-12)  # body rate
    np.testing.assert_allclose(np.linalg.eigvalsh(P), np.linalg.eigvalsh(st.covariance))
