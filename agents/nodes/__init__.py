"""The agents: one thin module each (inputs → library calls → outputs); the registry
(:mod:`cans.agents.runtime.registry`) names them."""
