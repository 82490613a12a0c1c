"""Map files (map.json, map.sqlite) and the ``cans plan`` command."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest

from cans.agents.cli import main
from cans.config import DataError
from cans.planning import load_map

FEATURES = [
    {
        "id": 3,
        "kind": "ellipsoid",
        "centroid": [1.8, 0.02, 0.0],
        "axes": [0.3, 0.3, 0.3],
        "quat_xyzw": [0, 0, 0, 1],
        "n_obs": 4,
        "L": 50.0,
    },
    {
        "id": 5,
        "kind": "prism",
        "centroid": [1.0, 1.0, 0.0],
        "axes": [0.2, 0.2, 0.2],
        "quat_xyzw": [0, 0, 0.3826834, 0.9238795],
    },
    {
        "id": 7,
        "kind": "ellipsoid",
        "centroid": [1.0, -3.0, 0.0],
        "axes": [0.2, 0.1, 0.2],
        "quat_xyzw": [0, 0, 0, 0.6],  # averaged in the store: not unit
    },
]


def _write_json(path, features=FEATURES):
    path.write_text(json.dumps({"features": features, "frames": 10}))
    return path


def _write_sqlite(path, features=FEATURES, kind_as_int=False):
    con = sqlite3.connect(path)
    con.execute(
        "CREATE TABLE features (id INTEGER PRIMARY KEY, kind, x REAL, y REAL, z REAL, a REAL, "
        "b REAL, c REAL, qx REAL, qy REAL, qz REAL, qw REAL, sigma_x REAL)"
    )
    for f in features:
        kind = {"ellipsoid": 0, "prism": 1}[f["kind"]] if kind_as_int else f["kind"]
        con.execute(
            "INSERT INTO features VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (f["id"], kind, *f["centroid"], *f["axes"], *f["quat_xyzw"], 0.1),
        )
    con.commit()
    con.close()
    return path


@pytest.mark.parametrize("fmt", ["json", "sqlite", "sqlite-int"])
def test_load_map_round_trip(tmp_path, fmt):
    if fmt == "json":
        path = _write_json(tmp_path / "map.json")
    else:
        path = _write_sqlite(tmp_path / "map.sqlite", kind_as_int=fmt == "sqlite-int")
    obs = load_map(path)
    assert [o.id for o in obs] == [3, 5, 7]
    assert [o.kind for o in obs] == ["ellipsoid", "prism", "ellipsoid"]
    np.testing.assert_allclose(obs[1].center_m, [1.0, 1.0, 0.0])
    np.testing.assert_allclose(obs[2].axes_m, [0.2, 0.1, 0.2])
    np.testing.assert_allclose(obs[2].quat_xyzw, [0, 0, 0, 1])


def test_bad_maps(tmp_path):
    with pytest.raises(DataError, match="not found"):
        load_map(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(DataError, match="invalid JSON"):
        load_map(tmp_path / "bad.json")
    (tmp_path / "nofeat.json").write_text('{"x": 1}')
    with pytest.raises(DataError, match="features"):
        load_map(tmp_path / "nofeat.json")
    bad = [dict(FEATURES[0], axes=[0.1, -0.2, 0.1])]
    with pytest.raises(DataError, match=r"features\[0\].*axes"):
        load_map(_write_json(tmp_path / "neg.json", bad))
    bad = [dict(FEATURES[0], kind="cylinder")]
    with pytest.raises(DataError, match="kind"):
        load_map(_write_json(tmp_path / "kind.json", bad))
    bad = [{k: v for k, v in FEATURES[0].items() if k != "axes"}]
    with pytest.raises(DataError, match="missing"):
        load_map(_write_json(tmp_path / "miss.json", bad))
    (tmp_path / "garbage.sqlite").write_bytes(b"this is not a database" * 100)
    with pytest.raises(DataError, match="SQLite"):
        load_map(tmp_path / "garbage.sqlite")
    con = sqlite3.connect(tmp_path / "empty.sqlite")
    con.execute("CREATE TABLE other (id INTEGER)")
    con.close()
    with pytest.raises(DataError, match="features"):
        load_map(tmp_path / "empty.sqlite")


def test_cans_plan_writes_trajectory_and_plot(tmp_path, capsys):
    m = _write_json(tmp_path / "map.json")
    out, png = tmp_path / "traj.json", tmp_path / "traj.png"
    rc = main(
        [
            "plan",
            "--map",
            str(m),
            "--start",
            "0,0,0",
            "--goal",
            "3.6,0,0",
            "--samples",
            "50",
            "--out",
            str(out),
            "--plot",
            str(png),
        ]
    )
    assert rc == 0
    doc = json.loads(out.read_text())
    for key in (
        "success",
        "reason",
        "t",
        "position",
        "velocity",
        "cost",
        "clearance",
        "iterations",
        "solve_ms",
    ):
        assert key in doc
    assert doc["success"] is True and doc["clearance"] > 0
    assert len(doc["t"]) == len(doc["position"]) == len(doc["velocity"]) == 50
    np.testing.assert_allclose(doc["position"][0], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(doc["position"][-1], [3.6, 0, 0], atol=1e-9)
    assert png.stat().st_size > 10000
    assert "success" in capsys.readouterr().out


def test_cans_plan_sqlite_and_config_override(tmp_path):
    m = _write_sqlite(tmp_path / "map.sqlite")
    out = tmp_path / "traj.json"
    rc = main(
        [
            "plan",
            "--map",
            str(m),
            "--start",
            "0,0,0",
            "--goal",
            "3.6,0,0",
            "--out",
            str(out),
            "--set",
            "planning.duration_s=5",
        ]
    )
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["t"][-1] == pytest.approx(5.0) and len(doc["t"]) == 200


def test_cans_plan_errors(tmp_path, capsys):
    (tmp_path / "bad.json").write_text("[]")
    rc = main(["plan", "--map", str(tmp_path / "bad.json"), "--start", "0,0,0", "--goal", "1,0,0"])
    assert rc == 2
    assert "error" in capsys.readouterr().err
    m = _write_json(tmp_path / "map.json")
    rc = main(["plan", "--map", str(m), "--start", "1.8,0,0", "--goal", "3,0,0"])
    assert rc == 3  # planned, but the start is inside obstacle 3
    assert "inside obstacle id=3" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["plan", "--map", str(m), "--start", "0,0", "--goal", "3,0,0"])


def test_cans_plan_over_a_kvdb_store(tmp_path):
    import cans.kvdb as kvdb

    path = tmp_path / "map.sqlite"
    names = ["x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw", "L"]
    store = kvdb.Store.open(path, names)
    vals = [[*f["centroid"], *f["axes"], *f["quat_xyzw"], 50.0] for f in FEATURES]
    store.add(np.array(vals), None, [f["kind"] for f in FEATURES])
    store.commit()
    store.close()
    assert [o.kind for o in load_map(path)] == ["ellipsoid", "prism", "ellipsoid"]
    out = tmp_path / "traj.json"
    rc = main(
        ["plan", "--map", str(path), "--start", "0,0,0", "--goal", "3.6,0,0", "--out", str(out)]
    )
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["source"] == "kvdb store search"
    assert doc["success"] and doc["queries"] >= 2 and doc["obstacles_used"] == 1


def test_cans_plan_negative_coordinates(tmp_path):
    m = _write_json(tmp_path / "map.json")
    out = tmp_path / "traj.json"
    rc = main(["plan", "--map", str(m), "--start=-0.5,-0.2,0", "--goal=3.6,0,0", "--out", str(out)])
    assert rc == 0
    np.testing.assert_allclose(
        json.loads(out.read_text())["position"][0], [-0.5, -0.2, 0], atol=1e-9
    )
