"""The RSSM + imagined actor-critic agent, parameterised by an observation model (device world).

HanoiWorld (frozen-encoder embeddings, :mod:`hanoiworld_jax.agents.hanoiworld`) and the
DreamerV3 pixel baseline (CNN encoder/decoder) differ only in their :class:`ObsModel`; the
RSSM, reward/continue heads, actor, critic, losses and the train step are this module's.

Public functions:

- :func:`init_state` -> :class:`TrainState` (every parameter, optimiser state, the slow
  critic, the return-normalisation statistic, the update counter and an RNG key).
- :func:`make_train_step` -> jitted ``(state, batch, key) -> (state, metrics)``: a world-model
  update (eq:L_pred, eq:L_dyn, eq:L_rep), then an actor-critic update (alg:actor_critic) in
  imagination from every stop-gradient posterior state of the batch.
- :func:`imagine` -> :class:`Imagination` (an H-step rollout of the world model under the
  actor) and :func:`actor_critic_update` (one actor and critic update on a rollout): the two
  halves of the train step's actor-critic part, separately callable (e.g. on a hand-built
  world, ``tests/agents/test_actor_critic_learns.py``).
- :func:`make_act_fn` -> jitted ``(params, carry, obs, is_first, key, explore) ->
  (carry, action)`` for the collector; :func:`initial_carry` makes its first carry.

User loss terms (:class:`~hanoiworld_jax.losses.extend.LossTerm`) extend or replace the
world-model and actor-critic registries: they are fields of :class:`WorldModelAgent`
(``world_model_losses``, ``actor_critic_losses``; ``make_agent`` passes them through), checked
when the agent is built, and the train step adds them to its totals and logs ``loss/<name>``.

Where the time goes and why it is shaped like this: imagination from all B*T starts dominates
the FLOPs. Its scan runs without gradients (REINFORCE needs none through the dynamics, and the
world model is frozen for it), and the actor, critic, slow critic, reward and continue heads
are then evaluated once on all [H+1, B*T] imagined features (large matmuls), the actor's
and critic's gradients taken through that single batched pass. ``start_stride`` k > 1
(:class:`~hanoiworld_jax.agents.config.ActorCriticConfig`) imagines from every k-th step only,
cutting that cost about k-fold (:func:`strided_starts`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import flax.struct
import jax
import jax.numpy as jnp
import optax

from hanoiworld_jax.agents.config import ActionSpec, AgentConfig
from hanoiworld_jax.losses import actor_critic as ac_losses
from hanoiworld_jax.losses import extend
from hanoiworld_jax.losses import world_model as wm_losses
from hanoiworld_jax.nets import dists, heads
from hanoiworld_jax.nets.rssm import RSSM
from hanoiworld_jax.types import Batch

Array = jax.Array
Params = Any
Metrics = dict[str, Array]


class ObsModel(Protocol):
    """What the world model needs from an observation model.

    ``encode`` maps observations to the embedding x_t the posterior reads (identity on the
    frozen encoder's embedding for HanoiWorld, a CNN for DreamerV3); ``decode`` predicts the
    observation from f = (h, z) and ``decoder_loss`` is its -log p(x|h,z) term of eq:L_pred.
    """

    obs_key: str
    """The Batch key holding the observation ("embed" or "frame")."""
    embed_dim: int
    """Width of ``encode``'s output."""

    def init(self, key: Array, feat_dim: int) -> Params:
        """Parameters of encoder and decoder."""
        ...

    def encode(self, params: Params, obs: Array) -> Array:
        """[..., *obs_shape] -> [..., embed_dim] float32."""
        ...

    def decode(self, params: Params, feat: Array) -> Any:
        """[..., F] -> the decoder's prediction."""
        ...

    def decoder_loss(self, decoded: Any, obs: Array) -> Array:
        """Per-step -log p(x|h,z): [B, T] (data to data)."""
        ...


class TrainState(flax.struct.PyTreeNode):
    """Everything a resumed run needs; a pytree of arrays (orbax-saveable).

    Attributes:
        params: ``{"world_model": {"obs", "rssm", "reward", "cont"}, "actor", "critic"}``.
        opt_state: optimiser states keyed ``world_model``, ``actor``, ``critic``.
        slow_critic: EMA copy of ``params["critic"]`` (rate ``slow_critic_rate``).
        return_scale: [] EMA of the imagined returns' 5th-95th percentile range.
        step: [] int32 number of completed updates.
        key: [2] uint32 root key of the run; :func:`step_key` derives per-call keys from it.
    """

    params: Params
    opt_state: Params
    slow_critic: Params
    return_scale: Array
    step: Array
    key: Array


def step_key(state: TrainState) -> Array:
    """The key for the next train-step call: ``fold_in(state.key, state.step)``.

    A resumed run therefore reproduces the keys of the run it continues.
    """
    return jax.random.fold_in(state.key, state.step)


@dataclasses.dataclass(frozen=True)
class WorldModelAgent:
    """The networks of an RSSM agent, built from a config, an action space and an obs model.

    Attributes:
        cfg: sizes and hyperparameters.
        action_spec: discrete (int32 actions) or continuous ([-1, 1]^A float32 actions).
        obs_model: how observations enter and leave the world model.
        world_model_losses: user world-model terms ``{name: LossTerm(fn, scale)}``, each
            ``fn`` a pure ``WorldModelLossInputs -> [B, T]``; added to L_model (a built-in's
            name with ``replace=True`` replaces it) and logged as ``loss/<name>``. Given as a
            mapping, stored as ``((name, term), ...)`` (hashable: the agent is a static jit
            argument).
        actor_critic_losses: the same for the actor-critic: ``ActorCriticLossInputs ->
            [N, H]``.

    Raises:
        ValueError: a term that is not a ``LossTerm`` (has no scale), a built-in's name
            without ``replace=True``, ``replace=True`` without such a built-in, or a name that
            another loss of the train step already logs (the two registries share the metric
            namespace ``loss/``, and ``loss/kl``, ``loss/model`` are the world model's).
    """

    cfg: AgentConfig
    action_spec: ActionSpec
    obs_model: ObsModel
    world_model_losses: extend.LossTerms = ()
    actor_critic_losses: extend.LossTerms = ()

    def __post_init__(self) -> None:
        wm_builtin = extend.scale_names(wm_losses.WorldModelLossScales)
        ac_builtin = extend.scale_names(ac_losses.ActorCriticLossScales)
        wm_metrics = {
            "kl": "the world model's metric loss/kl",
            "model": "the world model's metric loss/model (L_model)",
        }
        wm_terms = extend.resolve_loss_terms(
            self.world_model_losses,
            registry="world-model",
            argument="world_model_losses",
            builtin=wm_builtin,
            reserved={
                **wm_metrics,
                **{name: f"the built-in actor-critic loss loss/{name}" for name in ac_builtin},
            },
        )
        wm_names = {name for name, _ in wm_terms} | set(wm_builtin)
        ac_terms = extend.resolve_loss_terms(
            self.actor_critic_losses,
            registry="actor-critic",
            argument="actor_critic_losses",
            builtin=ac_builtin,
            reserved={
                **wm_metrics,
                **{name: f"the world-model loss loss/{name}" for name in wm_names},
            },
        )
        object.__setattr__(self, "world_model_losses", wm_terms)
        object.__setattr__(self, "actor_critic_losses", ac_terms)

    @property
    def rssm(self) -> RSSM:
        """The RSSM."""
        return RSSM(self.cfg.world_model, self.action_spec.size)

    @property
    def reward_head(self) -> heads.TwoHotHead:
        """r ~ p(r|h,z), two-hot."""
        wm = self.cfg.world_model
        return heads.TwoHotHead(wm.reward_bins, wm.units, wm.layers)

    @property
    def cont_head(self) -> heads.ContinueHead:
        """c ~ p(c|h,z) (or p(c|z), ``cont_reads = "stoch"``), Bernoulli logit."""
        wm = self.cfg.world_model
        return heads.ContinueHead(wm.units, wm.layers, wm.deter if wm.cont_reads == "stoch" else 0)

    @property
    def actor(self) -> heads.Actor:
        """pi(a|f)."""
        ac = self.cfg.actor_critic
        return heads.Actor(self.action_spec, ac.units, ac.layers)

    @property
    def critic(self) -> heads.TwoHotHead:
        """v(R|f), two-hot over the same bins as the reward."""
        ac = self.cfg.actor_critic
        return heads.TwoHotHead(self.cfg.world_model.reward_bins, ac.units, ac.layers)

    @property
    def bins(self) -> Array:
        """[K] symlog-space bins of the reward and critic heads."""
        wm = self.cfg.world_model
        return dists.symlog_bins(wm.reward_bins, wm.bins_limit)

    def optimizers(self) -> dict[str, optax.GradientTransformation]:
        """Adam with global-norm clipping, one per network group."""
        wm, ac = self.cfg.world_model, self.cfg.actor_critic

        def make(clip: float, lr: float, eps: float) -> optax.GradientTransformation:
            # flatten: one concatenated vector instead of one op chain per parameter leaf,
            # which cuts compile time several-fold and runs the update as a few big ops.
            return optax.flatten(
                optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr, eps=eps))
            )

        return {
            "world_model": make(wm.grad_clip, wm.lr, wm.eps),
            "actor": make(ac.grad_clip, ac.actor_lr, ac.eps),
            "critic": make(ac.grad_clip, ac.critic_lr, ac.eps),
        }

    def action_vector(self, action: Array) -> Array:
        """Batch actions as RSSM inputs: int [...] -> one-hot [..., A]; float [..., A] as is."""
        if self.action_spec.discrete:
            return jax.nn.one_hot(action, self.action_spec.size, dtype=jnp.float32)
        return action.astype(jnp.float32)


