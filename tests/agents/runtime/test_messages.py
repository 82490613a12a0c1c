"""Tests of the message schemas and the msgpack codec (cans.agents.runtime.messages).

Round trips are Hypothesis properties over every message kind; the wire layout is checked
against plain msgpack and against payloads built by hand from docs/wire-format.md (what a client
in another language would send); the fuzz tests feed random, truncated and mutated bytes and
require a valid message or a DecodeError, never anything else.
"""

from __future__ import annotations

import gc
import math
import pickle
import re
import struct
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from cans.agents.runtime import messages as M
from cans.config.errors import CansError, InputError
from cans.imaging.features import Feature
from cans.imaging.frames import Intrinsics, RGBDFrame, check_pose

FAST = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

# --------------------------------------------------------------------------------------------
# Strategies
# --------------------------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
small = st.floats(-1e6, 1e6, allow_nan=False)
any_float = st.floats(width=64)  # NaN and infinities included
stamps = st.floats(0, 1e9, allow_nan=False)
counts = st.integers(0, 2**63 - 1)
names = st.from_regex(r"[A-Za-z][A-Za-z0-9_]{0,12}", fullmatch=True)
metric_dicts = st.dictionaries(names, any_float, max_size=4)


def f64(*shape: int, elements: st.SearchStrategy[float] = finite) -> st.SearchStrategy:
    return hnp.arrays(np.float64, shape, elements=elements)


@st.composite
def quats(draw: st.DrawFn) -> np.ndarray:
    q = draw(f64(4, elements=st.floats(-1, 1)))
    n = np.linalg.norm(q)
    if n < 0.1:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return q / n


@st.composite
def poses(draw: st.DrawFn) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(draw(quats())).as_matrix()
    T[:3, 3] = draw(f64(3, elements=small))
    return T


@st.composite
def intrinsics(draw: st.DrawFn, height: int, width: int) -> M.IntrinsicsRecord:
    pos = st.floats(1e-3, 1e4)
    return M.IntrinsicsRecord(
        fx=draw(pos),
        fy=draw(pos),
        cx=draw(small),
        cy=draw(small),
        width=width,
        height=height,
        depth_scale=draw(pos),
        distortion=draw(
            st.sampled_from([0, 4, 5, 8]).flatmap(lambda n: st.lists(small, min_size=n, max_size=n))
        ),
    )


@st.composite
def rgbd_msgs(draw: st.DrawFn) -> M.RGBDFrameMsg:
    h, w = draw(st.integers(1, 6)), draw(st.integers(1, 6))
    return M.RGBDFrameMsg(
        frame_index=draw(counts),
        stamp_s=draw(stamps),
        rgb=draw(hnp.arrays(np.uint8, (h, w, 3))),
        depth_m=draw(hnp.arrays(np.float32, (h, w), elements=st.floats(0, 20, width=32))),
        intrinsics=draw(intrinsics(h, w)),
        T_world_camera_gt=draw(st.none() | poses()),
    )


@st.composite
def imu_msgs(draw: st.DrawFn) -> M.ImuMsg:
    n = draw(st.integers(0, 8))
    s = draw(f64(n, 7, elements=any_float))
    s[:, 0] = np.sort(draw(f64(n, elements=stamps)))
    return M.ImuMsg(samples=s)


@st.composite
def feature_records(draw: st.DrawFn) -> M.FeatureRecord:
    return M.FeatureRecord(
        kind=draw(st.sampled_from(["ellipsoid", "prism"])),
        centroid_m=draw(f64(3)),
        axes_m=draw(f64(3, elements=st.floats(0, 1e3))),
        quat_xyzw=draw(quats()),
        means=draw(metric_dicts),
        spreads=draw(metric_dicts),
        sigmas=draw(metric_dicts),
        n_pixels=draw(counts),
        n_invalid=draw(counts),
        label=draw(st.integers(-(2**63), 2**63 - 1)),
    )


@st.composite
def features_msgs(draw: st.DrawFn) -> M.FeaturesMsg:
    return M.FeaturesMsg(
        stamp_s=draw(stamps),
        frame_index=draw(counts),
        frame=draw(st.sampled_from(["camera", "world"])),
        features=draw(st.lists(feature_records(), max_size=4)),
    )


@st.composite
def matches_msgs(draw: st.DrawFn) -> M.MatchesMsg:
    obs = draw(st.lists(st.integers(0, 10**6), unique=True, max_size=8))
    k = draw(st.integers(0, len(obs)))
    ids = draw(st.lists(counts, min_size=k, max_size=k))
    pairs = np.array([[o, i] for o, i in zip(obs[:k], ids, strict=True)], np.int64).reshape(-1, 2)
    return M.MatchesMsg(
        stamp_s=draw(stamps),
        frame_index=draw(counts),
        pairs=pairs,
        unmatched=np.array(obs[k:], np.int64),
    )


@st.composite
def slam_msgs(draw: st.DrawFn) -> M.SlamStateMsg:
    return M.SlamStateMsg(
        stamp_s=draw(stamps),
        position_m=draw(f64(3)),
        velocity_mps=draw(f64(3)),
        quat_xyzw=draw(quats()),
        angular_rate_rps=draw(f64(3)),
        covariance=draw(f64(12, 12)),
        correction_position_m=draw(f64(3)),
        correction_quat_xyzw=draw(quats()),
    )


@st.composite
def correction_msgs(draw: st.DrawFn) -> M.SlamCorrectionMsg:
    return M.SlamCorrectionMsg(
        stamp_s=draw(stamps),
        keyframe=draw(counts),
        position_m=draw(f64(3)),
        quat_xyzw=draw(quats()),
        closures=draw(counts),
    )


@st.composite
def buffer_entries(draw: st.DrawFn) -> M.BufferEntry:
    metric = draw(st.lists(names, unique=True, max_size=6))
    m = len(metric)
    return M.BufferEntry(
        feature_id=draw(st.integers(-1, 2**63 - 1)),
        kind=draw(st.sampled_from(["ellipsoid", "prism"])),
        metric_names=metric,
        values=draw(f64(m, elements=any_float)),
        sigmas=draw(f64(m, elements=st.floats(0, 1e3) | st.just(math.nan))),
        n_obs=draw(st.integers(1, 2**63 - 1)),
    )


@st.composite
def buffer_msgs(draw: st.DrawFn) -> M.BufferEntryMsg:
    return M.BufferEntryMsg(
        stamp_s=draw(stamps), entries=draw(st.lists(buffer_entries(), max_size=4))
    )


