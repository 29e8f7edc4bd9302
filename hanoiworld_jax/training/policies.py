"""Host policies (host): warm-up random actions, the agent's act function over N envs, and
the trained agent in the evaluation protocol (greedy, one episode at a time).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hanoiworld_jax.training.observation import Observation


class RandomPolicy:
    """Uniformly random actions for N envs (warm-up), seeded.

    ``action``: the agent's ``ActionSpec`` (n discrete actions, or a box of ``size`` dimensions
    in [-1, 1]), or a driving task's action mode "discrete" (5 meta-actions) / "continuous"
    (2-D box).
    """

    def __init__(self, action: Any, num_envs: int, seed: int) -> None:
        if isinstance(action, str):
            self.discrete, self.size = action == "discrete", 5 if action == "discrete" else 2
        else:
            self.discrete, self.size = bool(action.discrete), int(action.size)
        self.action, self.num_envs = action, num_envs
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        if self.discrete:
            return self.rng.integers(0, self.size, size=self.num_envs).astype(np.int32)
        return self.rng.uniform(-1.0, 1.0, size=(self.num_envs, self.size)).astype(np.float32)


class AgentPolicy:
    """The agent's act function as a host policy on observations ``[N, ...]`` (embeddings
    ``[N, E]`` for HanoiWorld, frames ``[N, 64, 64, 3]`` for DreamerV3, state vectors
    ``[N, D]`` float32 for the kinematics control).

    Keeps the RSSM carry between calls; row i resets when ``is_first[i]``. Keys are
    ``fold_in(root, call index)`` so a policy is reproducible given its seed. ``convert`` maps
    the collector's input to what the act function reads (:meth:`Observation.policy_obs`).
    """

    def __init__(
        self,
        agent: Any,
        act_fn: Any,
        params: Any,
        num_envs: int,
        key: Any,
        *,
        explore: bool,
        convert: Any = None,
    ) -> None:
        import jax

        from hanoiworld_jax.agents.registry import agent_module

        self.jax = jax
        self.act_fn, self.params, self.explore = act_fn, params, explore
        self.carry = agent_module(agent).initial_carry(agent, num_envs)
        self.key = key
        self.calls = 0
        self.convert = convert

    def __call__(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        if self.calls == 0:
            # A policy may take over mid-episode (after warm-up): start every row afresh.
            is_first = np.ones_like(is_first, dtype=bool)
        if self.convert is not None:
            obs = self.convert(obs)
        key = self.jax.random.fold_in(self.key, self.calls)
        self.calls += 1
        self.carry, action = self.act_fn(
            self.params, self.carry, obs, np.asarray(is_first, bool), key, explore=self.explore
        )
        return np.asarray(action)


class EvalAgentPolicy:
    """A trained agent in the evaluation protocol: ``reset(seed)``, ``act(obs, env)``.

    Greedy (the policy's mode) unless ``sample``: then actions are drawn from the policy with
    a key folded from the episode's seed, so a sampled evaluation is reproducible too. Each
    episode starts from the RSSM's initial state. ``act`` gets the env's observation: a frame,
    or the kinematics control's state vector ``[D]`` (which passes through unchanged: no clip
    history, no encoder).
    """

    def __init__(
        self,
        agent: Any,
        act_fn: Any,
        params: Any,
        obs: Observation,
        key: Any,
        *,
        sample: bool = False,
    ) -> None:
        from hanoiworld_jax.encoder.clips import FrameHistory

        self.agent, self.act_fn, self.params, self.obs = agent, act_fn, params, obs
        self.key, self.sample = key, sample
        self.history = FrameHistory(obs.clip_frames)
        self.policy: AgentPolicy | None = None
        self.first = True

    def reset(self, seed: int) -> None:
        import jax

        self.policy = AgentPolicy(
            self.agent,
            self.act_fn,
            self.params,
            1,
            jax.random.fold_in(self.key, seed),
            explore=self.sample,
        )
        self.first = True
        self.history.reset()

    def act(self, frame: np.ndarray, env: Any) -> Any:
        assert self.policy is not None, "reset() before act()"
        clip = self.history.clips(np.asarray(frame)[None], np.array([self.first]))
        obs = self.obs.frames_to_obs(clip)
        action = self.policy(obs, np.array([self.first]))[0]
        self.first = False
        return int(action) if np.ndim(action) == 0 else np.asarray(action, np.float32)