def init_state(agent: WorldModelAgent, key: Array) -> TrainState:
    """Fresh parameters, optimiser states and statistics.

    Jitted (once per agent): initialising op by op is several times slower on XLA:CPU.

    Args:
        agent: the networks.
        key: PRNG key (raw uint32 [2] or typed); also stored as the run's root key.

    Returns:
        A :class:`TrainState` with ``step == 0``.
    """
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return _init_state_jit(agent, key)


@functools.partial(jax.jit, static_argnums=0)
def _init_state_jit(agent: WorldModelAgent, key: Array) -> TrainState:
    key_obs, key_rssm, key_rew, key_cont, key_actor, key_critic, key_root = jax.random.split(key, 7)
    feat_dim = agent.cfg.world_model.feat_size
    feat = jnp.zeros((1, feat_dim), jnp.float32)
    world_model = {
        "obs": agent.obs_model.init(key_obs, feat_dim),
        "rssm": agent.rssm.init(key_rssm, agent.obs_model.embed_dim),
        "reward": agent.reward_head.init(key_rew, feat),
        "cont": agent.cont_head.init(key_cont, feat),
    }
    params = {
        "world_model": world_model,
        "actor": agent.actor.init(key_actor, feat),
        "critic": agent.critic.init(key_critic, feat),
    }
    opts = agent.optimizers()
    opt_state = {name: opts[name].init(params[name]) for name in opts}
    return TrainState(
        params=params,
        opt_state=opt_state,
        slow_critic=jax.tree.map(jnp.copy, params["critic"]),
        return_scale=jnp.zeros((), jnp.float32),
        step=jnp.zeros((), jnp.int32),
        key=key_root,
    )


