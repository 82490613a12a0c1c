"""Smoke tests of the ``cans`` command line: every command's ``--help``, ``cans run`` on every
sample source (a few frames each), ``cans eval`` of those runs against their ground truth (and
its refusal where there is none), and ``cans demo`` on a few frames.

The runs, evaluations and the demo run as their own processes (``python -m cans.agents.cli``),
as a user runs them; ``--help`` of each command and the variants of an error message go through
:func:`cans.agents.cli.main` in this process (the same parser and error boundary, without a
second of interpreter start-up each).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cans.agents.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[3]
RUN_FILES = ("trajectory.tum", "map.sqlite", "map.json", "timing.csv", "summary.json")
EVAL_KEYS = {
    "ate_max_m",
    "ate_mean_m",
    "ate_rmse_m",
    "duration_s",
    "pairs",
    "rotation_rmse_deg",
    "rpe_delta_frames",
    "rpe_rot_rmse_deg",
    "rpe_trans_rmse_m",
}
PNG = b"\x89PNG\r\n\x1a\n"


def cans(*args: str, timeout: float = 180, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``cans ARGS`` in a child process from the project root (``env``: extra variables)."""
    return subprocess.run(
        [sys.executable, "-m", "cans.agents.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env=None if env is None else {**os.environ, **env},
    )


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


COMMANDS = sorted(_subcommands(build_parser()))


# -- --help ---------------------------------------------------------------------------------


def test_top_level_help_lists_every_command():
    r = cans("--help", timeout=60)
    assert r.returncode == 0, r.stderr
    for name in COMMANDS:
        assert name in r.stdout


def _main(capsys, *args) -> tuple[int, str, str]:
    """``cans ARGS`` in this process: (exit code, stdout, stderr)."""
    try:
        code = main([str(a) for a in args])
    except SystemExit as exc:  # argparse: --help and usage errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("command", COMMANDS)
def test_help_of_each_command(command, capsys):
    code, out, _ = _main(capsys, command, "--help")
    assert code == 0
    assert out.startswith(f"usage: cans {command}")
    # and the second level (cans config show, cans bench kvdb, ...)
    for sub in _subcommands(_subcommands(build_parser())[command]):
        code, out, _ = _main(capsys, command, sub, "--help")
        assert code == 0, (command, sub)
        assert out.startswith(f"usage: cans {command} {sub}")


def test_some_commands_have_sub_commands():
    nested = [sub for p in _subcommands(build_parser()).values() for sub in _subcommands(p)]
    assert len(nested) >= 4, nested


# -- cans run on every sample source, then cans eval -------------------------------------------

#: name -> (SRC, frames, --gt or None when the source has no ground truth)
SOURCES = {
    "tum_fr1_rpy": ("tum:{d}/tum_fr1_rpy", 3, "{d}/tum_fr1_rpy/groundtruth.txt"),
    "tum_fr1_desk": ("tum:{d}/tum_fr1_desk", 3, "tum:{d}/tum_fr1_desk"),
    "tum_fr3_cabinet_keyframes": (
        "tum:{d}/tum_fr3_cabinet_keyframes",
        3,
        "{d}/tum_fr3_cabinet_keyframes",
    ),
    "oni": ("oni:{d}/openni_oni_kinect/test.oni", 3, None),
    "synthetic": ("synthetic", 2, "synthetic"),
}


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_run_and_eval_on_each_sample_source(name, tmp_path, capsys):
    # one test per source (not a shared fixture), so that parallel workers never run it twice
    run = _cli_run(name, tmp_path)
    _check_run_folder(run)
    _check_eval(run, tmp_path, capsys)


def _cli_run(name, tmp_path):
    """``cans run`` of one sample source: (name, frames, gt, run folder, completed process)."""
    data = ROOT.parent / "shared" / "data"
    src, frames, gt = SOURCES[name]
    if "{d}" in src and not data.is_dir():
        pytest.skip(f"shared data folder {data} is absent")
    out = tmp_path / name
    extra = ["--dump-features"] if name == "synthetic" else []
    r = cans("run", "--source", src.format(d=data), "--out", out, "--frames", frames, *extra)
    return name, frames, None if gt is None else gt.format(d=data), out, r


def _check_run_folder(run):
    name, frames, _, out, r = run
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    brief = json.loads(r.stdout)
    assert brief["frames"] == frames
    for f in RUN_FILES:
        assert (out / f).is_file(), f
    lines = (out / "trajectory.tum").read_text().splitlines()
    assert len(lines) == frames
    assert all(
        len(ln.split()) == 8 and all(math.isfinite(float(v)) for v in ln.split()) for ln in lines
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == frames and summary["mode"] == "lockstep"
    assert summary["features"]["map_total"] == len(
        json.loads((out / "map.json").read_text())["features"]
    )
    assert (out / "timing.csv").read_text().count(",total,") == frames
    if name == "synthetic":
        assert len((out / "features.jsonl").read_text().splitlines()) == frames
    else:
        assert not (out / "features.jsonl").exists()


def _check_eval(run, tmp_path, capsys):
    name, frames, gt, out, r = run
    assert r.returncode == 0, r.stderr
    if gt is None:
        # an OpenNI recording has no ground truth: refused, as a source or as a file
        src = SOURCES[name][0].format(d=ROOT.parent / "shared" / "data")
        e = cans("eval", "--gt", src, "--est", out / "trajectory.tum", timeout=60)
        assert e.returncode == 2
        assert e.stderr.count("\n") == 1 and "no ground truth" in e.stderr, e.stderr
        code, _, err = _main(capsys, "eval", "--gt", src.partition(":")[2], "--est", out)
        assert code == 2 and err.count("\n") == 1 and "no ground truth" in err, err
        return
    if frames < 3:
        # SE(3) alignment needs 3 poses: a clear refusal, not a traceback
        e = cans("eval", "--gt", gt, "--est", out, "--json", timeout=60)
        assert e.returncode == 2 and e.stderr.count("\n") == 1, e.stderr
        assert "need at least 3" in e.stderr
        return
    plot = tmp_path / "eval.png"
    with_plot = ("--plot", plot) if name == "tum_fr1_desk" else ()
    e = cans("eval", "--gt", gt, "--est", out / "trajectory.tum", "--json", *with_plot, timeout=90)
    assert e.returncode == 0, e.stderr
    res = json.loads(e.stdout)
    assert set(res) == EVAL_KEYS
    assert res["pairs"] == frames and res["rpe_delta_frames"] == 1
    assert all(math.isfinite(v) and v >= 0 for v in res.values())
    if with_plot:
        assert plot.read_bytes()[:8] == PNG
    if name.startswith("tum_fr1"):  # 30 Hz frames, 3 of them: a few millimetres of motion
        assert res["ate_rmse_m"] < 0.03 and res["rotation_rmse_deg"] < 3.0, res


def test_eval_prints_one_line_without_json(shared_data, tmp_path, capsys):
    gt = shared_data / "tum_fr1_rpy" / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    rows = [ln for ln in lines if ln and not ln.startswith("#")][:5]
    est = tmp_path / "est.tum"
    est.write_text("\n".join(rows) + "\n")  # the truth itself: zero error
    code, out, err = _main(capsys, "eval", "--gt", gt, "--est", est)
    assert code == 0, err
    assert out.startswith("pairs 5  ATE RMSE 0.00 cm  rotation RMSE 0.00 deg")
    assert out.count("\n") == 1


def test_eval_refuses_missing_files(tmp_path, capsys):
    est = tmp_path / "est.tum"
    est.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n")
    for gt, message in (
        (tmp_path / "none.txt", "does not exist"),
        (f"tum:{tmp_path / 'nofolder'}", "does not exist"),
        (tmp_path, "no groundtruth.txt or truth_cam_poses.txt"),
    ):
        code, _, err = _main(capsys, "eval", "--gt", gt, "--est", est)
        assert code == 2 and err.count("\n") == 1 and message in err, err
    code, _, err = _main(capsys, "eval", "--gt", est, "--est", tmp_path / "none.tum")
    assert code == 2 and err.count("\n") == 1 and "none.tum" in err, err


# -- an existing run folder -----------------------------------------------------------------


def test_run_refuses_an_existing_folder(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "trajectory.tum").write_text("0 0 0 0 0 0 0 1\n")
    r = cans("run", "--source", "synthetic", "--out", out, "--frames", 1, timeout=60)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "--resume" in r.stderr and "--force" in r.stderr
    assert r.stdout == ""
    assert (out / "trajectory.tum").read_text() == "0 0 0 0 0 0 0 1\n"  # untouched
    code, _, err = _main(
        capsys, "run", "--source", "synthetic", "--out", out, "--resume", "--force"
    )
    assert code == 2 and err.count("\n") == 1 and "exclude each other" in err, err
    code, _, err = _main(
        capsys, "run", "--source", "synthetic", "--out", tmp_path / "new", "--resume"
    )
    assert code == 2 and err.count("\n") == 1 and "does not exist" in err, err
    assert not (tmp_path / "new").exists()


# -- cans demo ------------------------------------------------------------------------------


def test_demo_writes_figures_and_summary(tmp_path):
    out = tmp_path / "demo"
    r = cans("demo", "--frames", 3, "--out", out)
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "demo.json").read_text())
    assert doc["frames"] == 3 and math.isfinite(doc["ate_rmse_cm"])
    for name in doc["figures"]:
        assert (out / name).read_bytes()[:8] == PNG, name
    assert set(doc["figures"]) >= {"demo_topview.png", "demo_states.png", "demo_timing.png"}
    for f in RUN_FILES:
        assert (out / f).is_file(), f
    # cans eval against the generator's own path agrees with the demo's evaluation
    e = cans("eval", "--gt", "synthetic:0", "--est", out, "--json", timeout=60)
    assert e.returncode == 0, e.stderr
    res = json.loads(e.stdout)
    assert res["pairs"] == 3
    assert res["ate_rmse_m"] * 100 == pytest.approx(doc["ate_rmse_cm"], abs=2e-3)
    assert res["rotation_rmse_deg"] == pytest.approx(doc["rotation_rmse_deg"], abs=2e-3)


