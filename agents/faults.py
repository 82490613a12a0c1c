"""Old entry point kept for scripts: ``python -m cans.agents.faults`` = ``cans bench faults``.

The harness lives in :mod:`cans.agents.bench.faults`."""

import sys

from cans.agents.bench.faults import cli

if __name__ == "__main__":
    sys.exit(cli())
