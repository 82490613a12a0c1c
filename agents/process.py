"""Old entry point kept for scripts: ``python -m cans.agents.process`` runs one agent process.

The runner lives in :mod:`cans.agents.runtime.process`."""

import sys

from cans.agents.runtime.process import main

if __name__ == "__main__":
    sys.exit(main())
