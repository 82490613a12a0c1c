"""docs/wire-format.md against real messages: the schema tables are read from the page and
every message CANS sends is checked against them (issue 15, item 9).

The page is what a client written from the docs alone follows, so each table row must name a
field the encoded message has, with the type the row gives, and no message may carry a key
the page does not list.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import msgpack
import numpy as np
import pytest

from cans.agents.nodes.query import answer_query
from cans.agents.runtime import messages as m
from cans.config import CansConfig
from cans.kvdb.store import Store

DOC = Path(__file__).resolve().parents[3] / "docs" / "wire-format.md"
_SECTION = re.compile(r"^### `([a-z_]+)`", re.M)


def _tables(text: str) -> list[list[list[str]]]:
    """The field tables (header ``| field | type | ...``) of ``text``, rows split in cells."""
    out, rows, inside = [], [], False
    for line in text.splitlines():
        if line.startswith("| field | type"):
            inside, rows = True, []
            continue
        if inside and line.startswith("|"):
            if set(line) <= set("|-: "):
                continue
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
            rows.append(cells)
            continue
        if inside:
            out.append(rows)
            inside = False
    if inside:
        out.append(rows)
    return out


def _schema(rows: list[list[str]]) -> dict[str, str]:
    """Field name -> type cell, in the table's order (``fx``, ``fy`` rows give two)."""
    out: dict[str, str] = {}
    for cells in rows:
        for name in re.findall(r"`([A-Za-z_]+)`", cells[0]):
            out[name] = cells[1].replace("\\|", "|")
    return out


def _version_note(kind: str) -> str:
    """What the page says of the version of ``kind``: its section's text before the first
    table, and the envelope's rule (the other kinds are at ``schema_version`` 1)."""
    text = DOC.read_text(encoding="utf-8")
    section = re.split(r"^### `" + kind + "`", text, flags=re.M)[1].split("| field |")[0]
    if m.MESSAGE_TYPES[kind].VERSION == 1:
        assert "`1` for every other kind" in text
        return section + " `schema_version` 1"
    return section


def doc_schemas() -> dict[str, list[dict[str, str]]]:
    """Per message kind, its field tables (the message's own first, nested records after)."""
    text = DOC.read_text(encoding="utf-8")
    marks = list(_SECTION.finditer(text))
    out = {}
    for i, mk in enumerate(marks):
        end = marks[i + 1].start() if i + 1 < len(marks) else len(text)
        out[mk.group(1)] = [_schema(t) for t in _tables(text[mk.end() : end])]
    return out


def _check_value(value, typ: str, where: str) -> None:
    """``value`` (as msgpack decoded it) is of the page's type ``typ``."""
    alts = [t.strip() for t in typ.split("|")]
    if value is None:
        assert "nil" in alts, f"{where}: nil, but the page says {typ}"
        return
    t = next(a for a in alts if a != "nil")
    if t.startswith("array<"):
        dtype = t[len("array<") : t.index(">")]
        assert isinstance(value, dict) and set(value) == {"dtype", "shape", "data"}, where
        assert value["dtype"] == dtype, f"{where}: dtype {value['dtype']}, the page says {dtype}"
        dims = t[t.index("[") + 1 : t.index("]")].split(",") if "[" in t else []
        assert len(value["shape"]) == len(dims), f"{where}: shape {value['shape']} vs {t}"
        for got, want in zip(value["shape"], dims, strict=True):
            if want.strip().isdigit():
                assert got == int(want), f"{where}: shape {value['shape']} vs {t}"
    elif t == "int":
        assert type(value) is int, f"{where}: {value!r} is not an int"
    elif t == "float":
        assert type(value) is float, f"{where}: {value!r} is not a float"
    elif t == "str":
        assert type(value) is str, f"{where}: {value!r} is not a str"
    elif t == "bool":
        assert type(value) is bool, f"{where}: {value!r} is not a bool"
    elif t.startswith("map"):
        assert isinstance(value, dict), f"{where}: {value!r} is not a map"
    elif t.startswith("list"):
        assert isinstance(value, list), f"{where}: {value!r} is not a list"
        if t.startswith("list<str>"):
            assert all(type(v) is str for v in value), where
    else:
        raise AssertionError(f"{where}: the page's type {typ!r} is not one this test knows")


