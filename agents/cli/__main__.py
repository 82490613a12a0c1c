"""``python -m cans.agents.cli``: the ``cans`` command line."""

import sys

from cans.agents.cli.main import main

sys.exit(main())
