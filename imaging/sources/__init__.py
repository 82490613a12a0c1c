"""RGB-D sources: open one by its ``SRC`` string (``tum:``, ``oni:``, ``openni``, ``mat:``,
``synthetic``).

The registry (:mod:`~cans.imaging.sources.registry`) parses ``SRC`` and opens the reader;
each kind has its own module (:mod:`~cans.imaging.sources.tum`,
:mod:`~cans.imaging.sources.openni`, :mod:`~cans.imaging.sources.matfile`,
:mod:`cans.imaging.sources.synthetic`); camera files are read by
:mod:`~cans.imaging.sources.intrinsics` and depth is mapped into the colour camera by
:mod:`~cans.imaging.sources.registration`. ``docs/sources.md`` describes each kind.
"""

from cans.imaging.sources.registration import register_depth_to_color
from cans.imaging.sources.registry import SCHEMES, FrameLimit, SourceSpec, open_source, parse_src

__all__ = [
    "SCHEMES",
    "FrameLimit",
    "SourceSpec",
    "open_source",
    "parse_src",
    "register_depth_to_color",
]