@st.composite
def bounds(draw: st.DrawFn) -> list[float | None]:
    side = st.none() | st.just(math.nan) | small
    lo, hi = draw(side), draw(side)
    if lo is not None and hi is not None and lo > hi:
        lo, hi = hi, lo
    return [lo, hi]


@st.composite
def query_msgs(draw: st.DrawFn) -> M.RangeQueryMsg:
    return M.RangeQueryMsg(
        bounds=draw(st.dictionaries(names, bounds(), max_size=5)),
        feature_kind=draw(st.none() | st.sampled_from(["ellipsoid", "prism"])),
        limit=draw(st.integers(1, M.MAX_QUERY_LIMIT)),
    )


@st.composite
def reply_msgs(draw: st.DrawFn) -> M.RangeReplyMsg:
    if draw(st.booleans()):
        return M.RangeReplyMsg.failure(draw(st.text(min_size=1, max_size=40)))
    n = draw(st.integers(0, 5))
    metric = draw(st.lists(names, unique=True, max_size=4))
    return M.RangeReplyMsg(
        ids=draw(hnp.arrays(np.int64, n, elements=counts)),
        kinds=draw(hnp.arrays(np.uint8, n, elements=st.integers(0, 1))),
        n_obs=draw(hnp.arrays(np.int64, n, elements=counts)),
        metric_names=metric,
        columns=draw(f64(len(metric), n, elements=any_float)),
        truncated=draw(st.booleans()),
    )


@st.composite
def goal_msgs(draw: st.DrawFn) -> M.GoalMsg:
    return M.GoalMsg(position_m=draw(f64(3)), velocity_mps=draw(st.none() | f64(3)))


@st.composite
def trajectory_msgs(draw: st.DrawFn) -> M.TrajectoryMsg:
    n = draw(st.integers(0, 6))
    return M.TrajectoryMsg(
        stamp_s=draw(stamps),
        success=draw(st.booleans()),
        reason=draw(st.text(max_size=30)),
        t_s=np.sort(draw(f64(n, elements=stamps))),
        position_m=draw(f64(n, 3)),
        velocity_mps=draw(f64(n, 3)),
        cost=draw(any_float),
        clearance_m=draw(any_float),
        iterations=draw(counts),
        solve_ms=draw(st.floats(0, 1e6)),
    )


@st.composite
def mission_status_msgs(draw: st.DrawFn) -> M.MissionStatusMsg:
    return M.MissionStatusMsg(
        stamp_s=draw(stamps),
        state=draw(st.sampled_from(["running", "done", "finished", "failed"])),
        task_index=draw(st.integers(-1, 20)),
        goal_m=draw(st.none() | f64(3)),
        reason=draw(st.text(max_size=30)),
        tasks_json=draw(st.text(max_size=30)),
    )


@st.composite
def health_msgs(draw: st.DrawFn) -> M.HealthMsg:
    word = st.from_regex(r"[A-Za-z0-9_\-]{1,12}", fullmatch=True)
    return M.HealthMsg(
        agent=draw(word),
        state=draw(word),
        pid=draw(st.integers(0, 2**31)),
        counters=draw(st.dictionaries(names, counts, max_size=4)),
    )


STRATEGIES = {
    "rgbd_frame": rgbd_msgs(),
    "imu": imu_msgs(),
    "features": features_msgs(),
    "matches": matches_msgs(),
    "slam_state": slam_msgs(),
    "slam_correction": correction_msgs(),
    "buffer": buffer_msgs(),
    "range_query": query_msgs(),
    "range_reply": reply_msgs(),
    "goal": goal_msgs(),
    "trajectory": trajectory_msgs(),
    "mission_status": mission_status_msgs(),
    "health": health_msgs(),
}
any_message = st.one_of(*STRATEGIES.values())


def _arrays(value: object) -> list[np.ndarray]:
    """Every array inside a message or record."""
    if isinstance(value, np.ndarray):
        return [value]
    if isinstance(value, M.BaseRecord):
        return [a for n in type(value).model_fields for a in _arrays(getattr(value, n))]
    if isinstance(value, list):
        return [a for v in value for a in _arrays(v)]
    return []


# --------------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------------


def test_every_kind_has_a_strategy() -> None:
    assert set(STRATEGIES) == set(M.MESSAGE_TYPES)
    for kind, cls in M.MESSAGE_TYPES.items():
        assert cls.model_fields["kind"].default == kind
        assert cls.model_config["frozen"] and cls.model_config["extra"] == "forbid"


