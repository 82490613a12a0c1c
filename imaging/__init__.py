"""cans.imaging."""

# numba's cache of an installed cans goes outside site-packages (issue 15, item 8)
import cans.config.numba_cache  # noqa: F401
