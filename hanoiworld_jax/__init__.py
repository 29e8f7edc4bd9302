"""hanoiworld-jax: a JEPA-based world model for driving control, in JAX/Flax.

Device code (pure, jit-compiled): ``nets``, ``vjepa2`` (model parts), ``losses``, ``agents``.
Host code (stateful): ``envs``, ``replay``, ``training``, ``evaluation``, ``cli``.
Importing this package imports neither gymnasium, highway-env nor torch.
"""

__version__ = "0.1.0"
