"""The hand-written fast paths of the range query and reply against the pydantic models.

``cans.agents.runtime.messages`` decodes ``range_query`` and ``range_reply`` maps with explicit checks
and builds other replies from a row table (``RangeReplyMsg.from_table``, ``failure``) without
the model. The model stays the reference: on valid, random and mutated input, a fast path must
either build the message the model builds (equal values, same types, read-only arrays) or
leave the decision (and the wording of the refusal) to the model. The tests compare whole
``decode`` outcomes with the fast paths on and off, so an error reply is the same either way.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from cans.agents.runtime import messages as M

SETTINGS = settings(
    max_examples=300,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
NAMES = ["x", "y", "z", "a", "qw", "L", "planimetric_curvature", "A" * 64]


def _columns(n: int, m: int = 3, seed: int = 0) -> list:
    """The arguments of ``RangeReplyMsg.from_table``: ids, kinds, n_obs, names, (n, m) rows."""
    rng = np.random.default_rng(seed)
    return [
        rng.integers(0, 1000, n),
        ["prism", "ellipsoid"] * (n // 2) + ["prism"] * (n % 2),
        rng.integers(0, 9, n),
        NAMES[:m],
        rng.normal(size=(n, m)),
    ]


def _model(cols: list, **more) -> M.RangeReplyMsg:
    """The reply of ``_columns`` built by the model (kinds as codes, the table transposed)."""
    ids, kinds, n_obs, names, values = cols
    codes = kinds
    if isinstance(kinds, (list, tuple)):
        codes = [M.FEATURE_KINDS.index(k) if k in M.FEATURE_KINDS else k for k in kinds]
    return M.RangeReplyMsg(
        ids=ids, kinds=codes, n_obs=n_obs, metric_names=names, columns=np.asarray(values).T, **more
    )


def reference(data: bytes):
    """``decode(data)`` with the fast paths off: the message, or the DecodeError."""
    saved, M._FAST_DECODE = M._FAST_DECODE, {}
    try:
        return M.decode(data)
    except M.DecodeError as exc:
        return exc
    finally:
        M._FAST_DECODE = saved


def fast(data: bytes):
    try:
        return M.decode(data)
    except M.DecodeError as exc:
        return exc


def assert_same_message(a: M.BaseMessage, b: M.BaseMessage) -> None:
    assert type(a) is type(b)
    assert a == b
    for name in type(a).model_fields:
        x, y = getattr(a, name), getattr(b, name)
        assert type(x) is type(y), name
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and not x.flags.writeable and x.flags.c_contiguous
        if isinstance(x, dict):
            for k in x:
                assert [type(v) for v in x[k]] == [type(v) for v in y[k]]
    assert a.model_dump_json() == b.model_dump_json()


def assert_same_outcome(data: bytes) -> object:
    want, got = reference(data), fast(data)
    if isinstance(want, M.DecodeError):
        assert isinstance(got, M.DecodeError), f"fast path accepted what the model refuses: {want}"
        assert (got.kind, str(got)) == (want.kind, str(want))
    else:
        assert not isinstance(got, M.DecodeError), got
        assert_same_message(got, want)
    return got


# --------------------------------------------------------------------------------------------
# valid messages, and mutations of their wire maps
# --------------------------------------------------------------------------------------------

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@st.composite
def queries(draw: st.DrawFn) -> M.RangeQueryMsg:
    bounds = {}
    for name in draw(st.lists(st.sampled_from(NAMES), max_size=4, unique=True)):
        lo = draw(st.none() | floats)
        hi = draw(st.none() | floats)
        if lo is not None and hi is not None and lo > hi:
            lo, hi = hi, lo
        bounds[name] = [lo, hi]
    return M.RangeQueryMsg(
        bounds=bounds,
        feature_kind=draw(st.sampled_from([None, "ellipsoid", "prism"])),
        limit=draw(st.sampled_from([1, 7, 1000, M.MAX_QUERY_LIMIT])),
    )


@st.composite
def replies(draw: st.DrawFn) -> M.RangeReplyMsg:
    if draw(st.booleans()) and draw(st.booleans()):
        return M.RangeReplyMsg.failure(draw(st.text(max_size=20)))
    n = draw(st.integers(0, 6))
    names = draw(st.lists(st.sampled_from(NAMES), max_size=4, unique=True))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))

    def real(*shape):
        a = rng.normal(size=shape)
        a[rng.random(shape) < 0.1] = np.nan
        return a

    return M.RangeReplyMsg(
        ids=rng.integers(0, 2**62, n),
        kinds=np.array([draw(st.sampled_from([0, 1])) for _ in range(n)], np.uint8),
        n_obs=rng.integers(0, 50, n),
        metric_names=names,
        columns=real(len(names), n),
        truncated=draw(st.booleans()),
    )


scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | floats
    | st.text(max_size=6)
    | st.binary(max_size=16)
)
wire_values = st.recursive(
    scalars,
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3),
    max_leaves=6,
)
#: Values one step away from valid ones, to hit the boundaries of each check.
near_misses = st.sampled_from(
    [
        -1,
        0,
        1,
        2,
        3,
        True,
        False,
        1.0,
        math.nan,
        math.inf,
        -math.inf,
        M.MAX_QUERY_LIMIT,
        M.MAX_QUERY_LIMIT + 1,
        2**63,
        "",
        "x",
        "x\n",
        "1x",
        "A" * 65,
        "prism",
        "cube",
        "int32",
        "int64",
        "float32",
        "float64",
        b"prism",
        b"\x00" * 8,
        b"\xff" * 8,
        b"\x00" * 24,
        [],
        [None, None],
        [1.0, 0.0],
        [0.0, 1],
        [0.0],
        {},
        None,
    ]
)


def _paths(obj: object, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*prefix, i))
    return out


def _mutate(obj: dict, data: st.DataObject) -> dict:
    """Replace, delete or add one value anywhere in a wire map (never ``kind`` itself)."""
    obj = msgpack.unpackb(msgpack.packb(obj, use_bin_type=True), strict_map_key=False)
    paths = [p for p in _paths(obj) if p and p[0] not in ("kind", "schema_version")]
    path = data.draw(st.sampled_from(paths))
    parent = obj
    for k in path[:-1]:
        parent = parent[k]
    op = data.draw(st.sampled_from(["replace", "near", "delete", "add"]))
    if op == "delete" and isinstance(parent, dict):
        del parent[path[-1]]
    elif op == "add" and isinstance(parent, dict):
        parent[data.draw(st.sampled_from(["extra", "dtype", "x", "limit", "ids"]))] = data.draw(
            near_misses
        )
    elif op == "near":
        parent[path[-1]] = data.draw(near_misses)
    else:
        parent[path[-1]] = data.draw(wire_values)
    return obj


@SETTINGS
@given(q=queries())
def test_valid_queries_take_the_fast_path_and_equal_the_model(q) -> None:
    data = M.encode(q)
    assert M._fast_range_query(msgpack.unpackb(data)) is not None
    assert_same_message(assert_same_outcome(data), q)


@SETTINGS
@given(r=replies())
def test_valid_replies_take_the_fast_path_and_equal_the_model(r) -> None:
    data = M.encode(r)
    assert M._fast_range_reply(msgpack.unpackb(data)) is not None
    assert_same_message(assert_same_outcome(data), r)


@SETTINGS
@given(q=queries(), data=st.data())
def test_mutated_queries_decode_as_the_model_decides(q, data) -> None:
    obj = _mutate(msgpack.unpackb(M.encode(q)), data)
    assert_same_outcome(msgpack.packb(obj, use_bin_type=True))


@SETTINGS
@given(r=replies(), data=st.data())
def test_mutated_replies_decode_as_the_model_decides(r, data) -> None:
    obj = _mutate(msgpack.unpackb(M.encode(r)), data)
    assert_same_outcome(msgpack.packb(obj, use_bin_type=True))


@settings(max_examples=200, deadline=None, derandomize=True)
@given(body=st.dictionaries(st.sampled_from(sorted(M._REPLY_KEYS | M._QUERY_KEYS)), wire_values))
def test_random_maps_decode_as_the_model_decides(body) -> None:
    for kind in ("range_query", "range_reply"):
        obj = {**body, "kind": kind, "schema_version": M.QUERY_SCHEMA_VERSION}
        assert_same_outcome(msgpack.packb(obj, use_bin_type=True))


def _q(**change) -> bytes:
    base = {"kind": "range_query", "schema_version": 2, "bounds": {}, "feature_kind": None}
    return msgpack.packb({**base, "limit": 10, **change}, use_bin_type=True)


@pytest.mark.parametrize(
    ("payload", "accepted"),
    [
        (_q(bounds={"x": [-1.0, 1.0]}), True),
        (_q(bounds={"x": [math.nan, 1.0], "y": [None, math.inf]}), True),
        (_q(bounds={"x": [2.0, 1.0]}), False),  # lo > hi
        (_q(bounds={"x": [0, 1]}), True),  # integers: accepted (by the model)
        (_q(bounds={"x": [1.0]}), False),
        (_q(bounds={"x\n": [0.0, 1.0]}), False),
        (_q(bounds={"A" * 65: [0.0, 1.0]}), False),
        (_q(bounds={f"m{i}": [0.0, 1.0] for i in range(65)}), False),
        (_q(limit=0), False),
        (_q(limit=M.MAX_QUERY_LIMIT + 1), False),
        (_q(limit=2**64 - 1), False),
        (_q(limit=True), False),
        (_q(limit=10.0), False),
        (_q(feature_kind="cube"), False),
        (_q(extra=1), False),
        (_q(bounds=None), False),
    ],
)
def test_bad_queries_get_the_model_error(payload, accepted) -> None:
    got = assert_same_outcome(payload)
    assert isinstance(got, M.RangeQueryMsg) == accepted
    if not accepted:
        assert got.kind == "schema"


def _r(n: int = 2, **change) -> bytes:
    obj = msgpack.unpackb(M.encode(M.RangeReplyMsg.from_table(*_columns(n))))
    for key, value in change.items():
        if isinstance(value, dict) and isinstance(obj.get(key), dict):
            obj[key] = {**obj[key], **value}
        else:
            obj[key] = value
    return msgpack.packb(obj, use_bin_type=True)


def _i64(*values: int) -> bytes:
    return np.array(values, "<i8").tobytes()


@pytest.mark.parametrize(
    ("payload", "accepted"),
    [
        (_r(), True),
        (_r(0), True),
        (_r(ids={"data": _i64(1, -1)}), False),
        (_r(n_obs={"data": _i64(-5, 1)}), False),
        (_r(n_obs={"data": _i64(2**62, 1)}), True),
        (_r(0, error="bad", truncated=True), False),
        (_r(error="bad"), False),  # an error reply with features
        (_r(0, error="e" * 4097), False),
        (_r(0, error="e" * 4096), True),
        (_r(truncated=1), False),
        (_r(kinds={"data": b"\x01\x03"}), False),  # code 3: no such kind
        (_r(kinds={"data": b"\x01"}), False),
        (_r(kinds=["prism", "ellipsoid"]), False),  # names: version 1's form
        (_r(kinds={"dtype": "int64", "data": _i64(0, 1)}), False),  # lossy: refused
        (_r(metric_names=["x", "x", "y"]), False),
        (_r(metric_names=["x", "y", "x\n"]), False),
        (_r(metric_names=["x", "y"]), False),
        (_r(ids={"dtype": "int32", "data": np.array([1, 2], "<i4").tobytes()}), True),  # widened
        (_r(columns={"shape": [2, 3]}), False),  # rows, not columns
        (_r(columns={"data": b"\x00" * 47}), False),
        (_r(columns={"dtype": "float32", "data": b"\x00" * 24}), True),  # widened
        (_r(columns={"extra": 1}), False),
        (_r(values=None), False),  # version 1's field
        (_r(extra=None), False),
    ],
)
def test_bad_replies_get_the_model_error(payload, accepted) -> None:
    got = assert_same_outcome(payload)
    assert isinstance(got, M.RangeReplyMsg) == accepted
    if not accepted:
        assert got.kind == "schema"


def test_truncated_payloads_decode_as_the_model_decides() -> None:
    data = M.encode(M.RangeReplyMsg.from_table(*_columns(5)))
    for end in range(len(data)):
        got = assert_same_outcome(data[:end])
        assert isinstance(got, M.DecodeError)


# --------------------------------------------------------------------------------------------
# replies built from columns
# --------------------------------------------------------------------------------------------


def test_from_table_equals_the_model_and_hands_the_arrays_over() -> None:
    cols = _columns(7)
    want = _model(cols, truncated=True)
    got = M.RangeReplyMsg.from_table(*cols, truncated=True)
    assert_same_message(got, want)
    assert got.ids is cols[0] and not cols[0].flags.writeable  # not copied, now read-only
    assert np.array_equal(got.values, cols[4]) and got.kind_names == cols[1]
    codes = np.array([M.FEATURE_KINDS.index(k) for k in cols[1]], np.int8)  # the store's codes
    assert_same_message(M.RangeReplyMsg.from_table(cols[0], codes, *cols[2:], truncated=True), want)


@pytest.mark.parametrize(
    ("index", "bad", "match"),
    [
        (0, np.array([1, -2, 3, 4, 5, 6, 7]), "expected values >= 0"),
        (2, np.array([0, 0, 0, -1, 0, 0, 0]), "expected values >= 0"),
        (1, ["prism"] * 6 + ["cube"], "kinds"),
        (1, np.array([0, 1, 0, 1, 0, 1, 3], np.int8), "kinds"),
        (1, np.array([0, 1, 0, 1, 0, 1, -1], np.int8), "kinds"),
        (3, ["x", "x", "y"], "duplicates"),
        (3, ["x", "y", "bad name"], "metric_names"),
        (4, np.zeros((6, 3)), "columns disagree"),
        (4, np.zeros((7, 2)), "columns disagree"),
        (0, np.arange(7.0), "expected dtype int64"),
    ],
)
def test_from_table_refuses_like_the_model(index, bad, match) -> None:
    cols = _columns(7)
    cols[index] = bad
    with pytest.raises(ValidationError, match=match):
        _model(cols)
    with pytest.raises(ValidationError, match=match):
        M.RangeReplyMsg.from_table(*cols)


def test_from_table_converts_other_inputs_like_the_model() -> None:
    cols = _columns(4)
    cols[0] = cols[0].astype(np.int32)  # safe widening: the model converts (and copies)
    cols[4] = np.asfortranarray(cols[4]).astype(np.float32)
    cols[1] = tuple(cols[1])
    assert_same_message(M.RangeReplyMsg.from_table(*cols), _model(cols))


@pytest.mark.parametrize("text", ["unknown metric q", "", "é" * 5000])
def test_failure_equals_the_model(text) -> None:
    want = M.RangeReplyMsg(error=text[:4096] or "error")
    got = M.RangeReplyMsg.failure(text)
    assert_same_message(got, want)
    assert M.decode(M.encode(got)) == want


@pytest.mark.parametrize("cls", [M.RangeQueryMsg, M.RangeReplyMsg])
def test_trusted_messages_are_what_model_construct_builds(cls) -> None:
    # _trusted mirrors pydantic's model_construct without its per-field work: a pydantic
    # upgrade that changes what an instance holds must show here.
    sample = M.RangeQueryMsg(bounds={"x": [0.0, 1.0]}) if cls is M.RangeQueryMsg else None
    sample = sample or M.RangeReplyMsg.from_table(*_columns(3))
    fields = dict(sample.__dict__)
    a, b = M._trusted(cls, dict(fields)), cls.model_construct(**fields)
    assert cls.__pydantic_post_init__ is None
    for attr in ("__pydantic_fields_set__", "__pydantic_extra__", "__pydantic_private__"):
        assert getattr(a, attr) == getattr(b, attr), attr
    assert list(a.__dict__) == list(b.__dict__)
    assert all(a.__dict__[k] is b.__dict__[k] for k in a.__dict__)
    assert a == b and list(a.__dict__) == list(cls.model_fields)
