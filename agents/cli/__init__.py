"""The ``cans`` command line: :func:`main` (in :mod:`~cans.agents.cli.main`) and one module per
command, each with a ``register(subparsers)`` function."""

from cans.agents.cli.main import add_config_options, build_parser, config_from_args, main

__all__ = ["add_config_options", "build_parser", "config_from_args", "main"]
