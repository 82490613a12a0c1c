"""Every benchmark and harness of CANS (``cans bench NAME``): each module has
``add_arguments(parser)`` and ``main(args) -> int``. Product code never imports this package."""
