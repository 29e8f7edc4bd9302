"""The VQ-VAE + ConvLSTM + PPO baseline (after Robine et al. 2020; device world).

Same tasks, frames, actions, rewards, replay, budgets and evaluation as the RSSM agents; what
differs is the agent:

- **Representation**: a VQ-VAE (:mod:`hanoiworld_jax.nets.vqvae`) on the 64x64 frame, an EMA
  codebook of K = 128 codes of dimension 32 over an 8x8 grid, commitment 0.25, straight-through
  gradients; reconstruction loss: mean squared pixel error in [-0.5, 0.5] space.
- **Dynamics**: two stacked ConvLSTM cells (:class:`~hanoiworld_jax.nets.convlstm.
  ConvLSTMDynamics`, 128 channels, 5x5 kernels, layer norm in ``paper``) on the codes and the
  broadcast one-hot action, predicting the next codes (a categorical per cell, NLL), the
  reward (MSE) and termination (Bernoulli NLL). Training on replayed sequences is teacher forced
  for the first ``context`` steps of every episode in the window and then reads its own
  sampled codes, as in Robine et al.
- **Policy**: PPO (:mod:`hanoiworld_jax.losses.ppo`: clip 0.1, GAE lambda 0.95, entropy 0.01,
  advantage normalisation) trained only on imagined rollouts. Each rollout starts from a real
  replayed frame, encoded, with the dynamics state the ConvLSTM built over the real frames
  before it (teacher forced); the policy reads the codes and the dynamics' hidden state.

One jitted train step = one world-model update (VQ-VAE + dynamics, one Adam step, then the
codebook's EMA step) and one PPO phase (rollout of ``starts`` x ``horizon`` imagined steps,
``ppo_epochs`` epochs of ``minibatches`` Adam steps), all scanned. Discrete actions only.

The ``quick`` preset is smaller than the paper's (32-channel 3x3 ConvLSTM, 15-step rollouts):
on the 2-core CPU the ``paper`` dynamics (128 channels, 5x5) cost about 0.7 GFLOP per grid step
and sample, i.e. ~1 TFLOP per world-model update at B16 x T32.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from hanoiworld_jax.agents.config import ActionSpec
from hanoiworld_jax.agents.dreamerv3 import scale_frames
from hanoiworld_jax.losses import ppo
from hanoiworld_jax.nets import convlstm, vqvae
from hanoiworld_jax.types import Batch

Array = jax.Array
Params = Any
Metrics = dict[str, Array]


def _require(condition: bool, name: str, message: str) -> None:
    if not condition:
        raise ValueError(f"VQAgentConfig.{name}: {message}")


@dataclasses.dataclass(frozen=True)
class VQAgentConfig:
    """Sizes and hyperparameters of the VQ-VAE + ConvLSTM + PPO agent."""

    depth: int = 32
    """VQ-VAE base channels (stages depth, 2 depth, 2 depth)."""
    num_codes: int = 128
    """K, codebook size."""
    code_dim: int = 32
    """D, code vector width."""
    commitment: float = 0.25
    """beta of the commitment loss."""
    codebook_decay: float = 0.99
    """EMA decay of the codebook."""
    channels: int = 128
    """Hidden channels of each ConvLSTM cell."""
    kernel: int = 5
    """ConvLSTM kernel size."""
    head_units: int = 256
    """Hidden width of the reward and termination heads."""
    context: int = 4
    """Teacher-forced steps at the start of every episode in a training window."""
    vq_frames: int = 0
    """Frames per update the VQ-VAE's reconstruction and commitment losses train on, drawn at
    random from the B*T replayed frames (0: all). Every frame is still encoded to give the
    dynamics their codes; this only bounds the encoder/decoder gradient's cost."""
    recon_scale: float = 1.0
    """Weight of the reconstruction loss."""
    reward_scale: float = 1.0
    """Weight of the reward MSE."""
    term_scale: float = 1.0
    """Weight of the termination NLL."""
    wm_lr: float = 3e-4
    """Adam learning rate of VQ-VAE and dynamics."""
    wm_grad_clip: float = 100.0
    """Global-norm clip of the world model's gradient."""
    policy_channels: int = 64
    """Conv channels of the policy torso."""
    policy_kernel: int = 5
    """Kernel of the policy torso's second conv."""
    policy_stride: int = 1
    """Stride of that conv."""
    policy_units: int = 512
    """Fully connected width of the policy torso."""
    starts: int = 16
    """Imagined rollouts per update (start states sampled from the replayed batch)."""
    horizon: int = 50
    """Imagined steps per rollout."""
    ppo_epochs: int = 4
    """PPO epochs over each rollout batch."""
    minibatches: int = 4
    """Minibatches per epoch (starts * horizon must divide evenly)."""
    discount: float = 0.99
    """gamma."""
    lam: float = 0.95
    """GAE lambda."""
    clip: float = 0.1
    """PPO ratio clip."""
    entropy: float = 0.01
    """Entropy coefficient."""
    value_coef: float = 0.5
    """Value-loss coefficient."""
    policy_lr: float = 2.5e-4
    """Adam learning rate of the policy."""
    policy_grad_clip: float = 0.5
    """Global-norm clip of the policy gradient."""
    batch_size: int = 16
    """B, replayed sequences per world-model update."""
    seq_len: int = 32
    """T, steps per replayed sequence."""
    frame_size: int = 64
    """Frame height and width."""

    def __post_init__(self) -> None:
        for name in (
            "depth", "num_codes", "code_dim", "channels", "kernel", "head_units", "policy_channels",
            "policy_kernel", "policy_stride", "policy_units", "starts", "horizon", "ppo_epochs",
            "minibatches", "batch_size", "seq_len",
        ):  # fmt: skip
            _require(getattr(self, name) >= 1, name, f"must be >= 1, got {getattr(self, name)}")
        _require(self.num_codes >= 2, "num_codes", "must be >= 2")
        _require(
            0 <= self.vq_frames <= self.batch_size * self.seq_len,
            "vq_frames",
            f"must be in [0, batch_size * seq_len = {self.batch_size * self.seq_len}]",
        )
        _require(self.context >= 1, "context", f"must be >= 1, got {self.context}")
        _require(0.0 < self.codebook_decay < 1.0, "codebook_decay", "must be in (0, 1)")
        _require(0.0 < self.discount <= 1.0, "discount", "must be in (0, 1]")
        _require(0.0 <= self.lam <= 1.0, "lam", "must be in [0, 1]")
        _require(self.clip > 0.0, "clip", "must be > 0")
        _require(self.frame_size % 8 == 0, "frame_size", "must be a multiple of 8")
        _require(
            (self.starts * self.horizon) % self.minibatches == 0,
            "minibatches",
            f"starts * horizon = {self.starts * self.horizon} must divide into {self.minibatches}",
        )

    @property
    def grid(self) -> tuple[int, int]:
        """The code grid (frame / 8)."""
        return (self.frame_size // 8, self.frame_size // 8)


VQ_PRESETS: dict[str, VQAgentConfig] = {
    "debug": VQAgentConfig(
        depth=4, num_codes=16, code_dim=4, channels=8, kernel=3, head_units=16, context=2,
        policy_channels=8, policy_kernel=3, policy_stride=2, policy_units=16, starts=4, horizon=4,
        ppo_epochs=2, minibatches=2, batch_size=2, seq_len=8, vq_frames=8,
    ),
    # CPU-sized (see the module docstring); the codebook, losses and PPO are the paper's.
    "quick": VQAgentConfig(
        depth=16, channels=32, kernel=3, head_units=128, policy_channels=32, policy_kernel=3,
        policy_stride=2, policy_units=256, starts=32, horizon=15, batch_size=16, seq_len=16,
        vq_frames=64,
    ),
    # Robine et al. 2020's sizes at an 8x8 grid: ConvLSTM 128 x 5x5, policy 64 x 5x5 + FC 512,
    # 16 rollouts of 50 steps, 4 epochs.
    "paper": VQAgentConfig(),
}  # fmt: skip
VQ_PRESETS["long"] = VQ_PRESETS["quick"]  # the long run preset changes the schedule only
VQ_PRESETS["long-x4"] = VQ_PRESETS["quick"]  # long-x4: the schedule and action repeat only
"""Named sizes, matching :data:`hanoiworld_jax.agents.config.PRESETS` by name."""


def vq_config(name: str) -> VQAgentConfig:
    """The named preset ("debug", "quick" or "paper")."""
    if name not in VQ_PRESETS:
        raise ValueError(f"unknown vqvae preset {name!r}; choose one of {sorted(VQ_PRESETS)}")
    return VQ_PRESETS[name]


@dataclasses.dataclass(frozen=True)
class VQAgent:
    """The networks of the baseline.

    Attributes:
        cfg: sizes and hyperparameters.
        action_spec: must be discrete.
    """

    cfg: VQAgentConfig
    action_spec: ActionSpec
    obs_key: str = "frame"

    def __post_init__(self) -> None:
        if not self.action_spec.discrete:
            raise ValueError(
                "the vqvae agent (PPO with a categorical policy) takes discrete actions only; "
                "use --action discrete"
            )

    @property
    def encoder(self) -> vqvae.VQEncoder:
        return vqvae.VQEncoder(self.cfg.depth, self.cfg.code_dim)

    @property
    def decoder(self) -> vqvae.VQDecoder:
        return vqvae.VQDecoder(self.cfg.depth)

    @property
    def dynamics(self) -> convlstm.ConvLSTMDynamics:
        c = self.cfg
        return convlstm.ConvLSTMDynamics(c.channels, c.kernel, c.num_codes, c.head_units)

    @property
    def policy(self) -> convlstm.ConvPolicy:
        c = self.cfg
        return convlstm.ConvPolicy(
            c.policy_channels, c.policy_kernel, c.policy_stride, c.policy_units,
            self.action_spec.size,
        )  # fmt: skip

    def optimizers(self) -> dict[str, optax.GradientTransformation]:
        """Adam with global-norm clipping for the world model and for the policy."""
        c = self.cfg

        def make(clip: float, lr: float) -> optax.GradientTransformation:
            return optax.flatten(optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr)))

        return {
            "world_model": make(c.wm_grad_clip, c.wm_lr),
            "policy": make(c.policy_grad_clip, c.policy_lr),
        }

    def zero_state(self, batch: int) -> convlstm.LSTMState:
        return convlstm.zero_state(batch, self.cfg.grid, self.cfg.channels)

    def one_hot(self, action: Array) -> Array:
        return jax.nn.one_hot(action, self.action_spec.size, dtype=jnp.float32)


