"""Flax Linen network modules (device world: pure, no I/O, PRNG keys passed explicitly).

Each module in this package is imported by its full path (e.g.
``from hanoiworld_jax.nets.jepa_head import JEPAHead``); this file deliberately exports nothing
so that adding a module never requires editing it.
"""