def _check_batch(agent: WorldModelAgent, batch: Batch) -> None:
    """Trace-time checks with messages that say what to fix."""
    needed = (agent.obs_model.obs_key, "action", "reward", "is_first", "is_terminal")
    missing = [k for k in needed if k not in batch]
    if missing:
        raise ValueError(f"batch is missing keys {missing}; a train batch needs {list(needed)}")
    shape = batch["is_first"].shape
    if len(shape) != 2:
        raise ValueError(f"batch['is_first'] must be [B, T], got {shape}")
    action = batch["action"]
    if agent.action_spec.discrete and action.shape != shape:
        raise ValueError(
            f"discrete actions must be int [B, T] = {shape}, got {action.shape}; pass indices"
        )
    if not agent.action_spec.discrete and action.shape != shape + (agent.action_spec.size,):
        raise ValueError(
            f"continuous actions must be [B, T, {agent.action_spec.size}], got {action.shape}"
        )


def _world_model_loss(
    agent: WorldModelAgent, params: Params, batch: Batch, key: Array
) -> tuple[Array, tuple[dict[str, Array], Metrics]]:
    """Mean L_model over the batch, the posterior states, and metrics."""
    cfg = agent.cfg.world_model
    obs = batch[agent.obs_model.obs_key]
    embed = agent.obs_model.encode(params["obs"], obs)
    post_states, post, prior = agent.rssm.observe(
        params["rssm"], embed, agent.action_vector(batch["action"]), batch["is_first"], key
    )
    feat = RSSM.features(post_states)
    # The features imagination gives the heads: h_t with a sample of the prior p(z_t|h_t),
    # for the (off by default) reward_prior and continuation_prior terms. Its uniforms come
    # from a key folded off `key`, so the posterior's samples are those of a model without it.
    prior_uniform = jax.random.uniform(jax.random.fold_in(key, 1), prior.shape[:-1])
    prior_feat = RSSM.features(
        {"deter": post_states["deter"], "stoch": RSSM.sample(prior_uniform, prior)}
    )
    outputs = {
        "decoded": agent.obs_model.decode(params["obs"], feat),
        "reward_logits": agent.reward_head.apply(params["reward"], feat),
        "cont_logit": agent.cont_head.apply(params["cont"], feat),
        "post_log_probs": post,
        "prior_log_probs": prior,
        "prior_reward_logits": agent.reward_head.apply(params["reward"], prior_feat),
        "prior_cont_logit": agent.cont_head.apply(params["cont"], prior_feat),
    }
    targets = {
        "obs": obs,
        "reward": batch["reward"].astype(jnp.float32),
        "cont": 1.0 - batch["is_terminal"].astype(jnp.float32),
    }
    losses = wm_losses.make_world_model_losses(
        bins=agent.bins, free_bits=cfg.free_bits, decoder_loss=agent.obs_model.decoder_loss
    )
    scales = cfg.scales
    if agent.world_model_losses:
        inputs = wm_losses.WorldModelLossInputs(
            batch=batch,
            obs=obs,
            embed=embed,
            deter=post_states["deter"],
            stoch=post_states["stoch"],
            feat=feat,
            post_log_probs=post,
            prior_log_probs=prior,
            decoded=outputs["decoded"],
            reward_logits=outputs["reward_logits"],
            cont_logit=outputs["cont_logit"],
            prior_feat=prior_feat,
            prior_reward_logits=outputs["prior_reward_logits"],
            prior_cont_logit=outputs["prior_cont_logit"],
            reward=targets["reward"],
            cont=targets["cont"],
            is_first=batch["is_first"],
            bins=agent.bins,
        )
        shape = batch["is_first"].shape

        def adapt(name: str, term: extend.LossTerm) -> wm_losses.LossFn:
            def fn(outputs: Mapping[str, Array], targets: Mapping[str, Array]) -> Array:
                del outputs, targets  # The term reads them (and more) from `inputs`.
                return extend.check_term_output("world-model", name, term.fn(inputs), [shape])

            return fn

        losses, scales = extend.extend_registry(losses, scales, agent.world_model_losses, adapt)
    total, metrics = wm_losses.world_model_loss(losses, scales, outputs, targets)
    metrics["world_model/post_entropy"] = jnp.mean(
        jnp.sum(dists.categorical_entropy(post), axis=-1)
    )
    metrics["world_model/prior_entropy"] = jnp.mean(
        jnp.sum(dists.categorical_entropy(prior), axis=-1)
    )
    return jnp.mean(total), (post_states, metrics)