@pytest.mark.parametrize("kind", sorted(STRATEGIES))
@FAST
@given(data=st.data())
def test_round_trip(kind: str, data: st.DataObject) -> None:
    msg = data.draw(STRATEGIES[kind])
    wire = M.encode(msg)
    out = M.decode(wire)
    assert type(out) is type(msg)
    assert out == msg
    # Independent of __eq__: the arrays match bit for bit and re-encoding gives the same bytes.
    a_in, a_out = _arrays(msg), _arrays(out)
    assert len(a_in) == len(a_out)
    for x, y in zip(a_in, a_out, strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
        assert not y.flags.writeable
    assert M.encode(out) == wire
    raw = msgpack.unpackb(wire)
    assert list(raw)[:2] == ["kind", "schema_version"]
    assert raw["kind"] == kind and raw["schema_version"] == M.MESSAGE_TYPES[kind].VERSION


def test_nan_fields_survive_bitwise() -> None:
    msg = M.TrajectoryMsg(
        stamp_s=1.0,
        success=False,
        reason="no path",
        t_s=np.zeros(0),
        position_m=np.zeros((0, 3)),
        velocity_mps=np.zeros((0, 3)),
        cost=math.nan,
        clearance_m=math.inf,
    )
    out = M.decode(M.encode(msg))
    assert math.isnan(out.cost) and out.clearance_m == math.inf and out == msg
    imu = M.ImuMsg(samples=np.array([[0.0, math.nan, 1.0, 2.0, -math.inf, 0.0, -0.0]]))
    back = M.decode(M.encode(imu))
    assert back.samples.tobytes() == imu.samples.tobytes()


def test_equality_sees_every_difference() -> None:
    a = M.GoalMsg(position_m=[1.0, 2.0, 3.0])
    assert a == M.GoalMsg(position_m=np.array([1.0, 2.0, 3.0]))
    assert a != M.GoalMsg(position_m=[1.0, 2.0, 3.5])
    assert a != M.GoalMsg(position_m=[1.0, 2.0, 3.0], velocity_mps=[0.0, 0.0, 0.0])
    # bitwise: -0.0 and 0.0 are different arrays
    assert M.GoalMsg(position_m=[0.0, 0.0, 0.0]) != M.GoalMsg(position_m=[-0.0, 0.0, 0.0])
    assert a != "goal"


def test_bytes_like_inputs_decode() -> None:
    wire = M.encode(M.GoalMsg(position_m=[1, 2, 3]))
    for data in (wire, bytearray(wire), memoryview(wire)):
        assert M.decode(data) == M.GoalMsg(position_m=[1.0, 2.0, 3.0])


# --------------------------------------------------------------------------------------------
# The documented wire layout, built by hand as a client in another language would
# --------------------------------------------------------------------------------------------


def _wire_array(dtype: str, shape: list[int], values: list[float], fmt: str) -> dict:
    return {"dtype": dtype, "shape": shape, "data": struct.pack("<" + fmt * len(values), *values)}


def test_hand_built_slam_state_decodes() -> None:
    cov = [float(i) for i in range(144)]
    payload = msgpack.packb(
        {
            "kind": "slam_state",
            "schema_version": 1,
            "stamp_s": 12.5,
            "position_m": _wire_array("float64", [3], [1.0, 2.0, 3.0], "d"),
            "velocity_mps": _wire_array("float64", [3], [0.1, 0.2, 0.3], "d"),
            "quat_xyzw": _wire_array("float64", [4], [0.0, 0.0, 0.0, 1.0], "d"),
            "angular_rate_rps": _wire_array("float64", [3], [0.0, 0.0, 0.5], "d"),
            "covariance": _wire_array("float64", [12, 12], cov, "d"),
        }
    )
    msg = M.decode(payload)
    assert isinstance(msg, M.SlamStateMsg)
    assert msg.stamp_s == 12.5 and msg.position_m.tolist() == [1.0, 2.0, 3.0]
    assert msg.covariance[1, 0] == 12.0  # row-major (C order)
    assert msg.quat_xyzw[3] == 1.0


def test_hand_built_rgbd_frame_decodes_row_major() -> None:
    h, w = 2, 3
    rgb = bytes(range(h * w * 3))
    depth = [0.0, 1.0, 1.5, 2.0, 0.0, 4.0]
    payload = msgpack.packb(
        {
            "kind": "rgbd_frame",
            "schema_version": 1,
            "frame_index": 7,
            "stamp_s": 3,  # an integer where a float is expected is fine
            "rgb": {"dtype": "uint8", "shape": [h, w, 3], "data": rgb},
            "depth_m": _wire_array("float32", [h, w], depth, "f"),
            "intrinsics": {
                "fx": 525.0,
                "fy": 525.0,
                "cx": 1.0,
                "cy": 0.5,
                "width": w,
                "height": h,
                "depth_scale": 5000.0,
                "distortion": [],
            },
            "T_world_camera_gt": None,
        }
    )
    msg = M.decode(payload)
    assert msg.rgb[1, 0].tolist() == [9, 10, 11] and msg.depth_m[1, 2] == 4.0
    assert msg.stamp_s == 3.0 and isinstance(msg.stamp_s, float)


def test_hand_built_query_and_optional_fields_default() -> None:
    payload = msgpack.packb(
        {"kind": "range_query", "schema_version": 2, "bounds": {"x": [-1.0, 1.0], "z": [None, 2]}}
    )
    q = M.decode(payload)
    assert q.intervals() == {"x": (-1.0, 1.0), "z": (-math.inf, 2.0)}
    assert q.limit == 1000 and q.feature_kind is None


def test_safe_dtype_widening_on_the_wire() -> None:
    # A client may send int32 ids and float32 positions; they arrive as int64 / float64.
    payload = msgpack.packb(
        {
            "kind": "matches",
            "schema_version": 1,
            "stamp_s": 0.0,
            "frame_index": 0,
            "pairs": _wire_array("int32", [2, 2], [0, 5, 1, 9], "i"),
            "unmatched": _wire_array("int32", [1], [2], "i"),
        }
    )
    msg = M.decode(payload)
    assert msg.pairs.dtype == np.int64 and msg.pairs.tolist() == [[0, 5], [1, 9]]


@pytest.mark.parametrize(
    ("field", "wire"),
    [
        ("rgb", {"dtype": "float64", "shape": [1, 1, 3], "data": b"\0" * 24}),  # lossy
        ("rgb", {"dtype": "uint16", "shape": [1, 1, 3], "data": b"\0" * 6}),  # lossy
        ("rgb", {"dtype": "float16", "shape": [1, 1, 3], "data": b"\0" * 6}),  # not whitelisted
        ("rgb", {"dtype": "|u1", "shape": [1, 1, 3], "data": b"\0" * 3}),  # numpy spelling
        ("rgb", {"dtype": "uint8", "shape": [1, 1, 3], "data": b"\0" * 4}),  # bytes != shape
        ("rgb", {"dtype": "uint8", "shape": [1, 3], "data": b"\0" * 3}),  # wrong ndim
        ("rgb", {"dtype": "uint8", "shape": [1, 1, True], "data": b"\0"}),  # bool dim
        ("rgb", {"dtype": "uint8", "shape": [1, 1, -3], "data": b""}),  # negative dim
        ("rgb", {"dtype": "uint8", "shape": [1, 1, 3], "data": "abc"}),  # str, not bin
        ("rgb", {"dtype": "uint8", "shape": [1, 1, 3], "data": b"\0" * 3, "x": 1}),  # extra key
        ("rgb", [[[0, 0, 256]]]),  # a nested list converts, but only without loss
        ("rgb", [[[0.0, 0.0, 1.0]]]),
        ("depth_m", {"dtype": "uint16", "shape": [1, 1], "data": b"\1\0"}),  # raw depth units
        ("depth_m", _wire_array("float32", [1, 1], [-1.0], "f")),  # negative depth
        ("depth_m", _wire_array("float32", [1, 1], [math.nan], "f")),  # NaN depth
    ],
)
def test_bad_arrays_on_the_wire(field: str, wire: object) -> None:
    good = M.RGBDFrameMsg(
        frame_index=0,
        stamp_s=0.0,
        rgb=np.zeros((1, 1, 3), np.uint8),
        depth_m=np.ones((1, 1), np.float32),
        intrinsics=M.IntrinsicsRecord(fx=1.0, fy=1.0, cx=0.0, cy=0.0, width=1, height=1),
    )
    raw = msgpack.unpackb(M.encode(good))
    raw[field] = wire
    with pytest.raises(M.DecodeError) as err:
        M.decode(msgpack.packb(raw))
    assert err.value.kind == "schema" and field in str(err.value)


def test_nested_lists_are_not_arrays_on_the_wire_but_are_in_python() -> None:
    # The encoder always writes the map form; the decoder also takes nested arrays of numbers
    # (documented as a convenience for small arrays, same checks).
    raw = msgpack.unpackb(M.encode(M.GoalMsg(position_m=[1, 2, 3])))
    raw["position_m"] = [1.0, 2.0, 3.0]
    assert M.decode(msgpack.packb(raw)).position_m.tolist() == [1.0, 2.0, 3.0]


# --------------------------------------------------------------------------------------------
# Envelope and size errors
# --------------------------------------------------------------------------------------------


def _goal_raw() -> dict:
    return msgpack.unpackb(M.encode(M.GoalMsg(position_m=[1.0, 2.0, 3.0])))


@pytest.mark.parametrize(
    ("change", "kind"),
    [
        ({"kind": "teleport"}, "envelope"),
        ({"kind": 3}, "envelope"),
        ({"kind": None}, "envelope"),
        ({"schema_version": 2}, "version"),
        ({"schema_version": 0}, "version"),
        ({"schema_version": True}, "version"),
        ({"schema_version": 1.0}, "version"),
        ({"schema_version": "1"}, "version"),
        ({"extra_field": 1}, "schema"),
        ({"position_m": None}, "schema"),
        ({"velocity_mps": "fast"}, "schema"),
    ],
)
def test_envelope_errors(change: dict, kind: str) -> None:
    raw = _goal_raw()
    raw.update(change)
    with pytest.raises(M.DecodeError) as err:
        M.decode(msgpack.packb(raw))
    assert err.value.kind == kind


@pytest.mark.parametrize(
    "payload",
    [
        msgpack.packb([1, 2, 3]),  # not a map
        msgpack.packb({"schema_version": 1}),  # no kind
        msgpack.packb({"kind": "goal"}),  # no version
        msgpack.packb({1: 2}),  # integer key
        b"\x81\xa4kind\xa2\xff\xfe",  # invalid UTF-8
        msgpack.packb(msgpack.ExtType(5, b"abc")),  # ext types are not used
        msgpack.packb(msgpack.Timestamp(1, 0)),
        M.encode(M.GoalMsg(position_m=[1, 2, 3])) + b"\x00",  # trailing bytes
        b"\x91" * 100_000,  # deep nesting
        b"\xdd\xff\xff\xff\xff",  # array header claiming 4G entries
        b"\xdf\xff\xff\xff\xff",  # map header claiming 4G entries
        b"\xc6\xff\xff\xff\xf0",  # bin header claiming 4 GB
    ],
)
def test_malformed_payloads(payload: bytes) -> None:
    with pytest.raises(M.DecodeError):
        M.decode(payload)


@pytest.mark.parametrize("value", ["abc", None, 5, [1, 2], object()])
def test_non_bytes_input(value: object) -> None:
    with pytest.raises(M.DecodeError) as err:
        M.decode(value)  # type: ignore[arg-type]
    assert err.value.kind == "type"


def test_decode_error_is_a_cans_error_and_pickles() -> None:
    assert issubclass(M.DecodeError, CansError)
    with pytest.raises(M.DecodeError) as err:
        M.decode(b"\x91")
    copy = pickle.loads(pickle.dumps(err.value))
    assert copy.kind == err.value.kind == "msgpack" and str(copy) == str(err.value)


def test_expect_restricts_the_kind() -> None:
    wire = M.encode(M.GoalMsg(position_m=[1, 2, 3]))
    assert isinstance(M.decode(wire, expect=M.GoalMsg), M.GoalMsg)
    assert isinstance(M.decode(wire, expect=(M.HealthMsg, M.GoalMsg)), M.GoalMsg)
    with pytest.raises(M.DecodeError, match="expected slam_state, got kind 'goal'") as err:
        M.decode(wire, expect=M.TOPIC_MESSAGES["slam/state"])
    assert err.value.kind == "unexpected"
    for bad in (dict, (), (M.GoalMsg, int), M.BaseMessage):
        with pytest.raises(InputError, match="expect"):
            M.decode(wire, expect=bad)  # type: ignore[arg-type]


def test_oversized_is_rejected_before_parsing() -> None:
    wire = M.encode(M.GoalMsg(position_m=[1, 2, 3]))
    assert M.decode(wire, max_bytes=len(wire)) is not None
    with pytest.raises(M.DecodeError, match="exceeds max_bytes") as err:
        M.decode(wire, max_bytes=len(wire) - 1)
    assert err.value.kind == "oversized"
    with pytest.raises(M.DecodeError, match="exceeds max_bytes"):
        M.decode(b"\xc0" * (M.DEFAULT_MAX_BYTES + 1))
    with pytest.raises(InputError, match="max_bytes"):
        M.decode(wire, max_bytes=0)


def test_array_shape_claims_are_checked_before_allocating() -> None:
    raw = _goal_raw()
    for shape in ([2**31 - 1, 2**31 - 1], [2**40], [3, 0, 2**62], [1] * 9):
        raw["position_m"] = {"dtype": "float64", "shape": shape, "data": b"\0" * 24}
        with pytest.raises(M.DecodeError) as err:
            M.decode(msgpack.packb(raw))
        assert err.value.kind == "schema"


def test_object_budget_stops_container_bombs(monkeypatch: pytest.MonkeyPatch) -> None:
    # Lists of empty lists: one object per input byte, each costing ~60 bytes of memory.
    monkeypatch.setattr(M, "MAX_OBJECTS", 10_000)  # the limit is read at every call
    inner = b"\xdd" + (4000).to_bytes(4, "big") + b"\x90" * 4000
    with pytest.raises(M.DecodeError, match="more than 10000 msgpack objects"):
        M.decode(b"\x93" + inner * 3)
    with pytest.raises(M.DecodeError, match="objects"):
        M.decode(msgpack.packb([[{}] * 100] * 100))
    assert M.decode(M.encode(M.GoalMsg(position_m=[0, 0, 0]))) is not None
    assert gc.isenabled()
    with pytest.raises(M.DecodeError):  # one list longer than MAX_CONTAINER_LEN
        M.decode(b"\xdd" + (M.MAX_CONTAINER_LEN + 1).to_bytes(4, "big") + b"\xc0" * (1 << 21))


def test_too_many_features_is_a_schema_error() -> None:
    rec = msgpack.unpackb(M.encode(M.FeaturesMsg(stamp_s=0.0, frame_index=0)))
    one = _wire_record()
    rec["features"] = [one] * (M.MAX_FEATURES + 1)
    with pytest.raises(M.DecodeError, match=f"at most {M.MAX_FEATURES} items") as err:
        M.decode(msgpack.packb(rec))
    assert err.value.kind == "schema"


def _wire_record() -> dict:
    f = M.FeatureRecord(
        kind="prism", centroid_m=[0, 0, 1], axes_m=[1, 1, 1], quat_xyzw=[0, 0, 0, 1]
    )
    return msgpack.unpackb(M.encode(M.FeaturesMsg(stamp_s=0.0, frame_index=0, features=[f])))[
        "features"
    ][0]


# --------------------------------------------------------------------------------------------
# Fuzzing
# --------------------------------------------------------------------------------------------


def _decode_or_error(data: bytes) -> None:
    """The codec's contract: a valid message or a DecodeError, nothing else."""
    try:
        msg = M.decode(data)
    except M.DecodeError as exc:
        assert isinstance(exc.kind, str) and str(exc)
        return
    assert isinstance(msg, M.BaseMessage)
    assert M.decode(M.encode(msg)) == msg


def _samples() -> list[M.BaseMessage]:
    f = Feature(
        "ellipsoid",
        np.array([0.1, -0.2, 1.5]),
        np.array([0.3, 0.2, 0.1]),
        np.array([0.0, 0.0, 0.0, 1.0]),
        means={"R": 10.0, "L": 50.0},
        sigmas={"x": 0.01},
        n_pixels=40,
    )
    return [
        M.GoalMsg(position_m=[1.0, 2.0, 3.0], velocity_mps=[0.0, 0.1, 0.0]),
        M.FeaturesMsg.from_features(2.0, 3, [f, f]),
        M.RangeQueryMsg(bounds={"x": (-1.0, 1.0), "L": (None, 80.0)}, feature_kind="prism"),
        M.HealthMsg(agent="imaging", state="running", pid=42, counters={"received": 3}),
        M.MatchesMsg(stamp_s=1.0, frame_index=2, pairs=[[0, 7]], unmatched=[1]),
        M.RGBDFrameMsg(
            frame_index=1,
            stamp_s=0.5,
            rgb=np.arange(12, dtype=np.uint8).reshape(2, 2, 3),
            depth_m=np.array([[0.0, 1.0], [2.5, 0.5]], np.float32),
            intrinsics=M.IntrinsicsRecord(
                fx=2.0, fy=2.0, cx=1.0, cy=1.0, width=2, height=2, distortion=[0.1, 0, 0, 0]
            ),
            T_world_camera_gt=np.eye(4),
        ),
        M.BufferEntryMsg(
            stamp_s=3.0,
            entries=[
                M.BufferEntry(
                    feature_id=-1,
                    kind="prism",
                    metric_names=["x", "a"],
                    values=[1.0, 0.2],
                    sigmas=[0.01, math.nan],
                )
            ],
        ),
        M.RangeReplyMsg(
            ids=[4],
            kinds=[0],
            n_obs=[3],
            metric_names=["L", "x"],
            columns=[[55.0], [0.5]],
            truncated=True,
        ),
        M.ImuMsg(samples=[[0.0, 0.1, 0.2, 0.3, 0.0, 0.0, 9.81], [0.01] + [math.nan] * 6]),
    ]


@FAST
@given(st.binary(max_size=300))
def test_fuzz_random_bytes(data: bytes) -> None:
    _decode_or_error(data)


wire_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | any_float
    | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda kids: (
        st.lists(kids, max_size=4)
        | st.dictionaries(st.text(max_size=8), kids, max_size=4)
        | st.fixed_dictionaries(
            {
                "dtype": st.sampled_from(sorted(M.WIRE_DTYPES)) | st.text(max_size=4),
                "shape": st.lists(st.integers(-1, 5), max_size=3),
                "data": st.binary(max_size=48),
            }
        )
    ),
    max_leaves=12,
)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(wire_values, st.sampled_from(sorted(M.MESSAGE_TYPES)))
def test_fuzz_random_msgpack_maps_of_known_kinds(body: object, kind: str) -> None:
    obj = dict(body) if isinstance(body, dict) else {"x": body}
    obj.update({"kind": kind, "schema_version": M.MESSAGE_TYPES[kind].VERSION})
    _decode_or_error(msgpack.packb(obj))


