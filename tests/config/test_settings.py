"""Config layering, rejection and round trips."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from cans.config import CansConfig, ConfigError, config_schema, config_to_toml, load_config


def test_defaults_are_table_v1():
    c = load_config(env={})
    seg = c.imaging.segmentation
    assert seg.method == "graph"
    assert seg.channels == ["X", "Y", "Z", "R", "G", "B"]
    assert seg.weights == [1.0] * 6
    assert seg.sigma == 0.5 and seg.k == 1.0
    p = c.imaging.predicates
    assert (p.min_pixels, p.max_pixels, p.max_invalid_fraction) == (230, 8000, 0.25)
    assert (p.max_distance_m, p.min_distance_m) == (2.0, 0.2)
    assert (p.max_aspect_ratio, p.max_axis_m, p.min_axis_m, p.min_largest_axis_m) == (
        13.0,
        0.3,
        0.001,
        0.02,
    )
    assert c.imaging.extraction.point_exclusion == 0.25
    u = c.kvdb.uncertainty
    assert (u["x"], u["a"], u["qw"], u["R"]) == (0.1, 0.25, 2.0, 130.0)
    assert c.slam.q_position == 4.1e-8 and c.slam.r_position == 4.1e-3
    assert c.slam.q_velocity == [1.2e-3, 1.2e-3, 1.225e-6]
    assert c.bus.listen == ["tcp/127.0.0.1:7447"]


def test_layering_order(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[imaging.segmentation]\nk = 3.0\nsigma = 0.7\n[kvdb]\nzeta = 1e-6\n")
    env = {"CANS_IMAGING__SEGMENTATION__K": "4.0", "CANS_SEED": "9"}
    c = load_config(f, ["imaging.segmentation.k=5"], env=env)
    assert c.imaging.segmentation.k == 5.0  # --set wins over env and file
    assert c.seed == 9  # env over default
    assert c.imaging.segmentation.sigma == 0.7  # file over default
    assert c.kvdb.zeta == 1e-6
    c2 = load_config(f, env=env)
    assert c2.imaging.segmentation.k == 4.0  # env wins over file


def test_nested_dict_override_keeps_other_entries():
    c = load_config(overrides=["imaging.segmentation.sigmoid.X.range_L=0.9"], env={})
    assert c.imaging.segmentation.sigmoid["X"].range_L == 0.9
    assert c.imaging.segmentation.sigmoid["X"].noise == 0.12
    assert c.imaging.segmentation.sigmoid["R"].range_L == 180.0


@pytest.mark.parametrize(
    ("override", "words"),
    [
        ("imaging.segmentation.k=-1", ["imaging.segmentation.k", "-1", "greater than 0"]),
        ("imaging.bogus=1", ["imaging.bogus", "unknown key"]),
        ("nosuchsection.x=1", ["nosuchsection", "unknown key"]),
        ("imaging.segmentation.method=magic", ["imaging.segmentation.method", "magic", "graph"]),
        ("imaging.predicates.max_invalid_fraction=1.5", ["max_invalid_fraction", "1.5"]),
        ("bus.listen=['tcp/0.0.0.0:7447']", ["all interfaces"]),
    ],
)
def test_bad_overrides_are_named(override, words):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[override], env={})
    for w in words:
        assert w in str(info.value)


def test_bad_env_and_file(tmp_path):
    with pytest.raises(ConfigError, match="kvdb.FOO: unknown key"):
        load_config(env={"CANS_KVDB__FOO": "1"})
    bad = tmp_path / "bad.toml"
    bad.write_text("[kvdb]\nzeta = = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad, env={})
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml", env={})
    with pytest.raises(ConfigError, match="weights has 2 entries"):
        load_config(overrides=["imaging.segmentation.weights=[1, 2]"], env={})


def test_toml_round_trip(tmp_path):
    c = load_config(overrides=["planning.goal=[1, 2, 0.5]", "seed=4"], env={})
    f = tmp_path / "out.toml"
    f.write_text(config_to_toml(c))
    assert load_config(f, env={}) == c


def test_schema_is_json():
    schema = json.loads(config_schema())
    assert "imaging" in schema["properties"]
    assert CansConfig.model_json_schema()["title"] == "CansConfig"


def _cans(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "cans.agents.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )


def test_cli_config_show_and_rejection():
    ok = _cans("config", "show", "--set", "imaging.segmentation.k=2")
    assert ok.returncode == 0, ok.stderr
    assert "k = 2" in ok.stdout
    bad = _cans("config", "show", "--set", "imaging.segmentation.k=-2")
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "imaging.segmentation.k" in bad.stderr
    schema = _cans("config", "schema")
    assert schema.returncode == 0 and json.loads(schema.stdout)["title"] == "CansConfig"


def test_gis_metrics_of_the_store_must_be_computed_by_imaging():
    cfg = CansConfig()
    gis = list(cfg.imaging.gis_metrics)
    assert gis and all(g in cfg.kvdb.metrics for g in gis)  # the store keeps Table III.4's
    with pytest.raises(ConfigError, match="does not compute"):
        load_config(None, ["imaging.gis_metrics=[]"], env={})
    # both changed together is fine
    base = [m for m in cfg.kvdb.metrics if m not in gis]
    ok = load_config(None, ["imaging.gis_metrics=[]", f"kvdb.metrics={json.dumps(base)}"], env={})
    assert ok.kvdb.metrics == base


def test_the_metric_name_list_and_the_config_defaults_agree():
    from cans.config.metrics import GIS, STORE_DEFAULT

    cfg = CansConfig()
    assert tuple(cfg.kvdb.metrics) == STORE_DEFAULT
    assert tuple(cfg.imaging.gis_metrics) == GIS