def _imagine(
    agent: WorldModelAgent,
    world_model: Params,
    actor: Params,
    start: dict[str, Array],
    key: Array,
) -> tuple[Array, Array]:
    """Imagined features [H+1, N, F] and the actions' samples [H, N(, A)], without gradients."""
    spec, ac = agent.action_spec, agent.cfg.actor_critic

    def policy(feat: Array, key_t: Array) -> tuple[Array, Array]:
        return heads.policy_sample(agent.actor.apply(actor, feat), key_t, spec, ac)

    states, samples = agent.rssm.imagine(world_model["rssm"], policy, start, ac.horizon, key)
    return RSSM.features(states), samples


class Imagination(flax.struct.PyTreeNode):
    """An imagined rollout: what :func:`actor_critic_update` learns from (time-major).

    :func:`imagine` makes it from a world model; a test can build one from any frozen world
    (the update treats every field as a constant).

    Attributes:
        feat: [H+1, N, F] features f_0 .. f_H (f_0: the start state).
        action: [H, N] int32 (discrete) or [H, N, A] float32 (continuous): a_t, sampled from
            the actor at f_t (the sample of :func:`heads.policy_sample`, whose log-probability
            is the REINFORCE term).
        reward: [H, N] r_{t+1}, the reward predicted for the state after a_t.
        cont: [H, N] c_{t+1}, that state's predicted continue probability.
        start_cont: [N] 1 for a start that continues, 0 for a terminal start (its whole row
            then gets weight 0).
    """

    feat: Array
    action: Array
    reward: Array
    cont: Array
    start_cont: Array


