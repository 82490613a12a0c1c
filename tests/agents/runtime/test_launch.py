"""The launch manifest: form (config.launch), meaning (agents.manifest), ``cans launch --check``."""

from __future__ import annotations

import pytest

from cans.agents.cli import main as cli_main
from cans.agents.runtime.manifest import check_manifest, resolve_agent_class, validate_manifest
from cans.config import ConfigError, load_config
from cans.config.launch import AgentSpec, LaunchConfig, default_agents


def _launch(**agents) -> LaunchConfig:
    table = {n: s.model_dump() for n, s in default_agents().items()}
    for n, kw in agents.items():
        table[n] = {**table.get(n, {}), **kw}
    return LaunchConfig(agents=table)


def test_default_manifest_is_valid_and_names_designs_topics():
    launch = LaunchConfig()
    assert list(launch.enabled()) == [
        "sensor", "imaging", "match", "slam", "dbutil", "planner", "query",
    ]  # fmt: skip
    assert launch.agents["imaging"].inputs == ["sensor/rgbd"]
    assert launch.agents["query"].queryables == ["kvdb/query"]
    assert launch.store_writer() == "dbutil"
    rep = check_manifest(launch, import_classes=False)
    assert rep.ok, rep.errors


def test_default_manifest_matches_the_agent_classes():
    rep = check_manifest(LaunchConfig())
    assert rep.ok, rep.errors


def test_loop_closure_enables_the_loop_agent_in_realtime():
    from cans.agents.runtime.supervisor import with_loop_agent

    plain = load_config(env={})
    assert with_loop_agent(plain) is plain and not plain.launch.agents["loop"].enabled
    on = with_loop_agent(load_config(overrides=["slam.loop_closure=true"], env={}))
    assert list(on.launch.enabled()) == [
        "sensor", "imaging", "match", "slam", "loop", "dbutil", "planner", "query",
    ]  # fmt: skip
    rep = check_manifest(on.launch)  # slam/correction now has a producer; classes match
    assert rep.ok, rep.errors
    assert on.launch.stop_order.index("loop") == on.launch.stop_order.index("slam") + 1


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"ghost": {"inputs": ["sensor/rgbd"]}}, "unknown agent 'ghost'"),
        ({"imaging": {"inputs": ["sensor/depthh"]}}, "unknown topic 'sensor/depthh'"),
        ({"imaging": {"outputs": ["imaging/features", "kvdb/query"]}}, "answered by a queryable"),
        ({"query": {"queryables": ["slam/state"]}}, "not a queryable"),
        ({"sensor": {"enabled": False}}, "input 'sensor/rgbd' has no producer"),
    ],
)
def test_bad_manifests_are_reported_by_name(change, expected):
    launch = _launch(**change)
    rep = check_manifest(launch, import_classes=False)
    assert not rep.ok
    assert any(expected in e for e in rep.errors), rep.errors
    with pytest.raises(ConfigError, match="invalid launch manifest"):
        validate_manifest(launch, import_classes=False)


def test_external_inputs_need_no_producer():
    launch = _launch(planner={"inputs": ["slam/state", "planning/goal"]})
    assert "planning/goal" in launch.external_inputs
    assert check_manifest(launch, import_classes=False).ok
    no_ext = LaunchConfig(agents=launch.agents, external_inputs=[])
    rep = check_manifest(no_ext, import_classes=False)
    assert any("'planning/goal' has no producer" in e for e in rep.errors)


def test_declared_class_topics_must_cover_the_manifest():
    launch = _launch(
        echo={"agent_class": "realtime_dummies:Echo", "inputs": ["planning/goal", "slam/state"]}
    )
    rep = check_manifest(launch)
    assert any("not among the inputs Echo declares" in e for e in rep.errors), rep.errors