@settings(max_examples=80, deadline=None, derandomize=True)
@given(st.data(), wire_values)
def test_fuzz_one_field_replaced(data: st.DataObject, value: object) -> None:
    raw = msgpack.unpackb(M.encode(data.draw(st.sampled_from(_samples()))))
    field = data.draw(st.sampled_from(sorted(raw)))
    raw[field] = value
    _decode_or_error(msgpack.packb(raw))


def test_fuzz_every_truncation() -> None:
    for msg in _samples():
        wire = M.encode(msg)
        for cut in range(len(wire)):
            with pytest.raises(M.DecodeError):
                M.decode(wire[:cut])


def test_fuzz_every_bit_flip() -> None:
    for msg in _samples():
        wire = M.encode(msg)
        for i in range(len(wire)):
            for bit in (0, 3, 7):
                mutated = bytearray(wire)
                mutated[i] ^= 1 << bit
                _decode_or_error(bytes(mutated))


@FAST
@given(st.data())
def test_fuzz_mutations(data: st.DataObject) -> None:
    wire = bytearray(M.encode(data.draw(st.sampled_from(_samples()))))
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.sampled_from(["set", "insert", "delete"]))
        i = data.draw(st.integers(0, len(wire) - 1))
        if op == "set":
            wire[i] = data.draw(st.integers(0, 255))
        elif op == "insert":
            wire[i:i] = data.draw(st.binary(min_size=1, max_size=4))
        elif len(wire) > 1:
            del wire[i]
    _decode_or_error(bytes(wire))