def imagine(
    agent: WorldModelAgent,
    world_model: Params,
    actor: Params,
    start: dict[str, Array],
    start_cont: Array,
    key: Array,
) -> Imagination:
    """Roll the world model H steps from ``start`` under the actor, without gradients.

    Args:
        agent: the networks.
        world_model: ``params["world_model"]`` (frozen here: its gradient is stopped).
        actor: ``params["actor"]``, which samples a_t at every imagined f_t.
        start: start states ``{"deter": [N, D], "stoch": [N, S, K]}``.
        start_cont: [N] 1 - is_terminal of the starts.
        key: PRNG key of the action samples and latent noise.

    Returns:
        The :class:`Imagination`, with the reward and continue heads evaluated on f_1 .. f_H.
    """
    bins = agent.bins
    # The actor-critic never trains the world model: its inputs are constants here.
    world_model = jax.lax.stop_gradient(world_model)
    start = jax.tree.map(jax.lax.stop_gradient, start)
    feat, samples = _imagine(agent, world_model, actor, start, key)
    feat = jax.lax.stop_gradient(feat)
    samples = jax.lax.stop_gradient(samples)
    # Heads on every imagined state at once: index t of reward/cont is r_{t+1}, c_{t+1}.
    reward = dists.twohot_mean(agent.reward_head.apply(world_model["reward"], feat[1:]), bins)
    cont = jax.nn.sigmoid(agent.cont_head.apply(world_model["cont"], feat[1:]))
    return Imagination(feat=feat, action=samples, reward=reward, cont=cont, start_cont=start_cont)


