"""A deterministic counting env for collector tests (importable by spawned workers).

Every quantity is a closed-form function of the episode seed, the step index and the action,
so a test can predict each stored transition exactly:

- episode length ``episode_length(seed)`` steps (2 to 5); even seeds terminate, odd seeds are
  truncated;
- the frame encodes ``(t, seed % 256, previous action)`` in pixel ``[0, 0, :]``;
- the reward of the transition into step t after action a is ``transition_reward(seed, t, a)``.

A crash can be requested for one (seed, t): ``crash_mode="exit"`` ends the worker process
abruptly (``os._exit``), ``"raise"`` raises from ``step``. Because a restarted env begins a new
episode with a new seed, the crash happens once.
"""

from __future__ import annotations

import os
import time

import gymnasium as gym
import numpy as np


def episode_length(seed: int) -> int:
    return 2 + seed % 4


def transition_reward(seed: int, t: int, action: int) -> float:
    return float(t + 0.1 * action + 0.01 * (seed % 7))


def frame_for(seed: int, t: int, previous_action: int) -> np.ndarray:
    frame = np.zeros((64, 64, 3), np.uint8)
    frame[0, 0] = (t, seed % 256, previous_action)
    return frame


class CountingEnv(gym.Env):
    """Counting env with uint8 [64, 64, 3] observations and 5 discrete actions.

    Args:
        burn_ms: CPU time to burn per step (for throughput measurements).
        crash_seed: episode seed in which to crash (None: never).
        crash_t: step index at which to crash in that episode.
        crash_mode: "exit" (the process dies) or "raise" (step raises).
        fail_on_init: raise from the constructor (an env that cannot be built).
    """

    observation_space = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    action_space = gym.spaces.Discrete(5)

    def __init__(
        self,
        burn_ms: float = 0.0,
        crash_seed: int | None = None,
        crash_t: int = 1,
        crash_mode: str = "exit",
        fail_on_init: bool = False,
    ):
        if fail_on_init:
            raise RuntimeError("CountingEnv fail_on_init=True")
        self.burn_ms = burn_ms
        self.crash_seed = crash_seed
        self.crash_t = crash_t
        self.crash_mode = crash_mode
        self._seed = 0
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            raise ValueError("CountingEnv needs an explicit seed on every reset.")
        self._seed, self._t = int(seed), 0
        return frame_for(self._seed, 0, 0), {"seed": self._seed}

    def step(self, action):
        action = int(action)
        if self.burn_ms:
            end = time.perf_counter() + self.burn_ms / 1000.0
            while time.perf_counter() < end:
                pass
        if self._seed == self.crash_seed and self._t == self.crash_t:
            if self.crash_mode == "exit":
                os._exit(3)
            raise RuntimeError(f"CountingEnv crash on demand (seed {self._seed}, t {self._t})")
        self._t += 1
        done = self._t >= episode_length(self._seed)
        terminated = done and self._seed % 2 == 0
        truncated = done and not terminated
        reward = transition_reward(self._seed, self._t, action)
        info = {"crashed": terminated, "reward_env": reward, "reward_paper": 2.0 * reward}
        return frame_for(self._seed, self._t, action), reward, terminated, truncated, info
