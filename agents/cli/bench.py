"""``cans bench kvdb|imaging|bus|planning|association|realtime|codec|faults|mission|areas|slam``:
benchmarks and harnesses.

Each benchmark lives in :mod:`cans.agents.bench` as a module with ``add_arguments(parser)`` and
``main(args) -> int``; those modules keep their top-level imports light (heavy ones inside
``main``) so that building the parser stays fast.
"""

from __future__ import annotations

import argparse
import importlib

#: Benchmark name -> module holding add_arguments() and main().
BENCHES = {
    "kvdb": "cans.agents.bench.kvdb",
    "imaging": "cans.agents.bench.imaging",
    "bus": "cans.agents.bench.bus",
    "realtime": "cans.agents.bench.realtime",
    "planning": "cans.agents.bench.planning",
    "association": "cans.agents.bench.association",
    "codec": "cans.agents.bench.codec",
    "faults": "cans.agents.bench.faults",
    "mission": "cans.agents.bench.mission",
    "areas": "cans.agents.bench.areas",
    "slam": "cans.agents.bench.slam",
}


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``bench`` command with one sub-command per available benchmark.

    A bench module that sets ``USES_CONFIG = True`` gets the shared ``--config`` / ``--set``
    options (``args.config``, ``args.overrides``)."""
    from cans.agents.cli import add_config_options

    p = sub.add_parser("bench", help="run a benchmark (figures as ratios against a peer)")
    bsub = p.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name, module_name in BENCHES.items():
        module = importlib.import_module(module_name)
        bp = bsub.add_parser(name, help=(module.__doc__ or name).strip().splitlines()[0])
        bp.add_argument("--json", action="store_true", help="print one JSON object on stdout")
        if getattr(module, "USES_CONFIG", False):
            add_config_options(bp)
        module.add_arguments(bp)
        bp.set_defaults(func=module.main)