def actor_critic_update(
    agent: WorldModelAgent, state: TrainState, imagination: Imagination
) -> tuple[TrainState, Metrics]:
    """One actor and one critic update on an imagined rollout (alg:actor_critic).

    Exactly the actor-critic half of the train step: lambda-returns from the critic, the
    return-scale EMA, REINFORCE with the entropy bonus, the two-hot critic and slow-critic
    losses (plus the agent's user terms), Adam with clipping, the slow-critic EMA.

    Args:
        agent: the networks.
        state: reads ``params["actor"]``, ``params["critic"]``, their ``opt_state``,
            ``slow_critic`` and ``return_scale`` (nothing else; ``params["world_model"]`` may be
            absent).
        imagination: the rollout (constants), e.g. from :func:`imagine`.

    Returns:
        (``state`` with new actor, critic, their optimiser states, slow critic and return
        scale; ``step`` unchanged), metrics ``loss/*``, ``actor/entropy``, ``grad_norm/actor``,
        ``grad_norm/critic``, ``return/*``, ``value/mean``, ``imagine/*``.
    """
    ac, spec = agent.cfg.actor_critic, agent.action_spec
    bins = agent.bins
    feat = jax.lax.stop_gradient(imagination.feat)
    samples = jax.lax.stop_gradient(imagination.action)
    reward = jax.lax.stop_gradient(imagination.reward)
    cont = jax.lax.stop_gradient(imagination.cont)
    # Start states that are terminal get weight 0; later steps the cumulative continue.
    start_cont = jax.lax.stop_gradient(imagination.start_cont)
    weight = start_cont[None] * jnp.concatenate(
        [jnp.ones_like(cont[:1]), jnp.cumprod(cont[:-1], axis=0)], axis=0
    )
    slow_value = dists.twohot_mean(agent.critic.apply(state.slow_critic, feat[:-1]), bins)
    losses = ac_losses.make_actor_critic_losses(bins=bins, entropy_coef=ac.entropy)

    def loss_fn(ac_params: Params) -> tuple[Array, tuple[Array, Metrics]]:
        critic_logits = agent.critic.apply(ac_params["critic"], feat)  # [H+1, N, K]
        value = jax.lax.stop_gradient(dists.twohot_mean(critic_logits, bins))
        returns = ac_losses.lambda_return(
            reward.T, cont.T, value.T, discount=ac.discount, lam=ac.lam
        ).T  # [H, N]
        return_scale = ac_losses.update_return_scale(
            state.return_scale,
            returns,
            rate=ac.return_norm_rate,
            low=ac.return_norm_low,
            high=ac.return_norm_high,
        )
        raw = agent.actor.apply(ac_params["actor"], feat[:-1])
        entropy = heads.policy_entropy(raw, spec, ac)
        inputs = {
            "log_prob": heads.policy_log_prob(raw, samples, spec, ac),
            "entropy": entropy,
            "returns": returns,
            "value": value[:-1],
            "slow_value": slow_value,
            "weight": weight,
            "critic_logits": critic_logits[:-1],
            "return_scale": return_scale,
        }
        scales = ac.scales
        registry = losses
        if agent.actor_critic_losses:
            # Batch-major [N, H, ...] for user terms (the update runs time-major [H, N, ...]).
            swap = functools.partial(jnp.swapaxes, axis1=0, axis2=1)
            user_inputs = ac_losses.ActorCriticLossInputs(
                feat=swap(feat),
                action=swap(samples),
                actor_out=swap(raw),
                log_prob=swap(inputs["log_prob"]),
                entropy=swap(entropy),
                critic_logits=swap(inputs["critic_logits"]),
                value=swap(inputs["value"]),
                slow_value=swap(slow_value),
                returns=swap(returns),
                reward=swap(reward),
                cont=swap(cont),
                weight=swap(weight),
                return_scale=return_scale,
                bins=bins,
            )
            shape = (weight.shape[1], weight.shape[0])

            def adapt(name: str, term: extend.LossTerm) -> ac_losses.LossFn:
                def fn(inputs: Mapping[str, Array]) -> Array:
                    del inputs  # The term reads them (batch-major) from `user_inputs`.
                    value = term.fn(user_inputs)
                    return extend.check_term_output("actor-critic", name, value, [shape])

                return fn

            registry, scales = extend.extend_registry(
                losses, scales, agent.actor_critic_losses, adapt
            )
        total, metrics = ac_losses.actor_critic_loss(registry, scales, inputs)
        metrics.update(
            {
                "actor/entropy": jnp.mean(entropy),
                "return/mean": jnp.mean(returns),
                "return/scale": return_scale,
                "value/mean": jnp.mean(value),
                "imagine/reward_mean": jnp.mean(reward),
                "imagine/cont_mean": jnp.mean(cont),
                "imagine/weight_mean": jnp.mean(weight),
            }
        )
        return total, (return_scale, metrics)

    ac_params = {"actor": state.params["actor"], "critic": state.params["critic"]}
    grads, (return_scale, metrics) = jax.grad(loss_fn, has_aux=True)(ac_params)
    opts = agent.optimizers()
    new = {}
    for name in ("actor", "critic"):
        metrics[f"grad_norm/{name}"] = optax.global_norm(grads[name])
        updates, opt_state = opts[name].update(grads[name], state.opt_state[name], ac_params[name])
        new[name] = (optax.apply_updates(ac_params[name], updates), opt_state)
    rate = ac.slow_critic_rate
    slow_critic = jax.tree.map(
        lambda slow, fast: (1.0 - rate) * slow + rate * fast, state.slow_critic, new["critic"][0]
    )
    new_state = state.replace(
        params={**state.params, "actor": new["actor"][0], "critic": new["critic"][0]},
        opt_state={**state.opt_state, "actor": new["actor"][1], "critic": new["critic"][1]},
        slow_critic=slow_critic,
        return_scale=return_scale,
    )
    return new_state, metrics


