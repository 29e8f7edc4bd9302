"""Test-wide settings, applied before JAX is imported by any test module."""

from __future__ import annotations

import os

# Tests compile many small XLA programs; LLVM's optimisation passes dominate their compile time
# on a 2-core CPU while the programs themselves run in microseconds. Level 0 roughly halves the
# suite's wall time and changes no semantics. A user-set XLA_FLAGS wins.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")
# Headless rendering for highway-env (SDL's "dummy" driver gives black frames).
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