def test_resolve_agent_class_errors_name_the_agent():
    with pytest.raises(ConfigError, match="unknown agent 'nope'"):
        resolve_agent_class("nope", AgentSpec())
    with pytest.raises(ConfigError, match="agent 'x': cannot import 'no_such_mod'"):
        resolve_agent_class("x", AgentSpec(agent_class="no_such_mod:Cls"))
    with pytest.raises(ConfigError, match="has no class 'Missing'"):
        resolve_agent_class("x", AgentSpec(agent_class="realtime_dummies:Missing"))


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("launch.agents.imaging.restart=sometimes", "launch.agents.imaging.restart"),
        ("launch.agents.imaging.rate_hz=-1", "launch.agents.imaging.rate_hz"),
        ("launch.agents.imaging.backoff_initial_s=9", "backoff_initial_s 9.0 > backoff_max_s"),
        ("launch.agents.imaging.speed=3", "unknown key"),
        ('launch.stop_order=["sensor","ghost"]', "stop_order names agents not in the manifest"),
        ('launch.zenoh.listen=["tcp/0.0.0.0:7447"]', "unspecified address"),
        ('launch.agents.imaging.inputs=["sensor/*"]', "no wildcards"),
        ('launch.agents.query.store="write"', "more than one agent writes the store"),
        ('launch.agents.query.listen=["tcp/0.0.0.0:7448"]', "unspecified address"),
        ('launch.agents.query.listen=["7448"]', "not of the form proto/address"),
        ('launch.agents.query.listen=["tcp/127.0.0.1:7447"]', "already launch.zenoh.listen's"),
        ('launch.agents.planner.listen=["tcp/127.0.0.1:7449"]', "no queryables to answer"),
    ],
)
def test_form_errors_are_config_errors_naming_the_key(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(overrides=[override])


def test_launch_check_exit_codes(tmp_path, capsys):
    assert cli_main(["launch", "--check"]) == 0
    assert "launch manifest: valid" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text('[launch.agents.imaging]\ninputs = ["sensor/nothing"]\n')
    assert cli_main(["launch", "--check", "--config", str(bad)]) == 2
    out = capsys.readouterr().out
    assert "unknown topic 'sensor/nothing'" in out and "problems" in out
    worse = tmp_path / "worse.toml"
    worse.write_text('[launch.agents.imaging]\nrestart = "sometimes"\n')
    assert cli_main(["launch", "--check", "--config", str(worse)]) == 2
    assert "launch.agents.imaging.restart" in capsys.readouterr().err
    ghost = tmp_path / "ghost.toml"
    ghost.write_text('[launch.agents.ghost]\ninputs = ["slam/state"]\n')
    assert cli_main(["launch", "--check", "--config", str(ghost)]) == 2
    assert "unknown agent 'ghost'" in capsys.readouterr().out


def test_launch_refuses_a_run_folder_that_holds_files(tmp_path, capsys):
    # as cans run: its trajectory.tum would otherwise be appended to
    out = tmp_path / "run"
    out.mkdir()
    (out / "trajectory.tum").write_text("0 0 0 0 0 0 0 1\n")
    assert cli_main(["launch", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "already holds files" in err and "--resume" in err and "--force" in err
    assert cli_main(["launch", "--out", str(out), "--resume"]) == 2  # no map to resume from
    assert "map.sqlite" in capsys.readouterr().err
    assert (out / "trajectory.tum").read_text() == "0 0 0 0 0 0 0 1\n"  # nothing touched


def test_launch_config_round_trips_through_toml(tmp_path):
    from cans.config import config_to_toml

    cfg = load_config(
        overrides=["launch.agents.planner.rate_hz=5", "launch.agents.query.enabled=false"]
    )
    path = tmp_path / "c.toml"
    path.write_text(config_to_toml(cfg))
    again = load_config(path)
    assert again.launch == cfg.launch
    assert "query" not in again.launch.enabled()


def test_query_endpoints_are_the_enabled_query_agents_own():
    cfg = load_config()
    assert cfg.launch.query_endpoints() == ["tcp/127.0.0.1:7448"]  # the default
    assert cfg.launch.query_endpoints("planning/goal") == []
    off = load_config(overrides=["launch.agents.query.enabled=false"])
    assert off.launch.query_endpoints() == []
    none = load_config(overrides=["launch.agents.query.listen=[]"])
    assert none.launch.query_endpoints() == []


def test_launch_refuses_an_agent_endpoint_already_in_use(tmp_path, capsys):
    import socket

    from realtime_harness import free_port

    with socket.create_server(("127.0.0.1", 0)) as held:  # another run's query agent, say
        port = held.getsockname()[1]
        cfg = tmp_path / "c.toml"
        cfg.write_text(
            f'[launch.zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
            f'[launch.agents.query]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
        )
        out = tmp_path / "run"
        out.mkdir()
        (out / "trajectory.tum").write_text("0 0 0 0 0 0 0 1\n")  # an earlier run's
        for cmd in (["launch"], ["run", "--mode", "realtime", "--source", "synthetic"]):
            rc = cli_main([*cmd, "--config", str(cfg), "--out", str(out), "--force"])
            assert rc == 2, cmd
            err = capsys.readouterr().err
            assert f"launch.agents.query.listen: cannot listen on tcp/127.0.0.1:{port}" in err
            assert "listen = []" in err
            # refused before --force removed anything
            assert [p.name for p in out.iterdir()] == ["trajectory.tum"]


def test_a_realtime_mission_enables_the_mission_agent_and_its_plan_length():
    from cans.agents.runtime.supervisor import with_mission_agent
    from cans.config.mission import parse_mission

    mf = parse_mission('[mission]\nplan_duration_s = 4.5\n[[task]]\ntype = "return"\n')
    cfg = with_mission_agent(load_config(env={}), mf)
    assert cfg.launch.agents["mission"].enabled and cfg.planning.duration_s == 4.5
    rep = check_manifest(cfg.launch)
    assert rep.ok, rep.errors