def strided_starts(tree: Any, stride: int, offset: Array | int) -> Any:
    """Every ``stride``-th step along axis 1 from ``offset``: [B, T, ...] -> [B, T // stride, ...].

    Args:
        tree: arrays with leading [B, T] (posterior states, flags).
        stride: k >= 1 (static).
        offset: start index in [0, k) (may be traced).

    Returns:
        The same tree with steps offset, offset + k, ..., offset + (T // k - 1) k.
    """

    def take(x: Array) -> Array:
        count = x.shape[1] // stride
        if count < 1:
            raise ValueError(
                f"ActorCriticConfig.start_stride {stride} exceeds the window length {x.shape[1]}; "
                "use a stride <= seq_len"
            )
        span = jax.lax.dynamic_slice_in_dim(x, offset, (count - 1) * stride + 1, axis=1)
        return span[:, ::stride]

    return jax.tree.map(take, tree)


def _actor_critic_update(
    agent: WorldModelAgent,
    state: TrainState,
    world_model: Params,
    post_states: dict[str, Array],
    is_terminal: Array,
    key: Array,
) -> tuple[tuple[Params, Params], tuple[Params, Params], Params, Array, Metrics]:
    """:func:`imagine` from the [B, T] posteriors, then :func:`actor_critic_update`.

    Returns:
        ((actor, its opt state), (critic, its opt state), slow critic, return scale, metrics).
    """
    stride = agent.cfg.actor_critic.start_stride
    if stride > 1:
        # Every stride-th step from a random offset; only here is the key split, so stride 1
        # keeps the exact numerics (and random stream) of imagining from all B*T states.
        key, key_offset = jax.random.split(key)
        (post_states, is_terminal) = strided_starts(
            (post_states, is_terminal), stride, jax.random.randint(key_offset, (), 0, stride)
        )
    start = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), post_states)
    start_cont = 1.0 - is_terminal.reshape(-1).astype(jnp.float32)
    imagination = imagine(agent, world_model, state.params["actor"], start, start_cont, key)
    new, metrics = actor_critic_update(agent, state, imagination)
    return (
        (new.params["actor"], new.opt_state["actor"]),
        (new.params["critic"], new.opt_state["critic"]),
        new.slow_critic,
        new.return_scale,
        metrics,
    )


def _train_step(
    agent: WorldModelAgent, state: TrainState, batch: Batch, key: Array
) -> tuple[TrainState, Metrics]:
    """One world-model update, then one actor-critic update (un-jitted)."""
    _check_batch(agent, batch)
    key_wm, key_ac = jax.random.split(key)
    opts = agent.optimizers()
    params = state.params
    (_, (post_states, metrics)), grads = jax.value_and_grad(
        lambda p: _world_model_loss(agent, p, batch, key_wm), has_aux=True
    )(params["world_model"])
    metrics["grad_norm/world_model"] = optax.global_norm(grads)
    updates, wm_opt = opts["world_model"].update(
        grads, state.opt_state["world_model"], params["world_model"]
    )
    world_model = optax.apply_updates(params["world_model"], updates)
    (actor, actor_opt), (critic, critic_opt), slow_critic, return_scale, ac_metrics = (
        _actor_critic_update(agent, state, world_model, post_states, batch["is_terminal"], key_ac)
    )
    metrics.update(ac_metrics)
    # One flag the host loop can check for any non-finite loss or gradient.
    metrics["finite"] = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in metrics.values()]))
    new_state = TrainState(
        params={"world_model": world_model, "actor": actor, "critic": critic},
        opt_state={"world_model": wm_opt, "actor": actor_opt, "critic": critic_opt},
        slow_critic=slow_critic,
        return_scale=return_scale,
        step=state.step + 1,
        key=state.key,
    )
    return new_state, metrics


