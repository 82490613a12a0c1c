"""cans.agents: CANS as agents on a bus.

``runtime/`` (bus, messages, agent skeleton, lockstep and realtime runners, supervisor, run
folder), ``nodes/`` (one thin module per agent), ``cli/`` (the ``cans`` command) and ``bench/``
(benchmarks and harnesses). ``docs/architecture.md`` draws the arrows between them.
"""
