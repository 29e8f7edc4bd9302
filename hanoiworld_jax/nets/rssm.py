"""The recurrent state-space model (RSSM) of DreamerV3, the paper's ``eq:rssm_generative``.

Device world: pure functions of explicit parameters, PRNG keys passed in.

    h_t = f(h_{t-1}, z_{t-1}, a_{t-1})        layer-normed GRU (:meth:`RSSM.img_step`)
    z_t ~ p(z_t | h_t)                        prior, S categoricals of K classes
    z_t ~ q(z_t | h_t, x_t)                   posterior on the observation embedding x_t

A state is a dict ``{"deter": [..., D], "stoch": [..., S, K]}`` (one-hot samples, straight-
through gradients). :class:`RSSM` is a frozen description with methods taking ``params``:
``init``, ``initial``, ``obs_step``, ``img_step``, ``features``, ``observe`` (``lax.scan`` of
``obs_step`` over T) and ``imagine`` (``lax.scan`` of a policy and ``img_step`` over H).

Speed notes (XLA:CPU): in ``observe`` the embedding half of the posterior's first layer and the
whole prior are computed outside the scan as single [B*T, ...] matmuls; only what depends on
z_{t-1} stays sequential. Samples use one uniform per categorical (inverse CDF).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from hanoiworld_jax.agents.config import WorldModelConfig
from hanoiworld_jax.nets import dists
from hanoiworld_jax.nets.layers import LAYER_NORM_EPS, NormedDense, flatten_trailing

Array = jax.Array
State = dict[str, Array]
Params = Any


class RSSMNet(nn.Module):
    """The RSSM's parameterised pieces; called through :class:`RSSM`, not directly.

    Attributes:
        cfg: world-model sizes.
    """

    cfg: WorldModelConfig

    def setup(self) -> None:
        cfg = self.cfg
        self.img_in = NormedDense(cfg.hidden)
        if cfg.action_input == "separate":
            self.action_in = NormedDense(cfg.hidden)
        self.gru = nn.Dense(3 * cfg.deter, use_bias=False)
        self.gru_norm = nn.LayerNorm(epsilon=LAYER_NORM_EPS)
        self.prior_hidden = NormedDense(cfg.hidden)
        self.prior_out = nn.Dense(cfg.stoch_size)
        self.post_deter = nn.Dense(cfg.hidden, use_bias=False)
        self.post_embed = nn.Dense(cfg.hidden, use_bias=False)
        self.post_norm = nn.LayerNorm(epsilon=LAYER_NORM_EPS)
        self.post_out = nn.Dense(cfg.stoch_size)
        if cfg.initial == "learned":
            self.initial_param = self.param("initial_deter", nn.initializers.zeros, (cfg.deter,))

    def initial_deter(self) -> Array:
        """[D] h_0: tanh of a learned vector (starts at 0), or zeros."""
        if self.cfg.initial == "learned":
            return jnp.tanh(self.initial_param)
        return jnp.zeros((self.cfg.deter,), jnp.float32)

    def gru_step(self, deter: Array, stoch: Array, action: Array) -> Array:
        """Layer-normed GRU: ([..., D], [..., S*K], [..., A]) -> h_t [..., D]."""
        if self.cfg.action_input == "separate":
            # The action's own layer: concatenated with z's one-hot (S active inputs of S*K),
            # a one-hot action is too small a part of one layer's input for the prior to use.
            x = jnp.concatenate([self.img_in(stoch), self.action_in(action)], axis=-1)
        else:
            x = self.img_in(jnp.concatenate([stoch, action], axis=-1))
        # One fused matmul for all three gates (big matmuls are what XLA:CPU runs fast).
        gates = self.gru_norm(self.gru(jnp.concatenate([x, deter], axis=-1)))
        reset, cand, update = jnp.split(gates, 3, axis=-1)
        reset = jax.nn.sigmoid(reset)
        cand = jnp.tanh(reset * cand)
        # The -1 bias makes the update gate start near "keep the old state" (DreamerV3).
        update = jax.nn.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * deter

    def prior_logits(self, deter: Array) -> Array:
        """p(z|h) logits: [..., D] -> [..., S, K]."""
        x = self.prior_out(self.prior_hidden(deter))
        return x.reshape(x.shape[:-1] + (self.cfg.stoch, self.cfg.classes))

    def embed_proj(self, embed: Array) -> Array:
        """The embedding's half of the posterior's first layer: [..., E] -> [..., hidden]."""
        return self.post_embed(embed)

    def posterior_logits(self, deter: Array, embed_proj: Array) -> Array:
        """q(z|h, x) logits from h [..., D] and :meth:`embed_proj` [..., hidden] -> [..., S, K]."""
        x = nn.silu(self.post_norm(self.post_deter(deter) + embed_proj))
        x = self.post_out(x)
        return x.reshape(x.shape[:-1] + (self.cfg.stoch, self.cfg.classes))

    def __call__(self, deter: Array, stoch: Array, action: Array, embed: Array) -> Array:
        """Touches every parameter (used by ``init`` only)."""
        h = self.gru_step(deter, stoch, action)
        return (
            self.prior_logits(h).sum()
            + self.posterior_logits(h, self.embed_proj(embed)).sum()
            + self.initial_deter().sum()
        )


@dataclasses.dataclass(frozen=True)
class RSSM:
    """DreamerV3's RSSM as pure functions of ``params``.

    Attributes:
        cfg: world-model sizes (deter, hidden, stoch, classes, unimix, initial).
        action_size: A, the width of the action vector (one-hot for discrete actions).
    """

    cfg: WorldModelConfig
    action_size: int

    @property
    def net(self) -> RSSMNet:
        """The Linen module holding the parameters."""
        return RSSMNet(self.cfg)

    def init(self, key: Array, embed_dim: int) -> Params:
        """Parameters for embeddings of width ``embed_dim``."""
        cfg = self.cfg
        return self.net.init(
            key,
            jnp.zeros((1, cfg.deter)),
            jnp.zeros((1, cfg.stoch_size)),
            jnp.zeros((1, self.action_size)),
            jnp.zeros((1, embed_dim)),
        )

    def _apply(self, params: Params, method: Callable, *args: Array) -> Array:
        return self.net.apply(params, *args, method=method)

    def log_probs(self, logits: Array) -> Array:
        """Unimix log-probabilities of latent logits: [..., S, K] -> [..., S, K]."""
        return dists.unimix_log_probs(logits, self.cfg.unimix)

    def initial(self, params: Params, batch_size: int) -> State:
        """The initial state for ``batch_size`` sequences.

        Learned: h_0 = tanh(w) and z_0 the mode of p(z|h_0) (DreamerV3); zero: both zero.

        Returns:
            ``{"deter": [B, D], "stoch": [B, S, K]}``.
        """
        cfg = self.cfg
        deter = self._apply(params, RSSMNet.initial_deter)
        if cfg.initial == "learned":
            logits = self._apply(params, RSSMNet.prior_logits, deter)
            stoch = jax.nn.one_hot(jnp.argmax(logits, -1), cfg.classes, dtype=jnp.float32)
        else:
            stoch = jnp.zeros((cfg.stoch, cfg.classes), jnp.float32)
        return {
            "deter": jnp.broadcast_to(deter, (batch_size, cfg.deter)),
            "stoch": jnp.broadcast_to(stoch, (batch_size, cfg.stoch, cfg.classes)),
        }

    @staticmethod
    def features(state: State) -> Array:
        """f = (h, z) flattened: [..., D + S*K]."""
        return jnp.concatenate([state["deter"], flatten_trailing(state["stoch"], 2)], axis=-1)

    def noise(self, key: Array, batch_size: int) -> Array:
        """The uniforms one step's sample uses: [N, S] (one per categorical)."""
        return jax.random.uniform(key, (batch_size, self.cfg.stoch))

    def _noise_steps(self, key: Array, steps: int, batch_size: int) -> Array:
        """[steps, N, S] uniforms; row t equals ``noise(jax.random.split(key, steps)[t], N)``.

        Drawn in one vmapped call outside the scans: the scan bodies then carry no RNG code,
        which keeps them small to compile and fast to run.
        """
        keys = jax.random.split(key, steps)
        return jax.vmap(lambda k: self.noise(k, batch_size))(keys)

    @staticmethod
    def sample(uniform: Array, log_probs: Array) -> Array:
        """Straight-through one-hot samples [N, S, K] of [N, S] given uniforms."""
        dist = dists.StraightThroughOneHotCategorical.from_log_probs(log_probs)
        return dist.sample_from_uniform(uniform)

    @staticmethod
    def _reset(
        state: State, prev_action: Array, is_first: Array, initial: State
    ) -> tuple[State, Array]:
        """Where ``is_first``: state -> initial, previous action -> 0 (a new episode)."""
        keep = jnp.logical_not(is_first)
        state = jax.tree.map(
            lambda x, init: jnp.where(keep.reshape(keep.shape + (1,) * (x.ndim - 1)), x, init),
            state,
            initial,
        )
        return state, prev_action * keep[:, None].astype(prev_action.dtype)

    def img_step(
        self, params: Params, state: State, action: Array, key: Array
    ) -> tuple[State, Array]:
        """One prior step: h_t = f(h_{t-1}, z_{t-1}, a_{t-1}), z_t ~ p(z_t|h_t).

        Args:
            params: RSSM parameters.
            state: the previous state, leading shape [N].
            action: [N, A] a_{t-1} as a vector (one-hot if discrete).
            key: PRNG key of this step.

        Returns:
            (state_t, prior log-probabilities [N, S, K]).
        """
        stoch_flat = flatten_trailing(state["stoch"], 2)
        deter = self._apply(params, RSSMNet.gru_step, state["deter"], stoch_flat, action)
        prior = self.log_probs(self._apply(params, RSSMNet.prior_logits, deter))
        return {
            "deter": deter,
            "stoch": self.sample(self.noise(key, deter.shape[0]), prior),
        }, prior

    def obs_step(
        self,
        params: Params,
        state: State,
        prev_action: Array,
        embed: Array,
        is_first: Array,
        key: Array,
    ) -> tuple[State, Array, Array]:
        """One posterior step, resetting where ``is_first``.

        Args:
            params: RSSM parameters.
            state: the previous posterior state, leading shape [N].
            prev_action: [N, A] a_{t-1} (one-hot if discrete); zeroed where ``is_first``.
            embed: [N, E] x_t, the observation model's embedding.
            is_first: [N] bool, o_t starts an episode.
            key: PRNG key of this step; the sample uses ``noise(key, N)`` (``observe`` passes
                step t the key ``jax.random.split(key, T)[t]``).

        Returns:
            (posterior state_t, posterior log-probs [N, S, K], prior log-probs [N, S, K]).
        """
        initial = self.initial(params, is_first.shape[0])
        state, prev_action = self._reset(state, prev_action, is_first, initial)
        stoch_flat = flatten_trailing(state["stoch"], 2)
        deter = self._apply(params, RSSMNet.gru_step, state["deter"], stoch_flat, prev_action)
        embed_proj = self._apply(params, RSSMNet.embed_proj, embed)
        post = self.log_probs(self._apply(params, RSSMNet.posterior_logits, deter, embed_proj))
        prior = self.log_probs(self._apply(params, RSSMNet.prior_logits, deter))
        stoch = self.sample(self.noise(key, deter.shape[0]), post)
        return {"deter": deter, "stoch": stoch}, post, prior

    def observe(
        self,
        params: Params,
        embed: Array,
        action: Array,
        is_first: Array,
        key: Array,
        state: State | None = None,
    ) -> tuple[State, Array, Array]:
        """Posterior states of whole sequences: ``obs_step`` scanned over T.

        ``action[:, t]`` is chosen after o_t, so step t receives ``action[:, t-1]`` (zeros at
        t = 0 and on ``is_first``). Without ``state`` the sequences start from ``initial``.

        Args:
            params: RSSM parameters.
            embed: [B, T, E] observation embeddings.
            action: [B, T, A] action vectors (one-hot if discrete).
            is_first: [B, T] bool.
            key: PRNG key; step t uses ``jax.random.split(key, T)[t]``.
            state: optional state before step 0, leading shape [B].

        Returns:
            (posterior states with leading [B, T], posterior log-probs [B, T, S, K],
            prior log-probs [B, T, S, K]).
        """
        batch, steps = is_first.shape
        if embed.shape[:2] != (batch, steps) or action.shape[:2] != (batch, steps):
            raise ValueError(
                f"observe wants embed [B, T, E], action [B, T, A], is_first [B, T]; got "
                f"{embed.shape}, {action.shape}, {is_first.shape}"
            )
        initial = self.initial(params, batch)
        if state is None:
            state = initial
        prev_action = jnp.concatenate([jnp.zeros_like(action[:, :1]), action[:, :-1]], axis=1)
        # Outside the scan: the embedding projection as one [B*T, E] x [E, hidden] matmul.
        embed_proj = self._apply(params, RSSMNet.embed_proj, embed)
        noise = self._noise_steps(key, steps, batch)

        def step(carry: State, inputs: tuple[Array, ...]) -> tuple[State, tuple[Array, ...]]:
            prev_action_t, embed_proj_t, is_first_t, noise_t = inputs
            carry, prev_action_t = self._reset(carry, prev_action_t, is_first_t, initial)
            stoch_flat = flatten_trailing(carry["stoch"], 2)
            deter = self._apply(params, RSSMNet.gru_step, carry["deter"], stoch_flat, prev_action_t)
            post = self.log_probs(
                self._apply(params, RSSMNet.posterior_logits, deter, embed_proj_t)
            )
            stoch = self.sample(noise_t, post)
            return {"deter": deter, "stoch": stoch}, (deter, stoch, post)

        time_major = (
            jnp.swapaxes(prev_action, 0, 1),
            jnp.swapaxes(embed_proj, 0, 1),
            jnp.swapaxes(is_first, 0, 1),
            noise,
        )
        _, (deter, stoch, post) = jax.lax.scan(step, state, time_major)
        deter, stoch, post = (jnp.swapaxes(x, 0, 1) for x in (deter, stoch, post))
        # Outside the scan: the prior depends only on h_t, so it is one batched MLP call.
        prior = self.log_probs(self._apply(params, RSSMNet.prior_logits, deter))
        return {"deter": deter, "stoch": stoch}, post, prior

    def imagine(
        self,
        params: Params,
        policy: Callable[[Array, Array], tuple[Array, Any]],
        start: State,
        horizon: int,
        key: Array,
    ) -> tuple[State, Any]:
        """Roll the prior forward H steps under ``policy``: ``lax.scan`` of policy + img_step.

        Args:
            params: RSSM parameters.
            policy: ``(features [N, F], key) -> (action vector [N, A], record)``; the vector
                drives the dynamics, the record (any pytree) is stacked and returned (e.g. the
                raw sample whose log-probability the actor loss needs).
            start: start states, leading shape [N] (e.g. the B*T posterior states).
            horizon: H.
            key: PRNG key.

        Returns:
            (states with leading [H + 1, N] time-major, index 0 = ``start``; records stacked
            [H, N, ...] where record t is the policy's at state t).
        """
        key_policy, key_dyn = jax.random.split(key)
        policy_keys = jax.random.split(key_policy, horizon)
        noise = self._noise_steps(key_dyn, horizon, start["deter"].shape[0])

        def step(state: State, inputs: tuple[Array, Array]) -> tuple[State, tuple[State, Any]]:
            key_t, noise_t = inputs
            action, record = policy(self.features(state), key_t)
            stoch_flat = flatten_trailing(state["stoch"], 2)
            deter = self._apply(params, RSSMNet.gru_step, state["deter"], stoch_flat, action)
            prior = self.log_probs(self._apply(params, RSSMNet.prior_logits, deter))
            state = {"deter": deter, "stoch": self.sample(noise_t, prior)}
            return state, (state, record)

        _, (states, records) = jax.lax.scan(step, start, (policy_keys, noise))
        states = jax.tree.map(lambda s, x: jnp.concatenate([s[None], x], axis=0), start, states)
        return states, records
