"""The VQ-VAE + ConvLSTM + PPO baseline at the debug size.

One train step is compiled per module (compile time dominates on CPU) and shared by the
no-retrace and overfit tests.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.agents import vqvae
from hanoiworld_jax.agents.config import ActionSpec
from hanoiworld_jax.agents.registry import agent_module

from .test_dreamerv3 import make_batch as dreamer_batch
from .test_dreamerv3 import make_frames

SPEC = ActionSpec(True, 5)


def make_batch(cfg, seed):
    """The pixel agent's test batch with an episode boundary inside the first window."""
    batch = dreamer_batch(cfg, seed)
    first = np.asarray(batch["is_first"]).copy()
    first[0, cfg.seq_len // 2] = True
    return {**batch, "is_first": jnp.asarray(first)}


@pytest.fixture(scope="module")
def cfg():
    return vqvae.vq_config("debug")


@pytest.fixture(scope="module")
def agent(cfg):
    return vqvae.make_agent(cfg, SPEC)


@pytest.fixture(scope="module")
def train_step(agent):
    pure = vqvae.make_train_step(agent, jit=False)
    chex.clear_trace_counter()
    return jax.jit(chex.assert_max_traces(pure, n=1), donate_argnums=0)


def test_config__presets_and_validation():
    assert vqvae.vq_config("paper").num_codes == 128 and vqvae.vq_config("paper").code_dim == 32
    paper = vqvae.vq_config("paper")
    assert (paper.channels, paper.kernel, paper.commitment) == (128, 5, 0.25)
    assert (paper.clip, paper.lam, paper.entropy) == (0.1, 0.95, 0.01)
    assert paper.grid == (8, 8)
    with pytest.raises(ValueError, match="unknown vqvae preset"):
        vqvae.vq_config("huge")
    with pytest.raises(ValueError, match="minibatches"):
        vqvae.VQAgentConfig(starts=3, horizon=5, minibatches=4)
    with pytest.raises(ValueError, match="codebook_decay"):
        vqvae.VQAgentConfig(codebook_decay=1.0)
    with pytest.raises(ValueError, match="discrete actions only"):
        vqvae.make_agent(vqvae.vq_config("debug"), ActionSpec(False, 2))


def test_world_model_loss__all_frames_path_traces(cfg):
    # The debug preset trains the VQ-VAE on a subset (vq_frames); vq_frames=0 uses every frame.
    import dataclasses

    full = vqvae.make_agent(dataclasses.replace(cfg, vq_frames=0), SPEC)
    state = vqvae.init_state(full, jax.random.PRNGKey(0))
    batch = make_batch(cfg, 0)  # built outside the trace: it uses numpy
    out = jax.eval_shape(
        lambda p: vqvae._world_model_loss(
            full, p, state.params["codebook"], batch, jax.random.PRNGKey(1)
        ),
        state.params["world_model"],
    )
    chex.assert_shape(out[1][1], (cfg.batch_size, cfg.seq_len) + cfg.grid)


def test_registry__picks_the_vqvae_module(agent):
    assert agent_module(agent) is vqvae


def test_train_step__compiles_once_and_reports_finite_metrics(agent, cfg, train_step):
    state = vqvae.init_state(agent, jax.random.PRNGKey(0))
    codebook0 = np.asarray(state.params["codebook"].embedding).copy()
    for i in range(2):
        state, metrics = train_step(state, make_batch(cfg, seed=i), jax.random.PRNGKey(i))
    assert int(state.step) == 2
    assert bool(metrics["finite"])
    for name in (
        "vq/recon_mse", "vq/commitment", "dynamics/code_nll", "dynamics/reward_mse",
        "dynamics/term_nll", "ppo/policy_loss", "ppo/value_loss", "ppo/entropy",
    ):  # fmt: skip
        assert np.isfinite(float(metrics[name])), name
    assert float(metrics["grad_norm/world_model"]) > 0.0
    assert float(metrics["grad_norm/policy"]) > 0.0
    assert not np.allclose(state.params["codebook"].embedding, codebook0)  # EMA step ran


def test_train_step__world_model_losses_fall_on_a_fixed_batch(agent, cfg, train_step):
    batch = make_batch(cfg, seed=11)
    state = vqvae.init_state(agent, jax.random.PRNGKey(2))
    recon, nll, reward = [], [], []
    for i in range(60):
        state, metrics = train_step(state, batch, jax.random.PRNGKey(100 + i))
        recon.append(float(metrics["vq/recon_mse"]))
        nll.append(float(metrics["dynamics/code_nll"]))
        reward.append(float(metrics["dynamics/reward_mse"]))
    # The reward head starts at zero output (lr 3e-4): it falls more slowly than the others.
    for name, losses, ratio in (
        ("recon", recon, 0.8),
        ("code_nll", nll, 0.8),
        ("reward", reward, 0.9),
    ):
        first, last = np.mean(losses[:5]), np.mean(losses[-5:])
        assert last < ratio * first, (name, first, last)


def test_observe_dynamics__teacher_forcing_for_the_context_only(agent, cfg):
    state = vqvae.init_state(agent, jax.random.PRNGKey(0))
    batch = make_batch(cfg, seed=3)
    indices = jax.random.randint(jax.random.PRNGKey(1), batch["frame"].shape[:2] + cfg.grid, 0, 16)
    dyn = state.params["world_model"]["dynamics"]
    emb = state.params["codebook"].embedding
    run = lambda context: vqvae.observe_dynamics(  # noqa: E731
        agent,
        dyn,
        emb,
        indices,
        batch["action"],
        batch["is_first"],
        jax.random.PRNGKey(5),
        context=context,
    )[0]["code_logits"]
    forced, ctx = run(None), run(cfg.context)
    long = run(cfg.seq_len)  # a context as long as the window is teacher forcing throughout
    np.testing.assert_allclose(long, forced, atol=1e-6)
    # Within the context the two agree; after it the model reads its own samples.
    np.testing.assert_allclose(ctx[1:, : cfg.context], forced[1:, : cfg.context], atol=1e-6)
    assert not np.allclose(ctx[1:, cfg.context :], forced[1:, cfg.context :])


def test_ppo_phase__does_not_change_the_world_model(agent, cfg):
    state = vqvae.init_state(agent, jax.random.PRNGKey(0))
    traj = vqvae.imagine(
        agent,
        state.params,
        agent.zero_state(cfg.starts),
        jnp.zeros((cfg.starts,) + cfg.grid, jnp.int32),
        jax.random.PRNGKey(1),
    )
    chex.assert_shape(traj["reward"], (cfg.horizon, cfg.starts))
    chex.assert_shape(traj["hidden"], (cfg.horizon, cfg.starts) + cfg.grid + (cfg.channels,))
    assert np.all((np.asarray(traj["cont"]) >= 0) & (np.asarray(traj["cont"]) <= 1))
    policy, _, metrics = vqvae._ppo_update(
        agent, state.params, state.opt_state["policy"], traj, jax.random.PRNGKey(2)
    )
    assert not all(
        np.allclose(a, b)
        for a, b in zip(
            jax.tree.leaves(policy), jax.tree.leaves(state.params["policy"]), strict=True
        )
    )
    assert np.isfinite(float(metrics["ppo/approx_kl"]))


def test_act_fn__actions_carry_and_reset(agent):
    api = agent_module(agent)
    act = api.make_act_fn(agent)
    state = api.init_state(agent, jax.random.PRNGKey(0))
    carry = api.initial_carry(agent, 3)
    frames = jnp.asarray(make_frames(np.random.default_rng(1), (3, 1))[:, 0])
    first = jnp.ones(3, bool)
    carry, action = act(state.params, carry, frames, first, jax.random.PRNGKey(0), explore=True)
    chex.assert_shape(action, (3,))
    assert action.dtype == jnp.int32
    assert np.all((np.asarray(action) >= 0) & (np.asarray(action) < SPEC.size))
    assert float(jnp.abs(carry["lstm"][1][1]).sum()) > 0.0
    _, g1 = act(state.params, carry, frames, first, jax.random.PRNGKey(1), explore=False)
    _, g2 = act(state.params, carry, frames, first, jax.random.PRNGKey(2), explore=False)
    np.testing.assert_array_equal(g1, g2)  # greedy ignores the key