def test_demo_laps_run_the_loop_closer(tmp_path, capsys):
    out = tmp_path / "laps"
    code, _, err = _main(capsys, "demo", "--frames", 3, "--laps", 2, "--out", out)
    assert code == 0, err
    doc = json.loads((out / "demo.json").read_text())
    assert doc["frames"] == 6 and doc["loop_closures"] == 0  # too short to revisit anything
    assert math.isfinite(doc["online_ate_rmse_cm"]) and (out / "trajectory_online.tum").is_file()
    code, _, err = _main(capsys, "demo", "--laps", 0, "--out", tmp_path / "none")
    assert code == 2 and "laps" in err and not (tmp_path / "none").exists()


def test_demo_refuses_too_few_frames(tmp_path, capsys):
    code, _, err = _main(capsys, "demo", "--frames", 2, "--out", tmp_path / "demo")
    assert code == 2 and err.count("\n") == 1 and "at least 3" in err, err
    assert not (tmp_path / "demo").exists()  # refused before running anything


def test_run_with_a_bad_source_creates_nothing(tmp_path, capsys):
    for src in ("synthetic:x", "nosuch:thing", f"tum:{tmp_path / 'missing'}"):
        code, _, err = _main(capsys, "run", "--source", src, "--out", tmp_path / "run")
        assert code == 2 and err.count("\n") == 1, err
        assert not (tmp_path / "run").exists()


def test_runs_in_two_processes_give_identical_outputs(tmp_path):
    # string hashing differs between the processes: no output may depend on set or dict order
    outs = []
    for seed in ("1", "2"):
        out = tmp_path / seed
        r = cans(
            "run", "--source", "synthetic:3", "--out", out, "--frames", 2, "--dump-features",
            env={"PYTHONHASHSEED": seed},
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        outs.append(out)
    for name in ("trajectory.tum", "map.json", "features.jsonl"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name


def test_realtime_run_with_a_bad_source_leaves_the_folder(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "trajectory.tum").write_text("0 0 0 0 0 0 0 1\n")
    for src in ("synthetic:x", f"tum:{tmp_path / 'missing'}", f"oni:{tmp_path / 'x.oni'}"):
        code, _, err = _main(
            capsys, "run", "--mode", "realtime", "--source", src, "--out", out, "--force"
        )
        assert code == 2 and err.count("\n") == 1, err
        assert (out / "trajectory.tum").read_text() == "0 0 0 0 0 0 0 1\n"
