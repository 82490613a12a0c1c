"""The module entry points of earlier layouts still run, and reach the same code as ``cans``."""

from __future__ import annotations

import subprocess
import sys

import pytest

from cans.agents.cli.main import build_parser


@pytest.mark.parametrize(
    ("module", "expect"),
    [
        ("cans.agents.faults", "--kill-at"),
        ("cans.agents.bench.faults", "--kill-at"),
        ("cans.agents.bench_codec", "--repeat"),
        ("cans.agents.process", "--agent"),
        ("cans.agents.runtime.process", "--agent"),
        ("cans.agents.cli", "COMMAND"),
    ],
)
def test_old_and_new_module_paths_print_their_help(module, expect):
    out = subprocess.run(
        [sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert expect in out.stdout


def test_every_harness_is_a_bench_subcommand():
    parser = build_parser()
    bench = parser._subparsers._group_actions[0].choices["bench"]
    names = set(bench._subparsers._group_actions[0].choices)
    assert {"kvdb", "imaging", "bus", "planning", "realtime", "codec", "faults"} <= names
