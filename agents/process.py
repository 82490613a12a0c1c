"""Old entry point kept for scripts: ``python -m cans.agents.process`` runs one agent process.

The runner lives in :mod:`cans.agents.runtime.process`."""

from cans.agents.runtime.process import exit_process, main

if __name__ == "__main__":
    exit_process(main())
