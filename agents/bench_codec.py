"""Old entry point kept for scripts: ``python -m cans.agents.bench_codec`` = ``cans bench codec``.

The benchmark lives in :mod:`cans.agents.bench.codec`."""

import argparse
import sys

from cans.agents.bench.codec import __doc__ as _doc
from cans.agents.bench.codec import add_arguments, main

if __name__ == "__main__":
    _p = argparse.ArgumentParser(prog="cans bench codec", description=_doc)
    add_arguments(_p)
    sys.exit(main(_p.parse_args()))
