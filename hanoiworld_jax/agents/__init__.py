"""RSSM world-model agents (device world): config, the shared agent, and HanoiWorld.

Import the modules by full path (``hanoiworld_jax.agents.config``,
``hanoiworld_jax.agents.world_model_agent``, ``hanoiworld_jax.agents.hanoiworld``); this file
imports nothing so that ``nets`` may import ``agents.config`` without an import cycle.
"""
