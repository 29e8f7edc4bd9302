"""Extending the losses without editing the package: an auxiliary world-model term.

    python experiments/extend_losses.py --steps 3 --scale 0.1

Builds a debug-size HanoiWorld agent whose world model carries one extra loss, a
latent-smoothness penalty on the posterior's deterministic state written as a pure function of
the world model's outputs, runs a few train steps on a synthetic batch of embeddings (a random
walk, so consecutive steps are close), and prints the logged ``loss/<name>`` next to L_model.
The same pattern adds actor-critic terms (``actor_critic_losses=``, a function of
``ActorCriticLossInputs`` returning [N, H]) and encoder-head terms (``make_head_step(...,
losses=...)``, a function of ``EncoderLossInputs`` returning [] or [B]); a built-in's name with
``LossTerm(fn, scale, replace=True)`` replaces that built-in.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from hanoiworld_jax.agents import world_model_agent as wma
from hanoiworld_jax.agents.config import ActionSpec, AgentConfig, agent_config
from hanoiworld_jax.agents.hanoiworld import make_agent
from hanoiworld_jax.losses import LossTerm, WorldModelLossInputs


def latent_smoothness(inputs: WorldModelLossInputs) -> jax.Array:
    """Squared change of the GRU state h_t between consecutive steps of an episode: [B, T].

    Data to data: it reads the posterior states the world model already computed and calls no
    network; its gradient reaches the RSSM through ``inputs.deter``.

    Args:
        inputs: ``deter`` [B, T, D] posterior GRU states, ``is_first`` [B, T].

    Returns:
        [B, T]: ||h_t - h_{t-1}||^2, 0 at t = 0 and where o_t starts an episode (no
        predecessor in the same episode).
    """
    deter = inputs.deter
    change = jnp.sum((deter[:, 1:] - deter[:, :-1]) ** 2, axis=-1)  # [B, T-1]
    same_episode = 1.0 - inputs.is_first[:, 1:].astype(jnp.float32)
    return jnp.pad(change * same_episode, ((0, 0), (1, 0)))


def synthetic_batch(cfg: AgentConfig, embed_dim: int, actions: int, seed: int) -> dict:
    """A [B, T] batch of random-walk embeddings with random actions, rewards and terminals."""
    rng = np.random.default_rng(seed)
    shape = (cfg.batch_size, cfg.seq_len)
    embed = np.cumsum(0.3 * rng.normal(size=shape + (embed_dim,)), axis=1)
    is_first = np.zeros(shape, bool)
    is_first[:, 0] = True
    return {
        "embed": jnp.asarray(embed, jnp.float32),
        "action": jnp.asarray(rng.integers(0, actions, shape), jnp.int32),
        "reward": jnp.asarray(rng.normal(size=shape), jnp.float32),
        "is_first": jnp.asarray(is_first),
        "is_last": jnp.zeros(shape, bool),
        "is_terminal": jnp.asarray(rng.random(shape) < 0.05),
    }


def run(steps: int, scale: float, name: str, embed_dim: int, seed: int) -> list[dict]:
    """Trains the extended debug agent for ``steps`` updates; returns each step's losses."""
    cfg = agent_config("debug")
    spec = ActionSpec(discrete=True, size=5)
    agent = make_agent(
        cfg, embed_dim, spec, world_model_losses={name: LossTerm(latent_smoothness, scale)}
    )
    state = wma.init_state(agent, jax.random.PRNGKey(seed))
    train_step = wma.make_train_step(agent)
    history = []
    for step in range(steps):
        batch = synthetic_batch(cfg, embed_dim, spec.size, seed=seed * 1000 + step)
        state, metrics = train_step(state, batch, wma.step_key(state))
        metrics = jax.device_get(metrics)
        row = {"step": step + 1, "finite": bool(metrics["finite"])}
        row.update({k: float(v) for k, v in sorted(metrics.items()) if k.startswith("loss/")})
        history.append(row)
    return history


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=3, help="train steps to run (default 3)")
    parser.add_argument(
        "--scale", type=float, default=0.1, help="weight of the extra term (default 0.1)"
    )
    parser.add_argument(
        "--name", default="latent_smoothness", help="the term's name: metric loss/<name>"
    )
    parser.add_argument("--embed-dim", type=int, default=16, help="embedding width E (16)")
    parser.add_argument("--seed", type=int, default=0, help="parameter and batch seed (0)")
    parser.add_argument("--json", action="store_true", help="print the history as one JSON line")
    args = parser.parse_args()
    if args.steps < 1:
        parser.error("--steps must be >= 1")
    history = run(args.steps, args.scale, args.name, args.embed_dim, args.seed)
    if args.json:
        print(json.dumps(history))
        return
    metric = f"loss/{args.name}"
    print(f"{'step':>4}  {metric:>24}  {'loss/model':>10}  {'loss/decoder':>12}")
    for row in history:
        print(
            f"{row['step']:>4}  {row[metric]:>24.6f}  {row['loss/model']:>10.4f}  "
            f"{row['loss/decoder']:>12.4f}"
        )


if __name__ == "__main__":
    main()
