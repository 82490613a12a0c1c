"""Compile a lockstep run's numba kernels before its first frame, in two processes (issue 15,
item 7: a fast first run).

numba compiles a kernel on its first call and keeps the machine code in its cache
(``cache=True``; :mod:`cans.config.numba_cache` says where), so only the first run on a machine
pays for it. A lockstep run is one process, so on its own it compiles every kernel one after the
other on one core. :func:`prewarm` spreads that over two: when the cache misses kernels
(:func:`kernels_cold`), a child process (``python -m cans.agents.runtime.prewarm``) runs the
:meth:`~cans.agents.runtime.agent.Agent.warm_up` of the slam, match and dbutil agents, which
compiles and caches their kernels, while this process runs the imaging pipeline on a synthetic
frame and renders one; the run's own first calls of the child's kernels then load them from the
cache. The realtime runtime needs none of this: its agents are processes that warm up side by
side before the sensor's first frame.

Warm-ups leave no trace in a run (the contract of ``Agent.warm_up``): the outputs of a run do
not depend on whether it prewarmed. One line on stderr says that compiling is under way and one
how long it took; nothing is printed when the cache is warm.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any

__all__ = ["CHILD_AGENTS", "SENTINELS", "kernels_cold", "prewarm", "warm_agents"]

#: One large kernel of each warm-up ("module:function"): if one of them is not in numba's
#: cache, the run is a first run (kernels a run never calls, e.g. the planner's without a goal,
#: do not count).
SENTINELS = (
    "cans.imaging._felzenszwalb:graph_weights",
    "cans.imaging._extraction_kernels:fit_ellipsoids",
    "cans.slam._odometry_kernels:refine_pose",
    "cans.slam.ukf:_sigma_kernel",
)

#: Agents whose warm-up the child process runs (the imaging agent's runs in the parent).
CHILD_AGENTS = ("slam", "match", "dbutil")


def kernels_cold(sentinels: Iterable[str] = SENTINELS) -> bool | None:
    """Whether one of the ``sentinels`` kernels has no entry in numba's cache yet.

    A kernel with an index file counts as warm even if its source changed since (numba then
    recompiles it on first use): this is a hint for :func:`prewarm`, not a guarantee. None
    when numba's cache layout is not the one this reads (another numba version).
    """
    import importlib

    try:
        for item in sentinels:
            module, _, name = item.partition(":")
            disp = getattr(importlib.import_module(module), name)
            if not os.path.exists(disp._cache._cache_file._index_path):
                return True
    except AttributeError:
        return None
    return False


def warm_agents(config: Any, names: Iterable[str]) -> None:
    """Run the ``warm_up`` of each named agent, set up as in a lockstep run but on a private
    in-process bus, an in-memory store and a throwaway run folder."""
    from cans.agents.runtime.agent import RunContext
    from cans.agents.runtime.bus import InProcessBus
    from cans.agents.runtime.registry import agent_class
    from cans.kvdb.store import Store

    with tempfile.TemporaryDirectory(prefix="cans-warm-") as tmp, InProcessBus(config.bus) as bus:
        store = Store(config.kvdb.metrics, config.kvdb)
        ctx = RunContext(config=config, out_dir=Path(tmp), store=store)
        for name in names:
            agent = agent_class(name)(bus, ctx)
            agent.setup()
            agent.warm_up()
            agent.finish()
            agent.close()


def _render_one(config: Any) -> None:
    """Render one small synthetic frame (the renderer's kernels)."""
    from cans.imaging.sources.synthetic import SyntheticSource

    with SyntheticSource(0, config, frames=1, width=160, height=120) as src:
        next(iter(src))


def prewarm(
    config: Any,
    *,
    stream: IO[str] | None = None,
    python: str = sys.executable,
    force: bool = False,
    writable_frames: bool = True,
) -> float | None:
    """Compile the kernels of a lockstep run in two processes when numba's cache misses them.

    Parameters
    ----------
    config : CansConfig
        The run's configuration (the warm-ups build their agents from it).
    stream : file, optional
        Where the two progress lines go (default ``sys.stderr``).
    python : str
        The interpreter of the child process.
    force : bool
        Prewarm even when :func:`kernels_cold` says the cache is warm (tests).
    writable_frames : bool
        The run images writable frames straight from its source (lockstep with read-ahead,
        the default), else read-only ones from bus messages: numba compiles the two apart.

    Returns
    -------
    float or None
        Seconds spent, or None when the cache was warm (nothing done).
    """
    from cans.config import CansConfig
    from cans.config.errors import InputError
    from cans.config.settings import config_to_toml

    if not isinstance(config, CansConfig):
        raise InputError(f"config: expected a CansConfig, got {type(config).__name__}")
    if not force and kernels_cold() is not True:
        return None
    out = sys.stderr if stream is None else stream
    print(
        "cans: compiling numba kernels in 2 processes (first run on this machine; they are "
        "cached for the next runs) ...",
        file=out,
        flush=True,
    )
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cans-prewarm-") as tmp:
        cfg_file = Path(tmp) / "config.toml"
        cfg_file.write_text(config_to_toml(config), encoding="utf-8")
        log = open(Path(tmp) / "child.log", "w+", encoding="utf-8")
        # a file, not a pipe: a pipe the parent does not read while it works could fill up
        # and stall the child
        child = subprocess.Popen(
            [python, "-m", "cans.agents.runtime.prewarm", ",".join(CHILD_AGENTS), str(cfg_file)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
        try:
            if writable_frames:
                from cans.imaging.pipeline import ImagingPipeline
                from cans.imaging.sources.synthetic.warmup import warm_up_frame

                ImagingPipeline(config).process(warm_up_frame())
            else:
                warm_agents(config, ["imaging"])
            _render_one(config)
            code = child.wait()
            log.seek(0)
            err = log.read()
        except BaseException:
            child.kill()
            child.wait()
            raise
        finally:
            log.close()
    if code != 0:  # the run still works: its first frame compiles what is missing
        last = err.strip().splitlines()[-1:] or ["(no message)"]
        print(f"cans: the kernel compiler process failed (exit {code}): {last[0]}", file=out)
    dt = time.perf_counter() - t0
    print(f"cans: kernels compiled in {dt:.1f} s", file=out, flush=True)
    return dt


def _main(argv: list[str]) -> int:
    """Child: ``AGENT[,AGENT...] CONFIG.toml``: warm up those agents under that configuration."""
    from cans.config import load_config

    if len(argv) != 2:
        print("usage: python -m cans.agents.runtime.prewarm AGENT[,AGENT...] CONFIG.toml",
              file=sys.stderr)  # fmt: skip
        return 2
    names = [n for n in argv[0].split(",") if n]
    warm_agents(load_config(argv[1], env={}), names)
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