def make_train_step(
    agent: WorldModelAgent, *, updates_per_call: int = 1, jit: bool = True
) -> Callable[[TrainState, Batch, Array], tuple[TrainState, Metrics]]:
    """The train step ``(state, batch, key) -> (state, metrics)``.

    Args:
        agent: the networks.
        updates_per_call: k. With k > 1 every batch leaf has a leading [k] axis (stacked
            batches) and the k updates run in one ``lax.scan``; metrics are their means.
        jit: return ``jax.jit(step, donate_argnums=0)`` (the state is donated: do not reuse
            the state you pass in). ``False`` returns the pure function (for tracing tests).

    Returns:
        The step. Batches: see :mod:`hanoiworld_jax.types` (the observation under
        ``agent.obs_model.obs_key`` as float32). ``metrics["finite"]`` is False if any loss,
        gradient norm or statistic is NaN or infinite.
    """
    if updates_per_call < 1:
        raise ValueError(f"updates_per_call must be >= 1, got {updates_per_call}")

    def step(state: TrainState, batch: Batch, key: Array) -> tuple[TrainState, Metrics]:
        if updates_per_call == 1:
            return _train_step(agent, state, batch, key)
        keys = jax.random.split(key, updates_per_call)

        def body(carry: TrainState, inputs: tuple[Batch, Array]) -> tuple[TrainState, Metrics]:
            return _train_step(agent, carry, *inputs)

        state, metrics = jax.lax.scan(body, state, (batch, keys))
        finite = jnp.all(metrics.pop("finite"))
        metrics = jax.tree.map(jnp.mean, metrics)
        metrics["finite"] = finite
        return state, metrics

    return jax.jit(step, donate_argnums=0) if jit else step


def initial_carry(agent: WorldModelAgent, batch_size: int) -> dict[str, Any]:
    """The act function's carry before an episode: zeros (the first call passes is_first=True,
    which resets it to the RSSM's initial state).

    Returns:
        ``{"state": {"deter": [N, D], "stoch": [N, S, K]}, "prev_action": [N, A]}``.
    """
    cfg = agent.cfg.world_model
    return {
        "state": {
            "deter": jnp.zeros((batch_size, cfg.deter), jnp.float32),
            "stoch": jnp.zeros((batch_size, cfg.stoch, cfg.classes), jnp.float32),
        },
        "prev_action": jnp.zeros((batch_size, agent.action_spec.size), jnp.float32),
    }


def make_act_fn(
    agent: WorldModelAgent,
) -> Callable[..., tuple[dict[str, Any], Array]]:
    """The collector's policy: jitted ``(params, carry, obs, is_first, key, explore)``.

    Args (of the returned function):
        params: ``TrainState.params``.
        carry: from :func:`initial_carry` or the previous call.
        obs: [N, *obs_shape] this step's observations (HanoiWorld: embeddings [N, E]).
        is_first: [N] bool, o_t starts an episode (resets that row's state).
        key: PRNG key.
        explore: static; True samples from the policy, False takes its mode.

    Returns:
        (carry, action): int32 [N] (discrete) or float32 [N, A] in [-1, 1].
    """
    spec, ac = agent.action_spec, agent.cfg.actor_critic

    def act(
        params: Params,
        carry: dict[str, Any],
        obs: Array,
        is_first: Array,
        key: Array,
        explore: bool = True,
    ) -> tuple[dict[str, Any], Array]:
        key_obs, key_act = jax.random.split(key)
        world_model = params["world_model"]
        embed = agent.obs_model.encode(world_model["obs"], obs)
        state, _, _ = agent.rssm.obs_step(
            world_model["rssm"],
            carry["state"],
            carry["prev_action"],
            embed,
            jnp.asarray(is_first, bool),
            key_obs,
        )
        raw = agent.actor.apply(params["actor"], RSSM.features(state))
        if explore:
            vector, sample = heads.policy_sample(raw, key_act, spec, ac)
        else:
            vector, sample = heads.policy_mode(raw, spec, ac)
        action = sample if spec.discrete else vector
        return {"state": state, "prev_action": vector}, action

    return jax.jit(act, static_argnames="explore")
