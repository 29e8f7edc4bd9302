"""Host policies (host): warm-up random actions, the agent's act function over N envs, and
the trained agent in the evaluation protocol (greedy, one episode at a time).
"""

from __future__ import annotations

import functools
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


@functools.lru_cache(maxsize=32)
def policy_step(act_fn: Any, embed_fn: Any = None) -> Any:
    """The act path of one step of N envs as ONE jitted call (one dispatch, one program).

    Without ``embed_fn``: the per-call key ``fold_in(root_key, call)`` and the agent's act
    function (its own encoder, RSSM ``obs_step`` and actor, already one jitted function).
    With ``embed_fn`` (HanoiWorld's frozen encoder, ``(encoder_params, frames) -> [N, E]``):
    the encoder too, its standardisation and the float16 rounding replay stores, so the
    collector makes one call per step instead of the encoder's, two eager normalisation ops,
    the eager ``fold_in`` and the act function's. Cached per (act function, encoder), so every
    policy of a run shares one compiled program.

    Returns:
        jitted ``(params, carry, obs, is_first [N] bool, root_key, call int32 [],
        encoder, explore) -> (carry, action, embed)``: ``obs`` is the act function's input
        without ``embed_fn``, else the encoder's (frames or clips, uint8); ``encoder`` is
        ``(params, mean [E] | None, std [E] | None)`` or None; ``embed`` [N, E] float16 (what
        replay stores) or None; ``explore`` is static.
    """
    import jax
    import jax.numpy as jnp

    def step(
        params: Any,
        carry: Any,
        obs: Any,
        is_first: Any,
        root_key: Any,
        call: Any,
        encoder: Any,
        explore: bool,
    ) -> tuple[Any, Any, Any]:
        key = jax.random.fold_in(root_key, call)
        embed16 = None
        if embed_fn is not None:
            encoder_params, mean, std = encoder
            embed = embed_fn(encoder_params, obs)
            if mean is not None:
                embed = (embed - mean) / std
            # Rounded to float16 as replay stores it: acting sees what the world model learns on.
            embed16 = embed.astype(jnp.float16)
            obs = embed16.astype(jnp.float32)
        carry, action = act_fn(params, carry, obs, is_first, key, explore=explore)
        return carry, action, embed16

    return jax.jit(step, static_argnames="explore")


class AgentPolicy:
    """The agent's act function as a host policy on observations ``[N, ...]`` (embeddings
    ``[N, E]`` for HanoiWorld, frames ``[N, 64, 64, 3]`` for DreamerV3, state vectors
    ``[N, D]`` float32 for the kinematics control).

    Keeps the RSSM carry between calls; row i resets when ``is_first[i]``. Keys are
    ``fold_in(root, call index)`` so a policy is reproducible given its seed. ``convert`` maps
    the collector's input to what the act function reads (:meth:`Observation.policy_obs`).
    Each call is one jitted :func:`policy_step`. With ``encoder`` (HanoiWorld's
    :class:`~hanoiworld_jax.encoder.bundle.EncoderBundle`) the policy also offers
    :meth:`encode_and_act`, which runs the frozen encoder inside that same call.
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
        encoder: Any = None,
    ) -> None:
        import jax

        from hanoiworld_jax.agents.registry import agent_module

        self.jax = jax
        self.act_fn, self.params, self.explore = act_fn, params, explore
        self.carry = agent_module(agent).initial_carry(agent, num_envs)
        self.key = key
        self.calls = 0
        self.convert = convert
        self._step = policy_step(act_fn)
        self._fused = None
        if encoder is not None:
            from hanoiworld_jax.encoder.bundle import jitted_embed_fn

            embed_fn = jitted_embed_fn(encoder.backbone_config, encoder.head, encoder.image_size)
            self._fused = policy_step(act_fn, embed_fn)
            norm = encoder.embed_norm
            # As EncoderBundle.embed standardises (the same arrays, on device once).
            mean, std = (
                (None, None)
                if norm is None
                else (jax.numpy.asarray(norm["mean"]), jax.numpy.asarray(norm["std"]))
            )
            self._encoder = (encoder.params, mean, std)

    @property
    def encodes(self) -> bool:
        """Whether :meth:`encode_and_act` runs the frozen encoder in the act call."""
        return self._fused is not None

    def _next(self, is_first: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(is_first with every row reset on the first call, this call's index)."""
        if self.calls == 0:
            # A policy may take over mid-episode (after warm-up): start every row afresh.
            is_first = np.ones_like(is_first, dtype=bool)
        call = np.int32(self.calls)
        self.calls += 1
        return np.asarray(is_first, bool), call

    def __call__(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        is_first, call = self._next(is_first)
        if self.convert is not None:
            obs = self.convert(obs)
        self.carry, action, _ = self._step(
            self.params, self.carry, obs, is_first, self.key, call, None, explore=self.explore
        )
        return np.asarray(action)

    def encode_and_act(self, frames: np.ndarray, is_first: np.ndarray) -> tuple[Any, Any]:
        """The frozen encoder and the act function in one jitted call.

        Args:
            frames: what the encoder bundle's ``embed`` takes: uint8 ``[N, 64, 64, 3]``, or
                clips ``[N, 2, 64, 64, 3]``.
            is_first: [N] bool.

        Returns:
            (actions [N, ...], embeddings [N, E] float16 as replay stores them).
        """
        assert self._fused is not None, "built without an encoder"
        is_first, call = self._next(is_first)
        self.carry, action, embed = self._fused(
            self.params,
            self.carry,
            frames,
            is_first,
            self.key,
            call,
            self._encoder,
            explore=self.explore,
        )
        return np.asarray(action), np.asarray(embed)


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
