"""``cans bench kvdb|imaging|bus|planning|realtime``: benchmarks that report ratios against a peer.

Each benchmark lives in its package as a module with ``add_arguments(parser)`` and
``main(args) -> int``; those modules keep their top-level imports light (heavy ones inside
``main``) so that building the parser stays fast.
"""

from __future__ import annotations

import argparse
import importlib

#: Benchmark name -> module holding add_arguments() and main().
BENCHES = {
    "kvdb": "cans.kvdb.bench",
    "imaging": "cans.imaging.bench",
    "bus": "cans.agents.bench_bus",
    "realtime": "cans.agents.bench_realtime",
    "planning": "cans.planning.bench",
}


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``bench`` command with one sub-command per available benchmark.

    A bench module that sets ``USES_CONFIG = True`` gets the shared ``--config`` / ``--set``
    options (``args.config``, ``args.overrides``)."""
    from cans.agents.cli import add_config_options

    p = sub.add_parser("bench", help="run a benchmark (figures as ratios against a peer)")
    bsub = p.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name, module_name in BENCHES.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue  # that benchmark is not written yet
        bp = bsub.add_parser(name, help=(module.__doc__ or name).strip().splitlines()[0])
        bp.add_argument("--json", action="store_true", help="print one JSON object on stdout")
        if getattr(module, "USES_CONFIG", False):
            add_config_options(bp)
        module.add_arguments(bp)
        bp.set_defaults(func=module.main)
