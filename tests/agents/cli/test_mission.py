"""``cans mission --check`` and ``cans run --mission`` on good and bad input."""

from __future__ import annotations

import json

from cans.agents.cli.main import main as cli_main

GOOD = """
[[task]]
type = "visit"
point_m = [1.0, 0.0, 0.0]
standoff_m = 0.3
[[task]]
type = "return"
"""


def test_check_a_good_file(tmp_path, capsys) -> None:
    f = tmp_path / "m.toml"
    f.write_text(GOOD)
    assert cli_main(["mission", "--check", str(f)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] and out["tasks"] == ["visit", "return"]


def test_check_bad_files_one_line_each(tmp_path, capsys) -> None:
    cases = {
        '[[task]]\ntype = "fly"\n': "unknown task type 'fly'",
        '[[task]]\ntype = "inspect"\nkind = "cube"\n': "kind",
        '[[task]]\ntype = "visit"\narea_class = "shiny"\n': "area_class",
        '[[task]]\ntype = "visit"\npoint_m = [0, 9, 0]\n': "outside the room",
        "[mission]\norder = 'random'\n[[task]]\ntype = 'return'\n": "order",
    }
    for text, want in cases.items():
        f = tmp_path / "bad.toml"
        f.write_text(text)
        assert cli_main(["mission", "--check", str(f)]) == 2
        err = capsys.readouterr().err
        assert want in err and err.count("\n") == 1, err
    assert cli_main(["mission", "--check", str(tmp_path / "missing.toml")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_check_against_a_map(tmp_path, capsys) -> None:
    f = tmp_path / "m.toml"
    f.write_text('[[task]]\ntype = "visit"\npoint_m = [1.0, 0.0, 0.0]\n')
    m = tmp_path / "map.json"
    feat = {"id": 1, "kind": "ellipsoid", "centroid": [1.0, 0.0, 0.0], "axes": [0.3, 0.3, 0.3],
            "quat_xyzw": [0, 0, 0, 1], "n_obs": 4}  # fmt: skip
    m.write_text(json.dumps({"features": [feat]}))
    assert cli_main(["mission", "--check", str(f), "--map", str(m)]) == 1
    out = json.loads(capsys.readouterr().out)
    assert not out["ok"] and "obstacle" in out["problems"][0]


def test_run_with_a_bad_mission_leaves_the_folder_alone(tmp_path, capsys) -> None:
    f = tmp_path / "bad.toml"
    f.write_text('[[task]]\ntype = "fly"\n')
    out = tmp_path / "run"
    rc = cli_main(["run", "--source", "synthetic:0", "--out", str(out), "--mission", str(f)])
    assert rc == 2 and not out.exists()
    assert "unknown task type" in capsys.readouterr().err
    rc = cli_main(["run", "--source", "synthetic:0", "--out", str(out), "--mission", str(f),
                   "--mode", "realtime"])  # fmt: skip
    assert rc == 2 and not out.exists()  # realtime checks the file before DIR is touched too
    assert "unknown task type" in capsys.readouterr().err


def test_demo_mission_writes_the_top_view(tmp_path, capsys) -> None:
    f = tmp_path / "m.toml"
    f.write_text('[active]\nduration_s = 1.0\n[[task]]\ntype = "visit"\npoint_m = [0.5, 0, 0]\n')
    out = tmp_path / "demo"
    rc = cli_main(["demo", "--mission", str(f), "--out", str(out),
                   "--set", "imaging.sources.synthetic.rate_hz=10"])  # fmt: skip
    assert rc == 0
    res = json.loads((out / "mission_demo.json").read_text())
    assert res["frames"] == 10 and res["collisions"] == 0
    assert (out / "mission_topview.png").stat().st_size > 10_000


def test_run_synthetic_with_a_mission(tmp_path, capsys) -> None:
    f = tmp_path / "m.toml"
    f.write_text('[active]\nduration_s = 0.5\n[[task]]\ntype = "return"\n')
    out = tmp_path / "run"
    rc = cli_main(["run", "--source", "synthetic:1", "--out", str(out), "--mission", str(f),
                   "--set", "imaging.sources.synthetic.rate_hz=10"])  # fmt: skip
    assert rc == 0
    brief = json.loads(capsys.readouterr().out)
    assert brief["frames"] == 5 and brief["active"]["collisions"] == 0
    assert brief["mission"]["state"] in ("running", "done")
    s = json.loads((out / "summary.json").read_text())
    assert s["read_ahead"] == 0 and "mission" in s and "active" in s
