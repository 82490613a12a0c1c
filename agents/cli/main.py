"""The ``cans`` command line: one parser, one error boundary.

Each sub-command lives in its own module of this package with a ``register(subparsers)`` function that
adds its parser and sets ``func``; heavy imports happen inside the command, so ``cans --help``
stays fast. A known error (:class:`~cans.config.errors.CansError`) prints one line on stderr and
exits with code 2; anything else prints a traceback and exits with code 1.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from collections.abc import Sequence

from cans.config import CansConfig, CansError, load_config

__all__ = ["add_config_options", "build_parser", "config_from_args", "main"]

#: Sub-command modules (in ``cans.agents.cli``), in the order ``cans --help`` lists them.
COMMAND_MODULES = [
    "config",
    "bench",
    "sources",
    "plan",
    "imaging",
    "study",
    "launch",
    "query",
    "subscribe",
    "run",
    "eval",
    "export_map",
    "view",
    "demo",
    "mission",
]


def add_config_options(parser: argparse.ArgumentParser) -> None:
    """Add the shared ``--config FILE`` and repeatable ``--set key=value`` options."""
    parser.add_argument("--config", metavar="FILE", help="TOML configuration file")
    parser.add_argument(
        "--set",
        dest="overrides",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        help="override one setting, e.g. --set imaging.segmentation.k=2 (repeatable)",
    )


def config_from_args(args: argparse.Namespace) -> CansConfig:
    """Build the effective configuration from ``--config`` and ``--set`` (and ``CANS_*``)."""
    return load_config(getattr(args, "config", None), getattr(args, "overrides", []))


def build_parser() -> argparse.ArgumentParser:
    """Return the ``cans`` argument parser with every sub-command registered."""
    parser = argparse.ArgumentParser(
        prog="cans",
        description="CANS: RGB-D features, a k-vector map database, UKF localisation, ASTRO planning.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"cans.agents.cli.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CansError as exc:
        print(f"cans {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cans {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception:
        traceback.print_exc()
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