class VQTrainState(flax.struct.PyTreeNode):
    """Everything a resumed run needs (orbax-saveable pytree).

    Attributes:
        params: ``{"world_model": {"encoder", "decoder", "dynamics"}, "codebook": Codebook,
            "policy": ...}``; the codebook is updated by its EMA, not by an optimiser.
        opt_state: optimiser states keyed ``world_model`` and ``policy``.
        step: [] int32 completed updates.
        key: [2] uint32 root key of the run.
    """

    params: Params
    opt_state: Params
    step: Array
    key: Array


def init_state(agent: VQAgent, key: Array) -> VQTrainState:
    """Fresh parameters, codebook and optimiser states (jitted once per agent)."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return _init_state_jit(agent, key)


@functools.partial(jax.jit, static_argnums=0)
def _init_state_jit(agent: VQAgent, key: Array) -> VQTrainState:
    c = agent.cfg
    k_enc, k_dec, k_dyn, k_pol, k_code, k_root = jax.random.split(key, 6)
    frame = jnp.zeros((1, c.frame_size, c.frame_size, 3), jnp.float32)
    codes = jnp.zeros((1,) + c.grid + (c.code_dim,), jnp.float32)
    hidden = jnp.zeros((1,) + c.grid + (c.channels,), jnp.float32)
    action = jnp.zeros((1, agent.action_spec.size), jnp.float32)
    world_model = {
        "encoder": agent.encoder.init(k_enc, frame),
        "decoder": agent.decoder.init(k_dec, codes),
        "dynamics": agent.dynamics.init(k_dyn, agent.zero_state(1), codes, action),
    }
    params = {
        "world_model": world_model,
        "codebook": vqvae.init_codebook(k_code, c.num_codes, c.code_dim),
        "policy": agent.policy.init(k_pol, codes, hidden),
    }
    opts = agent.optimizers()
    opt_state = {name: opts[name].init(params[name]) for name in opts}
    return VQTrainState(params, opt_state, jnp.zeros((), jnp.int32), k_root)


def _check_batch(agent: VQAgent, batch: Batch) -> None:
    needed = ("frame", "action", "reward", "is_first", "is_terminal")
    missing = [k for k in needed if k not in batch]
    if missing:
        raise ValueError(f"batch is missing keys {missing}; a vqvae batch needs {list(needed)}")
    shape = batch["is_first"].shape
    size = agent.cfg.frame_size
    if len(shape) != 2 or tuple(batch["frame"].shape) != shape + (size, size, 3):
        raise ValueError(
            f"batch['frame'] must be [B, T, {size}, {size}, 3] with is_first [B, T]; got "
            f"{tuple(batch['frame'].shape)} and {shape}"
        )
    if batch["action"].shape != shape:
        raise ValueError(f"actions must be int [B, T] = {shape}, got {batch['action'].shape}")


def observe_dynamics(
    agent: VQAgent,
    dyn_params: Params,
    embedding: Array,
    indices: Array,
    action: Array,
    is_first: Array,
    key: Array,
    *,
    context: int | None,
) -> tuple[dict[str, Array], convlstm.LSTMState]:
    """Runs the ConvLSTM over replayed windows (time-major scan).

    Args:
        dyn_params: the dynamics' parameters.
        embedding: [K, D] codebook (constant).
        indices: int [B, T, h, w] real codes of the frames.
        action: int [B, T] a_t.
        is_first: bool [B, T] (the state resets there).
        key: for sampling the model's own codes.
        context: teacher-forced steps per episode; after them the input is the code sampled
            from the previous step's prediction. ``None``: always teacher forced.

    Returns:
        (outputs, states_before): outputs of every step t (predicting t+1), batch-major
        ``code_logits`` [B, T, h, w, K], ``reward`` [B, T], ``term_logit`` [B, T]; and the
        dynamics state *before* reading step t, each leaf [B, T, h, w, C].
    """
    batch = indices.shape[0]
    embedding = jax.lax.stop_gradient(embedding)
    swap = functools.partial(jnp.swapaxes, axis1=0, axis2=1)
    inputs = (
        swap(indices),
        swap(agent.one_hot(action)),
        swap(is_first),
        jax.random.split(key, indices.shape[1]),
    )

    def step(carry: Any, inp: Any) -> tuple[Any, Any]:
        state, prev_logits, since_reset = carry
        idx_t, act_t, first_t, key_t = inp
        state = convlstm.reset_state(state, first_t)
        since_reset = jnp.where(first_t, 0, since_reset)
        if context is None:
            idx_in = idx_t
        else:
            sampled = jax.random.categorical(key_t, jax.lax.stop_gradient(prev_logits))
            forced = (since_reset < context)[:, None, None]
            idx_in = jnp.where(forced, idx_t, sampled)
        new_state, out = agent.dynamics.apply(dyn_params, state, embedding[idx_in], act_t)
        return (new_state, out["code_logits"], since_reset + 1), (out, state)

    grid = agent.cfg.grid
    init = (
        agent.zero_state(batch),
        jnp.zeros((batch,) + grid + (agent.cfg.num_codes,), jnp.float32),
        jnp.zeros((batch,), jnp.int32),
    )
    _, (outputs, states) = jax.lax.scan(step, init, inputs)
    return jax.tree.map(swap, outputs), jax.tree.map(swap, states)


def dynamics_losses(
    outputs: dict[str, Array], indices: Array, batch: Batch
) -> tuple[Array, Array, Array, Array]:
    """Per-window losses of the dynamics' predictions of step t+1 from step t.

    Args:
        outputs: :func:`observe_dynamics`'s outputs [B, T, ...].
        indices: int [B, T, h, w] real codes.
        batch: ``reward`` [B, T], ``is_first``, ``is_terminal``.

    Returns:
        (code_nll, reward_mse, term_nll, code_accuracy), each a mean over the valid pairs
        (t, t+1) of the same episode (``is_first[t+1]`` is False); code NLL and accuracy also
        average over grid cells.
    """
    valid = 1.0 - batch["is_first"][:, 1:].astype(jnp.float32)  # [B, T-1]
    count = jnp.maximum(jnp.sum(valid), 1.0)
    logits = outputs["code_logits"][:, :-1]
    target = indices[:, 1:]
    log_probs = jax.nn.log_softmax(logits)
    nll = -jnp.take_along_axis(log_probs, target[..., None], axis=-1)[..., 0]
    correct = (jnp.argmax(logits, axis=-1) == target).astype(jnp.float32)
    per_cell = lambda x: jnp.sum(jnp.mean(x, axis=(-2, -1)) * valid) / count  # noqa: E731
    reward = batch["reward"][:, 1:].astype(jnp.float32)
    reward_mse = jnp.sum((outputs["reward"][:, :-1] - reward) ** 2 * valid) / count
    term = batch["is_terminal"][:, 1:].astype(jnp.float32)
    term_logit = outputs["term_logit"][:, :-1]
    term_nll = optax.sigmoid_binary_cross_entropy(term_logit, term)
    return per_cell(nll), reward_mse, jnp.sum(term_nll * valid) / count, per_cell(correct)


def _world_model_loss(
    agent: VQAgent, wm_params: Params, codebook: vqvae.Codebook, batch: Batch, key: Array
) -> tuple[Array, tuple[Array, Array, Metrics]]:
    c = agent.cfg
    key_dyn, key_vq = jax.random.split(key)
    frames = scale_frames(batch["frame"])
    if c.vq_frames:
        # Codes of every frame for the dynamics (no gradient), VQ-VAE losses on a subset.
        latents = agent.encoder.apply(jax.lax.stop_gradient(wm_params["encoder"]), frames)
        indices = vqvae.nearest_code(codebook.embedding, latents)
        flat = frames.reshape((-1,) + frames.shape[2:])
        pick = jax.random.choice(key_vq, flat.shape[0], (c.vq_frames,), replace=False)
        sub_latents = agent.encoder.apply(wm_params["encoder"], flat[pick])
        quantized, _, commitment = vqvae.quantize(codebook.embedding, sub_latents)
        recon_loss = jnp.mean(
            (agent.decoder.apply(wm_params["decoder"], quantized) - flat[pick]) ** 2
        )
        latents = jax.lax.stop_gradient(latents)
    else:
        latents = agent.encoder.apply(wm_params["encoder"], frames)  # [B, T, h, w, D]
        quantized, indices, commitment = vqvae.quantize(codebook.embedding, latents)
        recon = agent.decoder.apply(wm_params["decoder"], quantized)
        recon_loss = jnp.mean((recon - frames) ** 2)
    outputs, _ = observe_dynamics(
        agent, wm_params["dynamics"], codebook.embedding, indices, batch["action"],
        batch["is_first"], key_dyn, context=c.context,
    )  # fmt: skip
    code_nll, reward_mse, term_nll, accuracy = dynamics_losses(outputs, indices, batch)
    total = (
        c.recon_scale * recon_loss
        + c.commitment * commitment
        + code_nll
        + c.reward_scale * reward_mse
        + c.term_scale * term_nll
    )
    metrics = {
        "vq/recon_mse": recon_loss,
        "vq/commitment": commitment,
        "vq/perplexity": vqvae.perplexity(indices, c.num_codes),
        "dynamics/code_nll": code_nll,
        "dynamics/code_accuracy": accuracy,
        "dynamics/reward_mse": reward_mse,
        "dynamics/term_nll": term_nll,
        "world_model/loss": total,
    }
    return total, (latents, indices, metrics)


def imagine(
    agent: VQAgent,
    params: Params,
    start_state: convlstm.LSTMState,
    start_codes: Array,
    key: Array,
) -> dict[str, Array]:
    """Imagined rollouts of the current policy in the world model (no gradients).

    Args:
        params: ``VQTrainState.params``.
        start_state: dynamics state before the start frame, leaves [N, h, w, C].
        start_codes: int [N, h, w] the start frame's codes.
        key: sampling actions and next codes.

    Returns:
        Time-major ``codes`` int [H, N, h, w], ``hidden`` [H, N, h, w, C] (the policy's inputs),
        ``action`` [H, N], ``log_prob`` [H, N], ``value`` [H, N], ``reward`` [H, N], ``cont``
        [H, N] (1 - p(terminal) of step t -> t+1), and ``bootstrap`` [N] = V(s_H).
    """
    embedding = params["codebook"].embedding
    wm = params["world_model"]

    def step(carry: Any, key_t: Array) -> tuple[Any, dict[str, Array]]:
        state, idx = carry
        key_a, key_z = jax.random.split(key_t)
        hidden = state[-1][1]
        logits, value = agent.policy.apply(params["policy"], embedding[idx], hidden)
        action = jax.random.categorical(key_a, logits)
        log_prob = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], -1)[:, 0]
        state, out = agent.dynamics.apply(
            wm["dynamics"], state, embedding[idx], agent.one_hot(action)
        )
        next_idx = jax.random.categorical(key_z, out["code_logits"])
        record = {
            "codes": idx,
            "hidden": hidden,
            "action": action,
            "log_prob": log_prob,
            "value": value,
            "reward": out["reward"],
            "cont": 1.0 - jax.nn.sigmoid(out["term_logit"]),
        }
        return (state, next_idx), record

    keys = jax.random.split(key, agent.cfg.horizon)
    (state, idx), traj = jax.lax.scan(step, (start_state, start_codes), keys)
    _, bootstrap = agent.policy.apply(params["policy"], embedding[idx], state[-1][1])
    traj = jax.lax.stop_gradient(traj)
    traj["bootstrap"] = jax.lax.stop_gradient(bootstrap)
    return traj


def _ppo_update(
    agent: VQAgent, params: Params, opt_state: Params, traj: dict[str, Array], key: Array
) -> tuple[Params, Params, Metrics]:
    """``ppo_epochs`` x ``minibatches`` Adam steps on one batch of imagined rollouts."""
    c = agent.cfg
    adv, returns = ppo.gae(
        traj["reward"], traj["cont"], traj["value"], traj["bootstrap"],
        discount=c.discount, lam=c.lam,
    )  # fmt: skip
    # Probability of still being alive at step t (1 at the start): later steps weigh less.
    alive = jnp.concatenate(
        [jnp.ones_like(traj["cont"][:1]), jnp.cumprod(traj["cont"][:-1], axis=0)], axis=0
    )
    adv = ppo.normalize_advantages(adv, alive)
    embedding = params["codebook"].embedding
    flat = {
        "codes": traj["codes"],
        "hidden": traj["hidden"],
        "action": traj["action"],
        "log_prob": traj["log_prob"],
        "advantage": adv,
        "returns": returns,
        "weight": alive,
    }
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), flat)
    total = c.starts * c.horizon
    size = total // c.minibatches
    perms = jax.vmap(lambda k: jax.random.permutation(k, total))(
        jax.random.split(key, c.ppo_epochs)
    ).reshape(c.ppo_epochs * c.minibatches, size)
    loss_cfg = ppo.PPOLossConfig(clip=c.clip, value_coef=c.value_coef, entropy_coef=c.entropy)
    opt = agent.optimizers()["policy"]

    def loss_fn(policy_params: Params, mb: dict[str, Array]) -> tuple[Array, Metrics]:
        logits, value = agent.policy.apply(policy_params, embedding[mb["codes"]], mb["hidden"])
        return ppo.ppo_loss(
            logits, value, mb["action"], mb["log_prob"], mb["advantage"], mb["returns"],
            mb["weight"], loss_cfg,
        )  # fmt: skip

    def body(carry: Any, index: Array) -> tuple[Any, Metrics]:
        policy_params, state = carry
        mb = jax.tree.map(lambda x: x[index], flat)
        grads, metrics = jax.grad(loss_fn, has_aux=True)(policy_params, mb)
        metrics["grad_norm/policy"] = optax.global_norm(grads)
        updates, state = opt.update(grads, state, policy_params)
        return (optax.apply_updates(policy_params, updates), state), metrics

    (policy_params, opt_state), metrics = jax.lax.scan(body, (params["policy"], opt_state), perms)
    metrics = jax.tree.map(jnp.mean, metrics)
    metrics.update(
        {
            "imagine/reward_mean": jnp.mean(traj["reward"]),
            "imagine/cont_mean": jnp.mean(traj["cont"]),
            "imagine/return_mean": jnp.mean(returns),
            "imagine/value_mean": jnp.mean(traj["value"]),
        }
    )
    return policy_params, opt_state, metrics


def _train_step(
    agent: VQAgent, state: VQTrainState, batch: Batch, key: Array
) -> tuple[VQTrainState, Metrics]:
    """World-model update, codebook EMA step, then a PPO phase in imagination (un-jitted)."""
    _check_batch(agent, batch)
    c = agent.cfg
    key_wm, key_tf, key_start, key_roll, key_ppo = jax.random.split(key, 5)
    params = state.params
    codebook = params["codebook"]
    opts = agent.optimizers()
    grads, (latents, indices, metrics) = jax.grad(
        lambda p: _world_model_loss(agent, p, codebook, batch, key_wm), has_aux=True
    )(params["world_model"])
    metrics["grad_norm/world_model"] = optax.global_norm(grads)
    updates, wm_opt = opts["world_model"].update(
        grads, state.opt_state["world_model"], params["world_model"]
    )
    world_model = optax.apply_updates(params["world_model"], updates)
    codebook = vqvae.ema_update(codebook, latents, indices, decay=c.codebook_decay)
    # Start states: the updated dynamics run teacher forced over the real window; a start is any
    # non-terminal step, with the state built from the real frames before it.
    _, states = observe_dynamics(
        agent, world_model["dynamics"], codebook.embedding, indices, batch["action"],
        batch["is_first"], key_tf, context=None,
    )  # fmt: skip
    states = jax.lax.stop_gradient(states)
    weight = 1.0 - batch["is_terminal"].reshape(-1).astype(jnp.float32)
    starts = jax.random.choice(
        key_start, weight.shape[0], (c.starts,), p=weight / jnp.maximum(jnp.sum(weight), 1.0)
    )
    pick = lambda x: x.reshape((-1,) + x.shape[2:])[starts]  # noqa: E731
    new_params = {"world_model": world_model, "codebook": codebook, "policy": params["policy"]}
    traj = imagine(agent, new_params, jax.tree.map(pick, states), pick(indices), key_roll)
    policy, policy_opt, ppo_metrics = _ppo_update(
        agent, new_params, state.opt_state["policy"], traj, key_ppo
    )
    metrics.update(ppo_metrics)
    metrics["finite"] = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in metrics.values()]))
    new_params["policy"] = policy
    new_state = VQTrainState(
        params=new_params,
        opt_state={"world_model": wm_opt, "policy": policy_opt},
        step=state.step + 1,
        key=state.key,
    )
    return new_state, metrics


def make_train_step(
    agent: VQAgent, *, jit: bool = True
) -> Callable[[VQTrainState, Batch, Array], tuple[VQTrainState, Metrics]]:
    """The train step ``(state, batch, key) -> (state, metrics)``, jitted with the state donated.

    Batches: ``frame`` uint8 [B, T, 64, 64, 3], ``action`` int32 [B, T], ``reward``,
    ``is_first``, ``is_terminal`` [B, T]. ``metrics["finite"]`` is False if any is NaN/inf.
    """

    def step(state: VQTrainState, batch: Batch, key: Array) -> tuple[VQTrainState, Metrics]:
        return _train_step(agent, state, batch, key)

    return jax.jit(step, donate_argnums=0) if jit else step


def initial_carry(agent: VQAgent, batch_size: int) -> dict[str, Any]:
    """The act function's first carry: the zero ConvLSTM state ``{"lstm": ((c, h), (c, h))}``."""
    return {"lstm": agent.zero_state(batch_size)}


def make_act_fn(agent: VQAgent) -> Callable[..., tuple[dict[str, Any], Array]]:
    """The collector's policy: jitted ``(params, carry, obs, is_first, key, explore)``.

    ``obs`` are uint8 frames [N, 64, 64, 3]. The policy reads the frame's codes and the
    dynamics state before it; then the dynamics read (codes, action) for the next call.
    Returns (carry, int32 [N] actions): sampled when ``explore`` (static), else the argmax.
    """

    def act(
        params: Params,
        carry: dict[str, Any],
        obs: Array,
        is_first: Array,
        key: Array,
        explore: bool = True,
    ) -> tuple[dict[str, Any], Array]:
        state = convlstm.reset_state(carry["lstm"], jnp.asarray(is_first, bool))
        wm, embedding = params["world_model"], params["codebook"].embedding
        latents = agent.encoder.apply(wm["encoder"], scale_frames(obs))
        codes = embedding[vqvae.nearest_code(embedding, latents)]
        logits, _ = agent.policy.apply(params["policy"], codes, state[-1][1])
        if explore:
            action = jax.random.categorical(key, logits)
        else:
            action = jnp.argmax(logits, axis=-1)
        action = action.astype(jnp.int32)
        state, _ = agent.dynamics.apply(wm["dynamics"], state, codes, agent.one_hot(action))
        return {"lstm": state}, action

    return jax.jit(act, static_argnames="explore")


def make_agent(cfg: VQAgentConfig, action_spec: ActionSpec) -> VQAgent:
    """The baseline for a config (e.g. ``vq_config("quick")``) and a discrete action space."""
    return VQAgent(cfg=cfg, action_spec=action_spec)
