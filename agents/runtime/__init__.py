"""The runtime of CANS's agents: the bus and its messages, the agent skeleton, the lockstep and
realtime runners, the supervisor, the launch manifest, the agent registry and the run folder.

Nothing here holds an algorithm: agents (:mod:`cans.agents.nodes`) call the libraries."""
