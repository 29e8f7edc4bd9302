"""``hanoiworld imagine``: what the world model imagines beside what happens (host loop).

For a trained RSSM agent (HanoiWorld or DreamerV3) of a run directory, on held-out episodes
driven by its greedy policy:

1. the posterior states of the real episode (:meth:`RSSM.observe` over its observations);
2. every ``horizon`` steps a restart: from the posterior state at t0, the prior rolled
   open-loop for ``horizon`` steps (the prior's mode z at each step, so a rollout is the model's
   most likely future) under the *real* actions a_t0.., and separately under the *actor's own*
   (greedy) actions at the imagined states;
3. the imagined states as frames: DreamerV3 through its own decoder; HanoiWorld, which has no
   pixel decoder, through a *probe decoder* (a transposed-CNN from the RSSM feature to the 64x64
   frame) trained here on the posterior features of other episodes (``probe_episodes``, their
   own seeds) with the world model frozen: its loss sees the features as constants and its
   optimiser holds only its own parameters, so it can never change the agent;
4. the reward and continue heads on the imagined states.

Writes into ``out`` (default ``<run_dir>/imagine``):

- ``episode_<i>.mp4``: per step, real frame | imagined under the real actions | imagined under
  the actor's actions (both from the last restart), and underneath the real reward, the reward
  predicted on the imagined states (both action sources) and the continue probability, with a
  cursor at the current step;
- ``imagination_error.png`` and ``imagine_summary.json``: per horizon step k (0 = the
  posterior's own reconstruction), the frame MSE of the imagination under the real actions
  against the real frame, that of "nothing moves" (the restart's frame kept), and the absolute
  reward error, averaged over all restarts of all episodes.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from hanoiworld_jax.nets import dists, heads
from hanoiworld_jax.nets.rssm import RSSM

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class ImagineConfig:
    """Videos of what a trained RSSM agent imagines beside what happens, and the error of its
    imagination against the horizon."""

    run_dir: Path
    """The run directory (a HanoiWorld or DreamerV3 run of `hanoiworld train`)."""
    episodes: int = 2
    """Held-out episodes to imagine (one video each)."""
    horizon: int = 15
    """Open-loop steps after each restart (the actor-critic's imagination horizon is 15)."""
    seed: int = 300_000
    """First episode seed (the final evaluation uses 100000.., the learning curve 200000..)."""
    checkpoint: Literal["final", "selected"] = "final"
    """Which agent: the final checkpoint or the selected one (evaluate --checkpoint)."""
    max_steps: int | None = None
    """Cut each episode after this many steps (default: whole episodes)."""
    probe_episodes: int = 4
    """HanoiWorld: episodes (seeds seed + 10000..) whose frames train the probe decoder."""
    probe_steps: int = 500
    """HanoiWorld: probe decoder updates (batch 32, Adam 1e-3)."""
    probe_depth: int = 16
    """HanoiWorld: the probe decoder's base channels."""
    fps: int = 5
    """Frames per second of the videos."""
    out: Path | None = None
    """Output directory (default: <run_dir>/imagine)."""

    def __post_init__(self) -> None:
        for name in ("episodes", "horizon", "probe_episodes", "probe_steps", "probe_depth", "fps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps < 2:
            raise ValueError(f"max_steps must be >= 2 (or unset), got {self.max_steps}")
        if self.checkpoint not in ("final", "selected"):
            raise ValueError(f"checkpoint must be 'final' or 'selected', got {self.checkpoint!r}")

    @property
    def out_dir(self) -> Path:
        """Where the videos and figures go."""
        return Path(self.out) if self.out is not None else Path(self.run_dir) / "imagine"


# ----------------------------------------------------------------------------- episodes (host)


def record_episode(trained: Any, env: Any, seed: int, max_steps: int | None) -> dict[str, Any]:
    """One episode under the agent's greedy policy, as the world model reads it.

    Returns:
        ``frame`` uint8 [T, 64, 64, 3] (o_0 .. o_{T-1}), ``obs`` [T, ...] what the agent reads
        (embeddings or frames), ``action`` [T] (a_t chosen at o_t; the last is 0, never taken),
        ``reward`` [T] (r_t received on arriving at o_t; r_0 = 0), ``is_terminal`` [T].
    """
    from hanoiworld_jax.agents.registry import agent_module
    from hanoiworld_jax.encoder.clips import FrameHistory
    from hanoiworld_jax.training.policies import AgentPolicy

    agent, obs_pipe = trained.agent, trained.obs
    act_fn = agent_module(agent).make_act_fn(agent)
    policy = AgentPolicy(
        agent, act_fn, trained.state.params, 1, jax.random.PRNGKey(seed), explore=False
    )
    history = FrameHistory(obs_pipe.clip_frames)
    history.reset()
    frame, _ = env.reset(seed=seed)
    frames, inputs, actions, rewards, terminal = [np.asarray(frame)], [], [], [0.0], [False]
    first, truncated = True, False
    while True:
        clip = history.clips(np.asarray(frame)[None], np.array([first]))
        x = obs_pipe.frames_to_obs(clip)
        inputs.append(np.asarray(x[0]))
        done = terminal[-1] or truncated or len(frames) == max_steps
        if done:
            action = np.zeros_like(actions[-1]) if actions else 0
            actions.append(action)
            break
        action = policy(x, np.array([first]))[0]
        actions.append(np.asarray(action))
        first = False
        step_action = int(action) if np.ndim(action) == 0 else np.asarray(action, np.float32)
        frame, reward, term, truncated, _ = env.step(step_action)
        frames.append(np.asarray(frame))
        rewards.append(float(reward))
        terminal.append(bool(term))
    return {
        "frame": np.stack(frames).astype(np.uint8),
        "obs": np.stack(inputs),
        "action": np.stack(actions),
        "reward": np.asarray(rewards, np.float32),
        "is_terminal": np.asarray(terminal, bool),
    }


# ------------------------------------------------------------------ world-model functions (device)


@functools.partial(jax.jit, static_argnums=0)
def _posterior_features(agent: Any, world_model: Any, obs: Any, action: Any, key: Any) -> Any:
    """[1, T, ...] observations and actions -> (posterior states, features [1, T, F])."""
    embed = agent.obs_model.encode(world_model["obs"], obs)
    is_first = jnp.zeros(action.shape[:2], bool).at[:, 0].set(True)
    states, _, _ = agent.rssm.observe(
        world_model["rssm"], embed, agent.action_vector(action), is_first, key
    )
    return states, RSSM.features(states)


def _mode_step(agent: Any, world_model: Any, state: Any, action_vec: Any) -> Any:
    """One prior step with z the mode of p(z | h): the next state (leading [N])."""
    state, prior = agent.rssm.img_step(
        world_model["rssm"], state, action_vec, jax.random.PRNGKey(0)
    )
    mode = jax.nn.one_hot(jnp.argmax(prior, -1), prior.shape[-1], dtype=jnp.float32)
    return {"deter": state["deter"], "stoch": mode}


@functools.partial(jax.jit, static_argnums=0)
def _open_loop(agent: Any, world_model: Any, start: Any, actions: Any) -> Any:
    """From start states [N] under given actions [N, H(, A)]: features [N, H, F] of the H
    imagined states after them."""

    def step(state: Any, action: Any) -> Any:
        state = _mode_step(agent, world_model, state, agent.action_vector(action))
        return state, RSSM.features(state)

    _, feats = jax.lax.scan(step, start, jnp.swapaxes(actions, 0, 1))
    return jnp.swapaxes(feats, 0, 1)


@functools.partial(jax.jit, static_argnums=(0, 4))
def _actor_loop(agent: Any, world_model: Any, actor: Any, start: Any, horizon: int) -> Any:
    """From start states [N] under the actor's greedy actions: (features [N, H, F] of the H
    imagined states, the actions [N, H(, A)] that led to them)."""
    spec, ac = agent.action_spec, agent.cfg.actor_critic

    def step(state: Any, _: Any) -> Any:
        raw = agent.actor.apply(actor, RSSM.features(state))
        vector, sample = heads.policy_mode(raw, spec, ac)
        state = _mode_step(agent, world_model, state, vector)
        return state, (RSSM.features(state), sample if spec.discrete else vector)

    _, (feats, actions) = jax.lax.scan(step, start, None, length=horizon)
    return jnp.swapaxes(feats, 0, 1), jnp.swapaxes(actions, 0, 1)


@functools.partial(jax.jit, static_argnums=0)
def _heads(agent: Any, world_model: Any, feat: Any) -> Any:
    """Reward mean and continue probability of features [..., F]."""
    reward = dists.twohot_mean(agent.reward_head.apply(world_model["reward"], feat), agent.bins)
    return reward, jax.nn.sigmoid(agent.cont_head.apply(world_model["cont"], feat))


# ---------------------------------------------------------------------- decoders (device, host)


def _to_uint8(decoded: Any) -> np.ndarray:
    """Decoder output in [-0.5, 0.5] space -> uint8 frames."""
    return np.clip((np.asarray(decoded, np.float32) + 0.5) * 255.0, 0, 255).astype(np.uint8)


class ProbeDecoder:
    """RSSM feature [..., F] -> 64x64 frame, trained with the world model frozen.

    Args:
        feat_dim: F.
        depth: the decoder's base channels.
        seed: initialisation and batch order.
    """

    def __init__(self, feat_dim: int, depth: int, seed: int = 0) -> None:
        import optax

        from hanoiworld_jax.nets.conv import ConvDecoder

        self.module = ConvDecoder(depth, 4, (64, 64, 3))
        self.params = self.module.init(jax.random.PRNGKey(seed), np.zeros((1, feat_dim)))
        self.optimizer = optax.adam(1e-3)
        self.opt_state = self.optimizer.init(self.params)
        self.rng = np.random.default_rng(seed)
        module, optimizer = self.module, self.optimizer

        def loss_fn(params: Any, feat: Any, frame: Any) -> Any:
            target = frame.astype(jnp.float32) / 255.0 - 0.5
            # The features are inputs, not a function of any world-model parameter: no
            # gradient can reach the agent from here.
            feat = jax.lax.stop_gradient(feat)
            return jnp.mean((module.apply(params, feat) - target) ** 2)

        def update(params: Any, opt_state: Any, feat: Any, frame: Any) -> Any:
            loss, grads = jax.value_and_grad(loss_fn)(params, feat, frame)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return optax.apply_updates(params, updates), opt_state, loss

        self._update = jax.jit(update)
        self._apply = jax.jit(module.apply)

    def fit(self, feats: np.ndarray, frames: np.ndarray, steps: int, batch: int = 32) -> list:
        """``steps`` Adam updates on random batches of (feature [N, F], frame [N, 64, 64, 3]);
        returns the losses."""
        losses = []
        for _ in range(steps):
            idx = self.rng.integers(0, len(feats), size=min(batch, len(feats)))
            self.params, self.opt_state, loss = self._update(
                self.params, self.opt_state, feats[idx], frames[idx]
            )
            losses.append(float(loss))
        return losses

    def decode(self, feat: Any) -> np.ndarray:
        """[..., F] -> uint8 [..., 64, 64, 3]."""
        feat = np.asarray(feat, np.float32)
        lead = feat.shape[:-1]
        out = self._apply(self.params, feat.reshape(-1, feat.shape[-1]))
        return _to_uint8(out).reshape(lead + (64, 64, 3))


# ------------------------------------------------------------------------------ the analysis


def imagine_episode(
    trained: Any, episode: dict[str, Any], horizon: int, decode: Any, key: Any
) -> dict[str, Any]:
    """The posterior and the restarts of one recorded episode.

    Returns (T steps, S restarts at t0 = 0, H, 2H, .. < T - 1):
        ``starts`` [S]; ``post_frame`` [T, 64, 64, 3] (the posterior decoded); ``post_reward``,
        ``post_cont`` [T]; per restart ``real_frame``/``actor_frame`` [S, H, 64, 64, 3],
        ``real_reward``/``actor_reward``, ``real_cont``/``actor_cont`` [S, H] (index k - 1 is
        the state k steps after t0) and ``actor_action`` [S, H(, A)].
    """
    params = trained.state.params
    world_model, agent = params["world_model"], trained.agent
    obs = jnp.asarray(episode["obs"])[None]
    action = jnp.asarray(episode["action"])[None]
    states, feat = _posterior_features(agent, world_model, obs, action, key)
    steps = len(episode["reward"])
    starts = np.arange(0, steps - 1, horizon)
    start = jax.tree.map(lambda x: x[0, starts], states)
    padded = np.concatenate(
        [
            episode["action"],
            np.zeros((horizon,) + episode["action"].shape[1:], episode["action"].dtype),
        ]
    )
    real_actions = np.stack([padded[t0 : t0 + horizon] for t0 in starts])
    real_feat = _open_loop(agent, world_model, start, jnp.asarray(real_actions))
    actor_feat, actor_action = _actor_loop(agent, world_model, params["actor"], start, horizon)
    post_reward, post_cont = _heads(agent, world_model, feat[0])
    real_reward, real_cont = _heads(agent, world_model, real_feat)
    actor_reward, actor_cont = _heads(agent, world_model, actor_feat)
    return {
        "starts": starts,
        "post_frame": decode(feat[0]),
        "post_reward": np.asarray(post_reward),
        "post_cont": np.asarray(post_cont),
        "real_frame": decode(real_feat),
        "actor_frame": decode(actor_feat),
        "real_reward": np.asarray(real_reward),
        "real_cont": np.asarray(real_cont),
        "actor_reward": np.asarray(actor_reward),
        "actor_cont": np.asarray(actor_cont),
        "actor_action": np.asarray(actor_action),
    }


def horizon_errors(episode: dict[str, Any], imagined: dict[str, Any], horizon: int) -> dict:
    """Sums and counts per horizon step k = 0..H of: frame MSE (pixels in [0, 1]) of the
    imagination under the real actions, of "nothing moves" (o_t0 kept), and |reward error|."""
    sums = {name: np.zeros(horizon + 1) for name in ("frame_mse", "still_mse", "reward_abs")}
    counts = np.zeros(horizon + 1, np.int64)
    real = episode["frame"].astype(np.float32) / 255.0
    steps = len(episode["reward"])

    def mse(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.mean((a.astype(np.float32) / 255.0 - b) ** 2))

    for s, t0 in enumerate(imagined["starts"]):
        for k in range(horizon + 1):
            t = t0 + k
            if t >= steps:
                break
            if k == 0:
                frame, reward = imagined["post_frame"][t], imagined["post_reward"][t]
            else:
                frame, reward = imagined["real_frame"][s, k - 1], imagined["real_reward"][s, k - 1]
            sums["frame_mse"][k] += mse(frame, real[t])
            sums["still_mse"][k] += float(np.mean((real[t0] - real[t]) ** 2))
            sums["reward_abs"][k] += abs(float(reward) - float(episode["reward"][t]))
            counts[k] += 1
    return {"sums": sums, "counts": counts}


def _strip(episode: dict[str, Any], imagined: dict[str, Any], horizon: int, width: int) -> Any:
    """The plot under the frames: (RGB array, x pixel of each step, (top, bottom) rows)."""
    from hanoiworld_jax.report import _pyplot

    plt = _pyplot()
    steps = len(episode["reward"])
    fig, (ax_r, ax_c) = plt.subplots(2, 1, figsize=(width / 100, 2.6), dpi=100, sharex=True)
    ts = np.arange(steps)
    ax_r.plot(ts, episode["reward"], "k.-", lw=1, ms=3, label="real reward")
    ax_c.plot(ts, 1.0 - episode["is_terminal"], "k.-", lw=1, ms=3, label="real (1 - terminal)")
    for s, t0 in enumerate(imagined["starts"]):
        k = min(horizon, steps - 1 - t0)
        tt = np.arange(t0, t0 + k + 1)
        for ax, key, post in (
            (ax_r, "reward", imagined["post_reward"]),
            (ax_c, "cont", imagined["post_cont"]),
        ):
            real = np.concatenate([[post[t0]], imagined[f"real_{key}"][s, :k]])
            actor = np.concatenate([[post[t0]], imagined[f"actor_{key}"][s, :k]])
            first = s == 0
            ax.plot(tt, real, color="C0", lw=1.3, label="imagined, real actions" if first else None)
            ax.plot(
                tt, actor, color="C2", lw=1.0, ls="--",
                label="imagined, actor's actions" if first else None,
            )  # fmt: skip
            ax.axvline(t0, color="0.8", lw=0.8)
    ax_r.set_ylabel("reward", fontsize=7)
    ax_c.set_ylabel("continue", fontsize=7)
    ax_c.set_xlabel("step (grey: restarts of the imagination)", fontsize=7)
    ax_c.set_ylim(-0.05, 1.05)
    ax_r.set_title(
        "frames: real | imagined under the real actions | imagined under the actor's actions",
        fontsize=7,
    )
    for ax in (ax_r, ax_c):
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5, loc="lower left", ncol=3)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    height = image.shape[0]
    xs = ax_r.transData.transform(np.stack([ts, np.zeros(steps)], 1))[:, 0].round().astype(int)
    top = height - int(ax_r.get_window_extent().y1)
    bottom = height - int(ax_c.get_window_extent().y0)
    plt.close(fig)
    return image, np.clip(xs, 0, image.shape[1] - 1), (max(top, 0), min(bottom, height))


def episode_frames(
    episode: dict[str, Any], imagined: dict[str, Any], horizon: int, scale: int = 3
) -> list[np.ndarray]:
    """The video of one episode: per step real | imagined (real actions) | imagined (actor's
    actions), and the strip plot with a cursor at the step."""
    size = 64 * scale
    strip, xs, (top, bottom) = _strip(episode, imagined, horizon, 3 * size)
    out = []
    for t in range(len(episode["reward"])):
        s = min(t // horizon, len(imagined["starts"]) - 1)
        k = t - imagined["starts"][s]
        if k == 0:
            real_imagined = actor_imagined = imagined["post_frame"][t]
        else:
            real_imagined = imagined["real_frame"][s, k - 1]
            actor_imagined = imagined["actor_frame"][s, k - 1]
        row = np.concatenate([episode["frame"][t], real_imagined, actor_imagined], axis=1)
        row = np.repeat(np.repeat(row, scale, axis=0), scale, axis=1)
        plot = strip.copy()
        plot[top:bottom, xs[t]] = (220, 30, 30)
        plot = plot[:, : row.shape[1]]
        if plot.shape[1] < row.shape[1]:
            plot = np.pad(plot, ((0, 0), (0, row.shape[1] - plot.shape[1]), (0, 0)), "edge")
        frame = np.concatenate([row, plot], axis=0)
        pad = (-frame.shape[0]) % 2  # even sizes for the mp4 encoder
        out.append(np.pad(frame, ((0, pad), (0, 0), (0, 0)), constant_values=255))
    return out


def plot_horizon_errors(summary: dict[str, Any], path: Path) -> Path:
    """``imagination_error.png``: frame MSE and |reward error| against the horizon step."""
    from hanoiworld_jax.report import _pyplot

    plt = _pyplot()
    ks = np.arange(len(summary["frame_mse"]))
    fig, (ax_f, ax_r) = plt.subplots(1, 2, figsize=(9.0, 3.4))
    ax_f.plot(ks, summary["frame_mse"], "o-", color="C0", label="imagined (real actions)")
    ax_f.plot(ks, summary["still_mse"], "s--", color="0.5", label="nothing moves (o_t0 kept)")
    ax_f.set_title("frame MSE (pixels in [0, 1])", fontsize=9)
    ax_r.plot(ks, summary["reward_abs"], "o-", color="C1")
    ax_r.set_title("|predicted - real reward|", fontsize=9)
    for ax in (ax_f, ax_r):
        ax.set_xlabel("steps after the restart (0: the posterior's reconstruction)")
        ax.grid(alpha=0.3)
    ax_f.legend(fontsize=7)
    decoder = summary["decoder"]
    fig.suptitle(
        # Two lines: the decoder's description is long and one line overran the figure.
        f"{summary['agent']} on {summary['task']}: open-loop imagination error over "
        f"{summary['episodes']} held-out episodes ({summary['restarts']} restarts)\n{decoder}",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fit_probe_decoder(
    trained: Any, env: Any, cfg: ImagineConfig, key: Any
) -> tuple[ProbeDecoder, list[float], int]:
    """HanoiWorld's probe decoder, trained on the posterior features of ``probe_episodes``
    episodes (seeds ``seed + 10000 ..``, none of the imagined ones) with the world model frozen.

    Returns:
        (decoder, its losses, the number of frames it saw).
    """
    world_model = trained.state.params["world_model"]
    feats, frames = [], []
    for i in range(cfg.probe_episodes):
        episode = record_episode(trained, env, cfg.seed + 10_000 + i, cfg.max_steps)
        _, feat = _posterior_features(
            trained.agent,
            world_model,
            episode["obs"][None],
            episode["action"][None],
            jax.random.fold_in(key, 10_000 + i),
        )
        feats.append(np.asarray(feat[0]))
        frames.append(episode["frame"])
    probe = ProbeDecoder(feats[0].shape[-1], cfg.probe_depth, seed=cfg.seed)
    losses = probe.fit(np.concatenate(feats), np.concatenate(frames), cfg.probe_steps)
    log.info("probe decoder: loss %.4f -> %.4f", losses[0], losses[-1])
    return probe, losses, int(sum(len(f) for f in frames))


def run_imagine(cfg: ImagineConfig) -> dict[str, Any]:
    """``hanoiworld imagine``: videos, the horizon-error figure and its summary (module doc).

    Raises:
        FileNotFoundError: not a run directory, or no such checkpoint.
        ValueError: an agent without an RSSM and frames (the VQ-VAE agent, the kinematics
            control).
    """
    from hanoiworld_jax.agents.world_model_agent import WorldModelAgent
    from hanoiworld_jax.envs import make_agent_env
    from hanoiworld_jax.evaluation import write_video
    from hanoiworld_jax.logging import write_json_atomic
    from hanoiworld_jax.training.run_eval import load_trained_agent

    trained = load_trained_agent(cfg.run_dir, cfg.checkpoint)
    train_cfg = trained.train_cfg
    if not isinstance(trained.agent, WorldModelAgent):
        raise ValueError(
            f"imagine needs an RSSM agent (hanoiworld, dreamerv3); {cfg.run_dir} trained "
            f"{train_cfg.agent_name}"
        )
    if trained.obs.key == "vector":
        raise ValueError(
            "imagine shows frames; the kinematics control (--obs kinematics) reads state vectors "
            "and has no frame to imagine"
        )
    # The run's action repeat: one imagined step is one of the agent's decisions.
    env = make_agent_env(
        train_cfg.task,
        reward=train_cfg.reward,
        action=train_cfg.action,
        action_repeat=train_cfg.action_repeat,
    )
    world_model = trained.state.params["world_model"]
    key = jax.random.PRNGKey(cfg.seed)
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    probe_losses: list[float] = []
    if trained.obs.key == "frame":
        obs_model = trained.agent.obs_model

        def decode(feat: Any) -> np.ndarray:
            return _to_uint8(obs_model.decode(world_model["obs"], feat))

        decoder = "the agent's own decoder"
    else:
        probe, probe_losses, num_frames = fit_probe_decoder(trained, env, cfg, key)
        decode = probe.decode
        decoder = (
            f"probe decoder, {cfg.probe_steps} updates on {num_frames} frames "
            f"of {cfg.probe_episodes} other episodes"
        )
    sums = {name: np.zeros(cfg.horizon + 1) for name in ("frame_mse", "still_mse", "reward_abs")}
    counts = np.zeros(cfg.horizon + 1, np.int64)
    episodes, videos = [], []
    for i in range(cfg.episodes):
        seed = cfg.seed + i
        episode = record_episode(trained, env, seed, cfg.max_steps)
        imagined = imagine_episode(
            trained, episode, cfg.horizon, decode, jax.random.fold_in(key, i)
        )
        errors = horizon_errors(episode, imagined, cfg.horizon)
        for name in sums:
            sums[name] += errors["sums"][name]
        counts += errors["counts"]
        video = write_video(
            episode_frames(episode, imagined, cfg.horizon),
            out / f"episode_{i:03d}.mp4",
            fps=cfg.fps,
            scale=1,
        )
        videos.append(video.name)
        episodes.append(
            {
                "seed": seed,
                "steps": int(len(episode["reward"])),
                "crashed": bool(episode["is_terminal"][-1]),
                "return": float(episode["reward"].sum()),
                "restarts": int(len(imagined["starts"])),
            }
        )
    env.close()
    safe = np.maximum(counts, 1)
    summary = {
        "run_dir": str(cfg.run_dir),
        "agent": train_cfg.agent_name,
        "task": train_cfg.task,
        "checkpoint": cfg.checkpoint,
        "horizon": cfg.horizon,
        "episodes": cfg.episodes,
        "restarts": int(counts[0]),
        "decoder": decoder,
        "probe_loss": [probe_losses[0], probe_losses[-1]] if probe_losses else None,
        "counts": counts.tolist(),
        **{name: (sums[name] / safe).tolist() for name in sums},
        "per_episode": episodes,
        "videos": videos,
    }
    write_json_atomic(out / "imagine_summary.json", summary)
    plot_horizon_errors(summary, out / "imagination_error.png")
    return summary
