"""``cans config show|schema``: print the effective configuration or its JSON schema."""

from __future__ import annotations

import argparse

from cans.config import config_schema, config_to_toml


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``config`` command."""
    from cans.agents.cli import add_config_options

    p = sub.add_parser("config", help="show the effective configuration or its JSON schema")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = csub.add_parser("show", help="print the effective configuration as TOML")
    add_config_options(show)
    show.set_defaults(func=_show)
    schema = csub.add_parser("schema", help="print the JSON schema of the configuration")
    schema.set_defaults(func=_schema)


def _show(args: argparse.Namespace) -> int:
    from cans.agents.cli import config_from_args

    print(config_to_toml(config_from_args(args)), end="")
    return 0


def _schema(args: argparse.Namespace) -> int:
    print(config_schema())
    return 0
