"""Shape and data conventions shared by host and device code (device world: no I/O).

Batches are batch-major ``[B, T, ...]`` at every boundary; time-major only inside scans.

A replayed or collected step ``t`` holds (DreamerV3 convention):

- ``frame``       ``[B, T, 64, 64, 3]`` uint8: the observation o_t (pixel agents).
- ``embed``       ``[B, T, E]`` float16 in replay, float32 on device: the frozen encoder's
                  embedding of o_t (HanoiWorld agent).
- ``action``      ``[B, T]`` int32 (discrete) or ``[B, T, A]`` float32 (continuous): the action
                  a_t chosen *after* observing o_t. On a last step it is a dummy zero.
- ``reward``      ``[B, T]`` float32: the reward r_t received on the transition that *led to*
                  o_t (0 on ``is_first`` steps).
- ``is_first``    ``[B, T]`` bool: o_t is the first observation of an episode (RSSM resets).
- ``is_last``     ``[B, T]`` bool: o_t is the last observation of an episode (terminal or
                  truncated).
- ``is_terminal`` ``[B, T]`` bool: o_t is terminal (crash or the task's own end); the continue
                  target is ``1 - is_terminal``. A time-limit truncation is last, not terminal.
"""

from __future__ import annotations

from typing import Any

Batch = dict[str, Any]
"""A pytree of arrays keyed as in the module docstring."""

STEP_KEYS = ("action", "reward", "is_first", "is_last", "is_terminal")
"""Keys every stored step carries besides its observation (``frame`` and/or ``embed``)."""