# --------------------------------------------------------------------------------------------
# Frozen, extra="forbid", validation
# --------------------------------------------------------------------------------------------


def test_frozen_and_read_only_arrays() -> None:
    msg = M.FeaturesMsg.from_features(0.0, 0, _samples()[1].to_features())
    with pytest.raises(ValidationError):
        msg.stamp_s = 2.0  # type: ignore[misc]
    with pytest.raises(ValidationError):
        msg.features[0].kind = "prism"  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        msg.features[0].centroid_m[0] = 5.0
    decoded = M.decode(M.encode(msg))
    with pytest.raises(ValueError, match="read-only"):
        decoded.features[0].axes_m[0] = 5.0


def test_empty_lists_are_zero_rows() -> None:
    m = M.MatchesMsg(stamp_s=0.0, frame_index=0, pairs=[], unmatched=[])
    assert m.pairs.shape == (0, 2) and m.pairs.dtype == np.int64 and m.unmatched.shape == (0,)
    t = M.TrajectoryMsg(stamp_s=0.0, success=False, t_s=[], position_m=[], velocity_mps=[])
    assert t.position_m.shape == (0, 3) and M.decode(M.encode(t)) == t


def test_construction_copies_caller_arrays() -> None:
    p = np.array([1.0, 2.0, 3.0])
    msg = M.GoalMsg(position_m=p)
    p[0] = 99.0
    assert msg.position_m[0] == 1.0


