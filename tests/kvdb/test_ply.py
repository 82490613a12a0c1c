"""The map as PLY: ellipsoid meshes on the surface, boxes at the half extents, outward and closed;
files read back (counts, ids, colours, vertices on the surface) from map.json, map.sqlite and the
``cans export-map`` command."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.agents.cli import main
from cans.config.errors import DataError, InputError
from cans.imaging.features import Feature
from cans.kvdb.export import features_from_map_json
from cans.kvdb.ply import box_mesh, ellipsoid_mesh, load_map_features, map_mesh, write_ply
from cans.kvdb.store import Store


def read_ply(path: Path) -> dict:
    """A small ASCII PLY reader independent of the writer: header elements and properties."""
    lines = path.read_text().splitlines()
    assert lines[0] == "ply" and lines[1] == "format ascii 1.0"
    elements: list[tuple[str, int, list[str]]] = []
    i = 2
    while lines[i] != "end_header":
        parts = lines[i].split()
        if parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property":
            elements[-1][2].append(parts[-1])
        i += 1
    i += 1
    out = {}
    for name, count, props in elements:
        rows = [lines[i + k].split() for k in range(count)]
        i += count
        out[name] = (props, rows)
    assert i == len(lines)
    return out


def _check_closed_and_outward(v: np.ndarray, f: np.ndarray, centre: np.ndarray) -> None:
    edges = Counter()
    for a, b, c in f:
        for e in ((a, b), (b, c), (c, a)):
            edges[e] += 1
    # every directed edge once and its reverse once: closed, consistently wound
    assert all(n == 1 for n in edges.values())
    assert all(edges[(b, a)] == 1 for a, b in edges)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    mid = v[f].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", n, mid - centre) > 0)


def test_ellipsoid_mesh_lies_on_the_surface() -> None:
    rng = np.random.default_rng(4)
    for _ in range(5):
        c = rng.uniform(-3, 3, 3)
        a = rng.uniform(0.05, 1.0, 3)
        q = Rotation.random(random_state=rng).as_quat()
        v, f = ellipsoid_mesh(c, a, q, rings=8, segments=16)
        assert v.shape == (2 + 7 * 16, 3) and f.shape == (2 * 16 * 7, 3)
        body = (v - c) @ Rotation.from_quat(q).as_matrix()  # R.T (v - c)
        np.testing.assert_allclose(((body / a) ** 2).sum(axis=1), 1.0, atol=1e-12)
        _check_closed_and_outward(v, f, c)


def test_box_mesh_corners_at_the_half_extents() -> None:
    c, h = np.array([1.0, 2.0, 0.5]), np.array([0.3, 0.2, 0.1])
    q = Rotation.from_euler("z", 30, degrees=True).as_quat()
    v, f = box_mesh(c, h, q)
    assert v.shape == (8, 3) and f.shape == (12, 3)
    body = (v - c) @ Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(np.abs(body), np.broadcast_to(h, (8, 3)), atol=1e-12)
    _check_closed_and_outward(v, f, c)


def _features() -> tuple[list[int], list[Feature]]:
    q = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_quat()
    e = Feature(
        kind="ellipsoid", centroid_m=np.array([1.0, 0.0, 0.5]), axes_m=np.array([0.3, 0.2, 0.1]),
        quat_xyzw=q, means={"R": 200.0, "G": 10.4, "B": 30.6},
    )  # fmt: skip
    p = Feature(
        kind="prism", centroid_m=np.array([0.0, 1.0, 0.2]), axes_m=np.array([0.5, 0.4, 0.01]),
        quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
    )  # fmt: skip
    return [7, 12], [e, p]


def test_written_ply_reads_back(tmp_path: Path) -> None:
    ids, feats = _features()
    out = tmp_path / "m.ply"
    assert write_ply(out, feats, ids) == (114 + 8, 224 + 12)
    ply = read_ply(out)
    vprops, vrows = ply["vertex"]
    fprops, frows = ply["face"]
    assert vprops == ["x", "y", "z", "red", "green", "blue"]
    assert fprops == ["vertex_indices", "feature_id"]
    v = np.array([[float(x) for x in r[:3]] for r in vrows])
    col = np.array([[int(x) for x in r[3:]] for r in vrows])
    assert all(r[0] == "3" for r in frows)
    f = np.array([[int(x) for x in r[1:4]] for r in frows])
    fid = np.array([int(r[4]) for r in frows])
    assert Counter(fid.tolist()) == {7: 224, 12: 12}
    assert col[0].tolist() == [200, 10, 31] and col[-1].tolist() == [160, 160, 160]
    e = feats[0]
    body = (v[:114] - e.centroid_m) @ Rotation.from_quat(e.quat_xyzw).as_matrix()
    # 6 decimals in the file: on the surface to a micrometre of the smallest axis
    np.testing.assert_allclose(((body / e.axes_m) ** 2).sum(axis=1), 1.0, atol=2e-5)
    assert f.min() == 0 and f.max() == len(v) - 1
    assert np.all(fid[f[:, 0] >= 114] == 12)


def test_map_json_and_sqlite_give_the_same_mesh(tmp_path: Path) -> None:
    from cans.kvdb.export import map_json

    rng = np.random.default_rng(1)
    metrics = ["x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw", "R", "G", "B"]
    q = Rotation.random(6, random_state=rng).as_quat()
    vals = np.column_stack(
        [rng.uniform(-2, 2, (6, 3)), rng.uniform(0.05, 0.5, (6, 3)), q, rng.uniform(0, 255, (6, 3))]
    )
    run = tmp_path / "run"
    run.mkdir()
    with Store.open(run / "map.sqlite", metrics) as s:
        s.add(vals, None, ["ellipsoid", "prism"] * 3, n_obs=np.ones(6, int))
        s.commit()
        (run / "map.json").write_text(json.dumps(map_json(s)))
    ids_s, fs = load_map_features(run)  # the folder: map.sqlite first
    ids_j, fj = load_map_features(run / "map.json")
    assert ids_s == ids_j and len(fs) == 6
    a, b = map_mesh(fs, ids_s), map_mesh(fj, ids_j)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, atol=1e-9)
    assert len(a[0]) == 3 * 114 + 3 * 8


def test_export_map_command(tmp_path: Path, capsys) -> None:
    ids, feats = _features()
    doc = {
        "features": [
            {
                "id": i,
                "kind": f.kind,
                "centroid": f.centroid_m.tolist(),
                "axes": f.axes_m.tolist(),
                "quat_xyzw": f.quat_xyzw.tolist(),
                "means": f.means,
                "n_obs": 1,
            }  # fmt: skip
            for i, f in zip(ids, feats, strict=True)
        ]
    }
    (tmp_path / "map.json").write_text(json.dumps(doc))
    out = tmp_path / "map.ply"
    assert main(["export-map", str(tmp_path), "--out", str(out)]) == 0
    assert "1 ellipsoids, 1 prisms (122 vertices, 236 triangles)" in capsys.readouterr().out
    assert len(read_ply(out)["vertex"][1]) == 122
    assert main(["export-map", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "no such map file" in capsys.readouterr().err


def test_bad_maps() -> None:
    with pytest.raises(InputError, match="feature record 0"):
        features_from_map_json({"features": [{"kind": "ellipsoid"}]})
    with pytest.raises(InputError, match="expected"):
        features_from_map_json({"nope": 1})
    with pytest.raises(DataError, match="no map.sqlite or map.json"):
        load_map_features(Path(__file__).parent)
