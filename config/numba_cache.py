"""Where numba keeps the compiled kernels of an *installed* cans (issue 15, item 8).

numba's ``cache=True`` writes its cache files into ``__pycache__`` beside the source when that
folder is writable: for a regular install, inside ``site-packages/cans/<package>/``. pip does
not know those files, so uninstalling (or replacing the install by an editable one) leaves the
folders ``site-packages/cans/kvdb/__pycache__`` ... behind; ``cans`` being a namespace package
(PEP 420), the import system then takes those leftover folders for the packages
``cans.kvdb`` ..., ahead of the editable install's finder, and ``from cans.kvdb import Store``
fails everywhere ("unknown location").

So for source files inside an installed copy of cans (under a ``site-packages`` or
``dist-packages`` folder) the cache goes to ``$CANS_NUMBA_CACHE_DIR``, else
``$XDG_CACHE_HOME/cans/numba`` (default ``~/.cache/cans/numba``), one subfolder per source
folder, and nothing is written into site-packages. ``NUMBA_CACHE_DIR``, when set, still wins
(numba's own rule); a source tree (an editable install, a checkout) keeps numba's default.

Importing this module is cheap: it does not import numba. If numba is already imported the
cache locator is registered at once, otherwise right after numba's import completes (a
one-shot finder on ``sys.meta_path``), in both cases before any kernel of cans is compiled:
every package of cans with kernels imports this module from its ``__init__``.
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import os
import sys
from pathlib import Path

__all__ = ["cache_root", "is_installed_copy"]


def cache_root() -> Path:
    """The folder holding the numba cache of installed copies of cans."""
    env = os.environ.get("CANS_NUMBA_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cans" / "numba"


def is_installed_copy(py_file: str) -> bool:
    """Whether ``py_file`` belongs to a copy of cans installed into a site-packages folder."""
    parts = Path(os.path.abspath(py_file)).parts
    for i, part in enumerate(parts[:-1]):
        if part in ("site-packages", "dist-packages") and parts[i + 1] == "cans":
            return True
    return False


def _install() -> None:
    from numba.core import caching

    classes = getattr(getattr(caching, "CacheImpl", None), "_locator_classes", None)
    base = getattr(caching, "UserProvidedCacheLocator", None)
    if classes is None or base is None:  # another numba layout: keep its defaults
        return
    if any(getattr(c, "_cans_locator", False) for c in classes):
        return

    class CansInstalledCacheLocator(base):
        """numba's user-provided-directory locator, for the files of an installed cans."""

        _cans_locator = True

        def __init__(self, py_func, py_file):
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            self._cache_path = str(cache_root() / self.get_suitable_cache_subpath(py_file))

        @classmethod
        def from_function(cls, py_func, py_file):
            if not is_installed_copy(py_file) or not os.path.exists(py_file):
                return None
            self = cls(py_func, py_file)
            try:
                self.ensure_cache_path()
            except OSError:  # not writable: numba's own locators decide
                return None
            return self

    # after numba's user-provided locator (NUMBA_CACHE_DIR keeps precedence), before the
    # in-tree one
    pos = 1 if classes and classes[0] is base else 0
    classes.insert(pos, CansInstalledCacheLocator)


class _AfterNumba(importlib.abc.MetaPathFinder):
    """Registers the locator once numba's own import has run (a one-shot finder)."""

    def find_spec(self, name, path=None, target=None):
        if name != "numba":
            return None
        if self in sys.meta_path:
            sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        run = spec.loader.exec_module

        def exec_module(module):
            run(module)
            _install()

        spec.loader.exec_module = exec_module
        return spec


if "numba" in sys.modules:
    _install()
elif not any(isinstance(f, _AfterNumba) for f in sys.meta_path):
    sys.meta_path.insert(0, _AfterNumba())