@pytest.mark.parametrize("cls", sorted(M.MESSAGE_TYPES.values(), key=lambda c: c.KIND))
def test_extra_fields_are_forbidden(cls: type[M.BaseMessage]) -> None:
    with pytest.raises(ValidationError, match="Extra inputs are not permitted"):
        cls(not_a_field=1)


def _cov() -> np.ndarray:
    return np.eye(12)


_K1 = dict(fx=1.0, fy=1.0, cx=0.0, cy=0.0, width=2, height=1)


@pytest.mark.parametrize(
    ("cls", "kwargs", "match"),
    [
        (M.GoalMsg, {"position_m": [1.0, 2.0]}, "shape"),
        (M.GoalMsg, {"position_m": [1.0, 2.0, math.nan]}, "finite"),
        (M.GoalMsg, {"position_m": ["a", "b", "c"]}, "dtype"),
        (M.GoalMsg, {"position_m": [1.0, 2.0, 3.0], "schema_version": 2}, "schema_version"),
        (M.GoalMsg, {"position_m": [1.0, 2.0, 3.0], "kind": "trajectory"}, "kind"),
        (M.ImuMsg, {"samples": np.zeros((2, 6))}, "shape"),
        (M.ImuMsg, {"samples": np.array([[1.0] + [0] * 6, [0.5] + [0] * 6])}, "non-decreasing"),
        (M.ImuMsg, {"samples": np.array([[math.nan] + [0] * 6])}, "finite"),
        (M.IntrinsicsRecord, {**_K1, "fx": 0.0}, "greater than 0"),
        (M.IntrinsicsRecord, {**_K1, "distortion": [0.1, 0.2]}, "distortion"),
        (M.IntrinsicsRecord, {**_K1, "width": True}, "integer"),
        (
            M.RGBDFrameMsg,
            {
                "frame_index": 0,
                "stamp_s": 0.0,
                "rgb": np.zeros((1, 2, 3), np.uint8),
                "depth_m": np.zeros((1, 3), np.float32),
                "intrinsics": M.IntrinsicsRecord(**_K1),
            },
            "height, width",
        ),
        (
            M.RGBDFrameMsg,
            {
                "frame_index": 0,
                "stamp_s": 0.0,
                "rgb": np.zeros((1, 2, 3), np.uint8),
                "depth_m": np.zeros((1, 2), np.float32),
                "intrinsics": M.IntrinsicsRecord(**_K1),
                "T_world_camera_gt": 2 * np.eye(4),
            },
            "rotation",
        ),
        (
            M.RGBDFrameMsg,
            {
                "frame_index": -1,
                "stamp_s": math.inf,
                "rgb": np.zeros((1, 2, 3), np.float64),
                "depth_m": np.zeros((1, 2), np.uint16),
                "intrinsics": M.IntrinsicsRecord(**_K1),
            },
            "4 validation errors",
        ),
        (
            M.FeatureRecord,
            {
                "kind": "sphere",
                "centroid_m": [0, 0, 0],
                "axes_m": [1, 1, 1],
                "quat_xyzw": [0, 0, 0, 1],
            },
            "kind",
        ),
        (
            M.FeatureRecord,
            {
                "kind": "prism",
                "centroid_m": [0, 0, 0],
                "axes_m": [1, -1, 1],
                "quat_xyzw": [0, 0, 0, 1],
            },
            ">= 0",
        ),
        (
            M.FeatureRecord,
            {
                "kind": "prism",
                "centroid_m": [0, 0, 0],
                "axes_m": [1, 1, 1],
                "quat_xyzw": [0, 0, 0, 2],
            },
            "unit quaternion",
        ),
        (
            M.FeatureRecord,
            {
                "kind": "prism",
                "centroid_m": [0, 0, 0],
                "axes_m": [1, 1, 1],
                "quat_xyzw": [0, 0, 0, 1],
                "means": {"1bad name": 1.0},
            },
            "pattern",
        ),
        (M.FeaturesMsg, {"stamp_s": 0.0, "frame_index": 0, "frame": "body"}, "frame"),
        (M.MatchesMsg, {"stamp_s": 0.0, "frame_index": 0, "pairs": [[0, 1], [0, 2]]}, "twice"),
        (
            M.MatchesMsg,
            {"stamp_s": 0.0, "frame_index": 0, "pairs": [[0, 1]], "unmatched": [0]},
            "twice",
        ),
        (M.MatchesMsg, {"stamp_s": 0.0, "frame_index": 0, "pairs": [[0, -4]]}, ">= 0"),
        (M.MatchesMsg, {"stamp_s": 0.0, "frame_index": 0, "pairs": [[0.5, 1]]}, "dtype"),
        (
            M.SlamStateMsg,
            {
                "stamp_s": 0.0,
                "position_m": [0, 0, 0],
                "velocity_mps": [0, 0, 0],
                "quat_xyzw": [0, 0, 0, 1],
                "angular_rate_rps": [0, 0, 0],
                "covariance": np.eye(9),
            },
            "shape",
        ),
        (
            M.BufferEntry,
            {"feature_id": -2, "kind": "prism", "metric_names": [], "values": [], "sigmas": []},
            "greater than or equal to -1",
        ),
        (
            M.BufferEntry,
            {
                "feature_id": 3,
                "kind": "prism",
                "metric_names": ["x", "y"],
                "values": [1.0],
                "sigmas": [1.0],
            },
            "length of metric_names",
        ),
        (
            M.BufferEntry,
            {
                "feature_id": 3,
                "kind": "prism",
                "metric_names": ["x", "x"],
                "values": [1, 2],
                "sigmas": [1, 1],
            },
            "duplicates",
        ),
        (M.RangeQueryMsg, {"bounds": {"x": (2.0, 1.0)}}, "lo 2.0 > hi 1.0"),
        (M.RangeQueryMsg, {"bounds": {"x": (1.0,)}}, "at least 2"),
        (M.RangeQueryMsg, {"bounds": {"x": ("a", 1.0)}}, "valid number"),
        (M.RangeQueryMsg, {"limit": 0}, "greater than or equal to 1"),
        (M.RangeQueryMsg, {"limit": M.MAX_QUERY_LIMIT + 1}, "less than or equal"),
        (M.RangeQueryMsg, {"limit": math.nan}, "integer"),
        (M.RangeQueryMsg, {"limit": 10**30}, "less than or equal"),
        (M.RangeQueryMsg, {"feature_kind": "cube"}, "feature_kind"),
        (M.RangeReplyMsg, {"ids": [1, 2], "kinds": [1]}, "columns disagree"),
        (M.RangeReplyMsg, {"ids": [1], "kinds": [3], "n_obs": [1]}, "codes are 0"),
        (M.RangeReplyMsg, {"ids": [1], "kinds": ["prism"]}, "kinds"),
        (M.RangeReplyMsg, {"metric_names": ["x"], "columns": np.zeros((2, 0))}, "disagree"),
        (M.RangeReplyMsg, {"error": "bad", "truncated": True}, "error reply"),
        (
            M.TrajectoryMsg,
            {
                "stamp_s": 0.0,
                "success": True,
                "t_s": [0.0, 1.0],
                "position_m": np.zeros((2, 3)),
                "velocity_mps": np.zeros((3, 3)),
            },
            "like t_s",
        ),
        (
            M.TrajectoryMsg,
            {
                "stamp_s": 0.0,
                "success": 1,
                "t_s": [],
                "position_m": np.zeros((0, 3)),
                "velocity_mps": np.zeros((0, 3)),
            },
            "boolean",
        ),
        (M.HealthMsg, {"agent": "a b", "state": "running", "pid": 1}, "pattern"),
        (
            M.HealthMsg,
            {"agent": "a", "state": "running", "pid": 1, "counters": {"x": -1}},
            "greater than or equal to 0",
        ),
    ],
)
def test_validation_rejects(cls: type, kwargs: dict, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        cls(**kwargs)


def test_health_counters_take_bus_counter_names() -> None:
    msg = M.HealthMsg(
        agent="match",
        state="running",
        pid=1,
        counters={"decode:schema": 2, "slam/state.dropped": 1},
    )
    assert M.decode(M.encode(msg)) == msg


@settings(max_examples=60, deadline=None, derandomize=True)
@given(poses(), st.integers(0, 15), st.integers(-9, -3), st.sampled_from([-1.0, 1.0]))
def test_pose_check_agrees_with_check_pose(
    T: np.ndarray, entry: int, exp: int, sign: float
) -> None:
    T = T.copy()
    T.flat[entry] += sign * 10.0**exp
    try:
        check_pose(T)
        ok = True
    except InputError:
        ok = False
    kw = dict(frame_index=0, stamp_s=0.0, rgb=np.zeros((1, 1, 3), np.uint8))
    kw |= dict(depth_m=np.zeros((1, 1), np.float32), T_world_camera_gt=T)
    k = M.IntrinsicsRecord(fx=1.0, fy=1.0, cx=0.0, cy=0.0, width=1, height=1)
    try:
        M.RGBDFrameMsg(intrinsics=k, **kw)
        assert ok
    except ValidationError as exc:
        assert not ok and "T_world_camera_gt" in str(exc)


def test_numpy_scalars_are_accepted_and_converted() -> None:
    msg = M.HealthMsg(agent="x", state="up", pid=np.int64(7), counters={"received": np.int32(3)})
    assert type(msg.pid) is int and type(msg.counters["received"]) is int
    s = M.TrajectoryMsg(
        stamp_s=np.float32(1.5),
        success=True,
        t_s=[],
        position_m=np.zeros((0, 3)),
        velocity_mps=np.zeros((0, 3)),
        iterations=np.uint8(4),
    )
    assert type(s.stamp_s) is float and s.iterations == 4


def test_strings_are_not_numbers() -> None:
    with pytest.raises(ValidationError):
        M.HealthMsg(agent="x", state="up", pid="7")
    raw = _goal_raw()
    raw["kind"] = "range_query"
    del raw["position_m"], raw["velocity_mps"]
    raw["limit"] = "10"
    with pytest.raises(M.DecodeError):
        M.decode(msgpack.packb(raw))


def test_encode_refuses_non_messages() -> None:
    rec = M.FeatureRecord(
        kind="prism", centroid_m=[0, 0, 0], axes_m=[1, 1, 1], quat_xyzw=[0, 0, 0, 1]
    )
    for value in (
        None,
        {"kind": "goal"},
        rec,
        Feature("prism", np.zeros(3), np.ones(3), np.array([0, 0, 0, 1.0])),
    ):
        with pytest.raises(InputError, match="expected a message"):
            M.encode(value)  # type: ignore[arg-type]
    unchecked = M.HealthMsg.model_construct(agent="x", state="up", pid=object())
    with pytest.raises(InputError, match="cannot carry"):
        M.encode(unchecked)


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def test_rgbd_frame_conversion_both_ways() -> None:
    rng = np.random.default_rng(3)
    k = Intrinsics(
        fx=517.3,
        fy=516.5,
        cx=318.6,
        cy=255.3,
        width=8,
        height=6,
        distortion=(0.26, -0.95, -0.005, 0.002, 1.16),
    )
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    T[:3, 3] = [1.0, 2.0, 3.0]
    frame = RGBDFrame(
        index=4,
        stamp_s=1305031102.175,
        rgb=rng.integers(0, 256, (6, 8, 3), dtype=np.uint8),
        depth_m=rng.uniform(0.5, 4.0, (6, 8)).astype(np.float32),
        intrinsics=k,
        T_world_camera_gt=T,
        imu=rng.normal(size=(3, 7)),
    )
    msg = M.RGBDFrameMsg.from_frame(frame)
    back = M.decode(M.encode(msg)).to_frame(imu=M.ImuMsg(samples=np.sort(frame.imu, axis=0)))
    assert back.index == 4 and back.stamp_s == frame.stamp_s and back.intrinsics == k
    assert np.array_equal(back.rgb, frame.rgb) and np.array_equal(back.depth_m, frame.depth_m)
    assert np.array_equal(back.T_world_camera_gt, T)
    assert back.imu.shape == (3, 7)
    assert M.RGBDFrameMsg.from_frame(frame).to_frame().imu.shape == (0, 7)
    with pytest.raises(InputError, match="RGBDFrame"):
        M.RGBDFrameMsg.from_frame(msg)  # type: ignore[arg-type]


def test_feature_conversion_both_ways() -> None:
    q = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_quat()
    f = Feature(
        "prism",
        np.array([0.5, 0.25, 2.0]),
        np.array([0.1, 0.2, 0.3]),
        q,
        means={"R": 1.0, "planimetric_curvature": -0.5},
        spreads={"R": 0.5},
        sigmas={"x": 0.01, "qw": 0.02},
        n_pixels=100,
        n_invalid=7,
        label=12,
    )
    msg = M.decode(M.encode(M.FeaturesMsg.from_features(1.0, 2, [f], frame="world")))
    assert msg.frame == "world"
    (g,) = msg.to_features()
    assert g.kind == f.kind and g.means == f.means and g.spreads == f.spreads
    assert g.sigmas == f.sigmas and (g.n_pixels, g.n_invalid, g.label) == (100, 7, 12)
    for a, b in ((g.centroid_m, f.centroid_m), (g.axes_m, f.axes_m), (g.quat_xyzw, f.quat_xyzw)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    with pytest.raises(InputError, match="Feature"):
        M.FeatureRecord.from_feature(msg.features[0])  # type: ignore[arg-type]


def test_range_query_helpers() -> None:
    q = M.RangeQueryMsg(bounds={"x": (-1.0, 1.0), "y": (math.nan, 2.0), "L": (10.0, None)})
    assert q.intervals() == {"x": (-1.0, 1.0), "y": (-math.inf, 2.0), "L": (10.0, math.inf)}
    q.check_metrics(["x", "y", "z", "L"])
    with pytest.raises(InputError, match="unknown metric.*L"):
        q.check_metrics(["x", "y"])


def test_range_reply_as_dicts() -> None:
    r = M.RangeReplyMsg(
        ids=[3, 8],
        kinds=[0, 1],
        n_obs=[1, 5],
        metric_names=["x", "y", "z", "L", "qw", "qx"],
        columns=[[0.0, 1.0], [0.0, 1.0], [1.0, 1.0], [math.nan, 40.0], [2.0, 0.0], [0.0, 0.0]],
        truncated=True,
    )
    back = M.decode(M.encode(r))
    d = back.as_dicts()
    assert len(r) == 2 and [e["id"] for e in d] == [3, 8]
    assert d[0]["L"] is None and d[1]["L"] == 40.0 and d[1]["n_obs"] == 5
    assert d[1]["centroid"] == [1.0, 1.0, 1.0] and d[0]["kind"] == "ellipsoid"
    assert d[1]["kind"] == "prism" and back.kind_names == ["ellipsoid", "prism"]
    # quaternions from the columns, unit length; qy, qz absent: 0; a zero quaternion: NaN
    assert d[0]["quat_xyzw"] == [0.0, 0.0, 0.0, 1.0] and all(map(math.isnan, d[1]["quat_xyzw"]))
    assert all(map(math.isnan, d[0]["axes"]))  # no a b c columns
    assert np.array_equal(back.column("L"), r.columns[3], equal_nan=True)
    assert back.values.shape == (2, 6) and back.values[1, 3] == 40.0
    with pytest.raises(InputError, match="no metric 'R'; it has x, y"):
        back.column("R")
    bare = M.RangeReplyMsg(ids=[1], kinds=[1], n_obs=[2])
    assert bare.values.shape == (1, 0) and M.decode(M.encode(bare)) == bare
    fail = M.RangeReplyMsg.failure("unknown metric q")
    assert M.decode(M.encode(fail)).error == "unknown metric q" and len(fail) == 0


def test_query_messages_carry_their_own_version_and_refuse_others() -> None:
    """Version 2 of the range query and reply (the columnar reply); other kinds stay at 1."""
    assert M.RangeQueryMsg.VERSION == M.RangeReplyMsg.VERSION == M.QUERY_SCHEMA_VERSION == 2
    assert M.GoalMsg.VERSION == M.SCHEMA_VERSION == 1
    assert M.RangeQueryMsg().schema_version == 2
    for kind in ("range_query", "range_reply"):
        for version, words in ((1, "schema_version 1 is not supported"), (None, "no schema_")):
            obj = {"kind": kind, "schema_version": version}
            if version is None:
                del obj["schema_version"]
            with pytest.raises(M.DecodeError) as err:
                M.decode(msgpack.packb(obj))
            assert err.value.kind == "version"
            assert words in str(err.value) and f"this build reads {kind} version 2" in str(
                err.value
            )
    with pytest.raises(ValidationError, match="schema_version 1 is not supported"):
        M.RangeQueryMsg(schema_version=1)


def test_topic_table_names_message_classes() -> None:
    assert set(M.TOPIC_MESSAGES.values()) <= set(M.MESSAGE_TYPES.values())
    assert M.TOPIC_MESSAGES["slam/state"] is M.SlamStateMsg


def test_json_dump_of_a_message() -> None:
    msg = M.GoalMsg(position_m=[1.0, 2.0, 3.0])
    assert '"position_m":[1.0,2.0,3.0]' in msg.model_dump_json()


# --------------------------------------------------------------------------------------------
# docs/wire-format.md stays in step with the schemas
# --------------------------------------------------------------------------------------------

DOC = Path(__file__).resolve().parents[3] / "docs" / "wire-format.md"


def _doc_sections() -> dict[str, str]:
    text = DOC.read_text(encoding="utf-8")
    parts = re.split(r"^### `([a-z_]+)`", text, flags=re.M)
    return {parts[i]: parts[i + 1] for i in range(1, len(parts) - 1, 2)}


def test_doc_hex_example_is_what_encode_writes() -> None:
    text = DOC.read_text(encoding="utf-8")
    block = text.split("```text\n", 1)[1].split("```", 1)[0]
    assert bytes.fromhex(block) == M.encode(M.GoalMsg(position_m=[1.0, 2.0, 0.5]))


def test_doc_lists_every_field_of_every_message() -> None:
    sections = _doc_sections()
    nested = {
        "rgbd_frame": [M.IntrinsicsRecord],
        "features": [M.FeatureRecord],
        "buffer": [M.BufferEntry],
    }
    assert set(sections) == set(M.MESSAGE_TYPES)
    for kind, cls in M.MESSAGE_TYPES.items():
        for c in [cls, *nested.get(kind, [])]:
            for name in c.model_fields:
                if name not in ("kind", "schema_version"):
                    first_cells = [
                        line.split("|")[1]
                        for line in sections[kind].splitlines()
                        if line[:1] == "|"
                    ]
                    assert any(f"`{name}`" in cell for cell in first_cells), (kind, name)
    for topic, cls in M.TOPIC_MESSAGES.items():
        assert f"| `{topic}` | `{cls.KIND}`" in DOC.read_text(encoding="utf-8") or (
            f"| `{topic}` | request `{cls.KIND}`" in DOC.read_text(encoding="utf-8")
        )


def test_module_docstring_example_runs() -> None:
    import doctest

    result = doctest.testmod(M, verbose=False)
    assert result.attempted >= 2 and result.failed == 0