def _check_record(obj: dict, schema: dict[str, str], where: str, envelope: bool) -> None:
    keys = list(obj)
    if envelope:
        assert keys[:2] == ["kind", "schema_version"], f"{where}: envelope {keys[:2]}"
        assert obj["schema_version"] == m.MESSAGE_TYPES[obj["kind"]].VERSION
        assert f"`schema_version` {m.MESSAGE_TYPES[obj['kind']].VERSION}" in _version_note(
            obj["kind"]
        ), f"{where}: the page does not give the version of {obj['kind']}"
        keys = keys[2:]
    assert keys == list(schema), f"{where}: sent {keys}, the page lists {list(schema)}"
    for k in keys:
        _check_value(obj[k], schema[k], f"{where}.{k}")


def _feature_record(kind: str = "ellipsoid") -> m.FeatureRecord:
    return m.FeatureRecord(
        kind=kind,
        centroid_m=[0.1, 0.2, 1.5],
        axes_m=[0.3, 0.2, 0.1],
        quat_xyzw=[0.0, 0.0, 0.0, 1.0],
        means={"R": 0.5, "L": 40.0},
        spreads={"R": 0.1},
        sigmas={"x": 0.01},
        n_pixels=120,
        n_invalid=3,
        label=7,
    )


def _store_with_raw_quaternions() -> Store:
    """A store whose qx..qw are averages of quaternions (as dbutil leaves them): not unit."""
    cfg = CansConfig().kvdb
    store = Store(cfg.metrics, cfg)
    names = list(store.metrics)
    rng = np.random.default_rng(3)
    n = 40
    vals = rng.uniform(-1, 1, (n, len(names)))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q2 = rng.normal(size=(n, 4))
    q2 /= np.linalg.norm(q2, axis=1, keepdims=True)
    avg = (q + q2) / 2  # the mean of two unit quaternions is shorter than 1
    for j, qn in enumerate(("qx", "qy", "qz", "qw")):
        vals[:, names.index(qn)] = avg[:, j]
    store.add(vals, None, ["ellipsoid", "prism"] * (n // 2))
    return store


def real_messages() -> list[m.BaseMessage]:
    """One message of every kind, built the way the agents build them."""
    rng = np.random.default_rng(0)
    intr = m.IntrinsicsRecord(fx=525.0, fy=525.0, cx=3.5, cy=2.5, width=8, height=6)
    frame = m.RGBDFrameMsg(
        frame_index=3,
        stamp_s=0.1,
        rgb=rng.integers(0, 255, (6, 8, 3), dtype=np.uint8),
        depth_m=np.full((6, 8), 1.5, dtype=np.float32),
        intrinsics=intr,
        T_world_camera_gt=np.eye(4),
    )
    store = _store_with_raw_quaternions()
    reply = answer_query(store, m.RangeQueryMsg(bounds={"x": [-1.0, 1.0]}, limit=1000))
    entry = m.BufferEntry(
        feature_id=-1,
        kind="prism",
        metric_names=["x", "y", "z"],
        values=np.array([0.1, 0.2, 0.3]),
        sigmas=np.array([0.01, 0.01, 0.02]),
        n_obs=2,
    )
    return [
        frame,
        m.ImuMsg(samples=np.zeros((2, 7))),
        m.FeaturesMsg(
            stamp_s=0.1,
            frame_index=3,
            features=[_feature_record(), _feature_record("prism")],
        ),
        m.MatchesMsg(
            stamp_s=0.1,
            frame_index=3,
            pairs=np.array([[0, 5]], dtype=np.int64),
            unmatched=np.array([1], dtype=np.int64),
        ),
        m.SlamStateMsg(
            stamp_s=0.1,
            position_m=np.zeros(3),
            velocity_mps=np.zeros(3),
            quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
            angular_rate_rps=np.zeros(3),
            covariance=np.eye(12),
        ),
        m.SlamCorrectionMsg(
            stamp_s=0.1,
            keyframe=3,
            position_m=np.array([0.01, 0.0, 0.0]),
            quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
            closures=1,
        ),
        m.BufferEntryMsg(stamp_s=0.1, entries=[entry]),
        m.RangeQueryMsg(bounds={"x": [-1.0, None]}, feature_kind="prism", limit=10),
        reply,
        m.GoalMsg(position_m=[1.0, 2.0, 0.5]),
        m.TrajectoryMsg(
            stamp_s=0.1,
            success=True,
            t_s=np.array([0.0, 1.0]),
            position_m=np.zeros((2, 3)),
            velocity_mps=np.zeros((2, 3)),
        ),
        m.HealthMsg(agent="query", state="running", pid=42, counters={"queries": 3}),
    ]


def test_every_message_kind_has_a_section_and_the_topic_table_is_the_code_s():
    schemas = doc_schemas()
    assert set(schemas) == set(m.MESSAGE_TYPES), sorted(set(schemas) ^ set(m.MESSAGE_TYPES))
    text = DOC.read_text(encoding="utf-8")
    rows = re.findall(r"^\| `([a-z]+/[a-z/<>]+)` \| `([a-z_]+)`", text, re.M)
    table = {t: k for t, k in rows if "<" not in t}
    assert table == {t: c.KIND for t, c in m.TOPIC_MESSAGES.items() if t != "kvdb/query"}


@pytest.mark.parametrize("msg", real_messages(), ids=lambda x: x.KIND)
def test_real_messages_follow_the_page_s_tables(msg):
    schemas = doc_schemas()[msg.KIND]
    obj = msgpack.unpackb(m.encode(msg))
    _check_record(obj, schemas[0], msg.KIND, envelope=True)
    nested = {"rgbd_frame": "intrinsics", "features": "features", "buffer": "entries"}
    if msg.KIND in nested:
        assert len(schemas) == 2, f"{msg.KIND}: expected one table of its nested records"
        items = obj[nested[msg.KIND]]
        for i, item in enumerate(items if isinstance(items, list) else [items]):
            # no envelope: no schema_version; feature items and entries have a `kind` field
            _check_record(item, schemas[1], f"{msg.KIND}.{nested[msg.KIND]}[{i}]", False)
            assert "schema_version" not in item


def test_the_page_says_which_nested_records_carry_kind():
    """The page used to say nested records have no ``kind``; feature items carry one."""
    schemas = doc_schemas()
    assert "kind" in schemas["features"][1] and "kind" in schemas["buffer"][1]
    assert "kind" not in schemas["rgbd_frame"][1]
    text = DOC.read_text(encoding="utf-8")
    assert "(no `kind`, no `schema_version`)" not in text


def test_reply_quaternions_are_as_stored_and_the_page_says_to_normalise():
    text = DOC.read_text(encoding="utf-8")
    assert "**not unit length**" in text and "normalise a row" in text
    store = _store_with_raw_quaternions()
    raw = store.get(np.arange(len(store))).values
    names = list(store.metrics)
    qcols = [names.index(n) for n in ("qx", "qy", "qz", "qw")]
    assert (np.abs(np.linalg.norm(raw[:, qcols], axis=1) - 1) > 0.01).sum() > 10  # as in a map
    reply = m.decode(m.encode(answer_query(store, m.RangeQueryMsg(limit=1000))))
    assert len(reply) == len(store)
    # the columns are the stored metrics as they are, row j = metric_names[j]
    stored = store.get(np.asarray(reply.ids)).values
    assert reply.metric_names == names and np.array_equal(reply.columns, stored.T)
    norms = np.linalg.norm(reply.quat_xyzw, axis=1)  # the Python view normalises
    assert np.allclose(norms, 1.0, atol=1e-12)
    assert np.allclose(
        reply.quat_xyzw, raw[:, qcols] / np.linalg.norm(raw[:, qcols], axis=1)[:, None]
    )
    dicts = reply.as_dicts()
    assert all(math.isclose(math.hypot(*d["quat_xyzw"]), 1.0) for d in dicts)


def _doc_client() -> str:
    """The page's client example (the python block that imports msgpack and numpy)."""
    text = DOC.read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    (code,) = [b for b in blocks if "import msgpack, numpy as np" in b]
    return code


def test_the_page_s_client_decodes_a_real_reply_exactly():
    """The client written from the page alone (its own example) against a real reply: the
    query it builds is one the agent accepts, and what it reads is the truth."""
    store = _store_with_raw_quaternions()
    code = _doc_client()
    scope: dict = {}
    exec(compile(code.split("# ... zenoh")[0], "doc", "exec"), scope)  # up to the get
    request = m.decode(scope["query"])  # the page's query is valid as it stands
    assert isinstance(request, m.RangeQueryMsg) and request.schema_version == 2
    reply_bytes = m.encode(answer_query(store, request))
    scope = {"reply_bytes": reply_bytes}
    exec(compile(code, "doc", "exec"), scope)
    names = list(store.metrics)
    vals = store.get(store.search_ranges({"x": (-1.0, 1.0), "y": (0.0, None)})).values
    want_ids = store.search_ranges({"x": (-1.0, 1.0), "y": (0.0, None)})[: request.limit]
    assert np.array_equal(scope["ids"], want_ids)
    assert np.array_equal(
        scope["centroids"], vals[: len(want_ids)][:, [names.index(c) for c in "xyz"]]
    )
    kinds_truth = [store.get(want_ids).kinds[i] for i in range(len(want_ids))]
    assert [("ellipsoid", "prism")[k] for k in scope["kinds"]] == kinds_truth
    # a reply of another version: the page's client says so
    old = msgpack.unpackb(reply_bytes)
    old["schema_version"] = 1
    with pytest.raises(RuntimeError, match="range_reply version 1; this client reads 2"):
        exec(compile(code, "doc", "exec"), {"reply_bytes": msgpack.packb(old)})


def test_the_default_robot_name_is_stated():
    from cans.config.bus import BusConfig

    text = DOC.read_text(encoding="utf-8")
    assert BusConfig().robot == "r0" and "**`r0` by default**" in text


@pytest.mark.zenoh
def test_a_malformed_request_gets_the_decoder_s_words_as_text():
    """The page's error-reply text and encoding, on a real Zenoh queryable."""
    from realtime_harness import free_port

    from cans.agents.runtime.bus import ZenohBus
    from cans.config.bus import BusConfig

    ep = f"tcp/127.0.0.1:{free_port()}"
    with (
        ZenohBus(BusConfig(mode="peer", listen=[ep]), shared_memory=False) as server,
        ZenohBus(BusConfig(mode="peer", listen=[], connect=[ep]), shared_memory=False) as client,
    ):
        server.declare_queryable("kvdb/query", lambda _k, _r: None)
        assert client.wait_for_queryable("kvdb/query", 10)
        base = {"kind": "range_query", "schema_version": 2, "feature_kind": None}
        cases = {
            msgpack.packb({**base, "bounds": {"x": [2.0, 1.0]}, "limit": 1}): (
                "malformed request (schema: ",
                "lo 2.0 > hi 1.0",
            ),
            msgpack.packb({**base, "schema_version": 1, "bounds": {}, "limit": 1}): (
                "malformed request (version: ",
                "schema_version 1 is not supported (this build reads range_query version 2",
            ),
            msgpack.packb({k: v for k, v in base.items() if k != "schema_version"}): (
                "malformed request (version: ",
                "no schema_version",
            ),
            msgpack.packb({**base, "bounds": {}, "limit": 100_001}): (
                "malformed request (schema: ",
                "limit",
            ),
        }
        texts = set()
        for raw, (start, part) in cases.items():
            (r,) = client.get_bytes("kvdb/query", raw, timeout_s=5)
            assert r.error.startswith(start) and part in r.error, r.error
            texts.add(r.error)
        assert len(texts) == len(cases)  # not one text for every malformed request
        (raw,) = list(client.session.get("cans/r0/kvdb/query", payload=b"\xc1", timeout=5))
        assert str(raw.err.encoding) == "text/plain;charset=utf-8"
    doc = DOC.read_text(encoding="utf-8")
    assert "`malformed request (<DecodeError.kind>: <message>)`" in doc
    assert "text/plain;charset=utf-8" in doc
