"""Write ``dists_reference.npz``: the distributions' numbers on a fixed seeded batch.

Run once, from the repository root, at commit 4c343e5 (the hand-written ``nets/dists.py``,
before distrax): ``python tests/nets/data/make_dists_reference.py``. The arrays pin what
``tests/nets/test_dists_reference.py`` checks the distrax implementation against. Running it
again on later code regenerates the reference from that code (which then proves nothing), so
do that only when a change of these numbers is intended and reviewed.

Everything goes through interfaces that survived the change, except the latent section, which
used the hand-written functions of that commit (``categorical_from_uniform``,
``sample_categorical``, ``straight_through_onehot``; their replacements are named in the test).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hanoiworld_jax.agents.config import ActionSpec, ActorCriticConfig, WorldModelConfig
from hanoiworld_jax.losses import world_model as wm_losses
from hanoiworld_jax.nets import dists, heads
from hanoiworld_jax.nets.rssm import RSSM

OUT = Path(__file__).with_name("dists_reference.npz")

# The fixed batch (also rebuilt by the test from the same seeds).
LATENT_SHAPE = (2, 3, 32, 32)  # [B, T, S, K], the paper's 32 x 32 latents
UNIMIX = 0.01
ACTOR_BATCH, ACTIONS = 7, 5
NORMAL_BATCH, NORMAL_DIMS = 6, 2
# The stored reference was made with the action concatenated to z before the GRU's input layer
# (before WorldModelConfig.action_input existed); the numerics it guards are the same either way.
RSSM_CFG = WorldModelConfig(
    deter=24, hidden=16, stoch=8, classes=32, units=16, layers=1, action_input="concat"
)
RSSM_BATCH, RSSM_STEPS, RSSM_EMBED, RSSM_HORIZON = 2, 5, 12, 3


def inputs() -> dict[str, np.ndarray]:
    """The seeded raw inputs, float32."""
    rng = np.random.default_rng(20240613)

    def normal(*shape: int, scale: float = 1.0) -> np.ndarray:
        return (rng.normal(size=shape) * scale).astype(np.float32)

    return {
        "post_logits": normal(*LATENT_SHAPE, scale=2.0),
        "prior_logits": normal(*LATENT_SHAPE, scale=2.0),
        "latent_weights": normal(*LATENT_SHAPE),
        "actor_raw": normal(ACTOR_BATCH, ACTIONS, scale=2.0),
        "normal_raw": normal(NORMAL_BATCH, 2 * NORMAL_DIMS, scale=1.5),
        "rssm_embed": normal(RSSM_BATCH, RSSM_STEPS, RSSM_EMBED),
        "rssm_action": np.eye(ACTIONS, dtype=np.float32)[
            rng.integers(0, ACTIONS, size=(RSSM_BATCH, RSSM_STEPS))
        ],
        "rssm_is_first": np.array([[1, 0, 0, 1, 0], [1, 0, 0, 0, 0]], bool),
    }


def keys() -> dict[str, jax.Array]:
    root = jax.random.PRNGKey(7)
    names = ("latent", "actor", "normal", "rssm_params", "rssm_observe", "rssm_imagine")
    return dict(zip(names, jax.random.split(root, len(names)), strict=True))


def latent_reference(x: dict[str, np.ndarray], key: jax.Array) -> dict[str, np.ndarray]:
    post_logits, prior_logits = jnp.asarray(x["post_logits"]), jnp.asarray(x["prior_logits"])
    weights = jnp.asarray(x["latent_weights"])
    uniform = jax.random.uniform(key, LATENT_SHAPE[:-1])
    post = dists.unimix_log_probs(post_logits, UNIMIX)
    prior = dists.unimix_log_probs(prior_logits, UNIMIX)
    index = dists.categorical_from_uniform(uniform, post)

    def st_objective(post_logits: jax.Array) -> jax.Array:
        log_probs = dists.unimix_log_probs(post_logits, UNIMIX)
        return jnp.sum(dists.straight_through_onehot(index, log_probs) * weights)

    def kl_objective(post_logits: jax.Array, prior_logits: jax.Array) -> jax.Array:
        q = dists.unimix_log_probs(post_logits, UNIMIX)
        p = dists.unimix_log_probs(prior_logits, UNIMIX)
        return jnp.sum(wm_losses.kl_divergence(q, p))

    def entropy_objective(post_logits: jax.Array) -> jax.Array:
        return jnp.sum(dists.categorical_entropy(dists.unimix_log_probs(post_logits, UNIMIX)))

    kl_grad_post, kl_grad_prior = jax.grad(kl_objective, argnums=(0, 1))(post_logits, prior_logits)
    return {
        "latent_uniform": uniform,
        "latent_post_log_probs": post,
        "latent_prior_log_probs": prior,
        "latent_index": index,
        "latent_index_from_key": dists.sample_categorical(key, post),
        "latent_straight_through": dists.straight_through_onehot(index, post),
        "latent_straight_through_grad": jax.grad(st_objective)(post_logits),
        "latent_entropy": dists.categorical_entropy(post),
        "latent_entropy_grad": jax.grad(entropy_objective)(post_logits),
        "latent_kl": dists.categorical_kl(post, prior),
        "latent_kl_loss": wm_losses.kl_divergence(post, prior),
        "latent_dyn_loss": wm_losses.dynamics_loss(post, prior, 1.0),
        "latent_rep_loss": wm_losses.representation_loss(post, prior, 1.0),
        "latent_kl_grad_post": kl_grad_post,
        "latent_kl_grad_prior": kl_grad_prior,
    }


def policy_reference(raw: np.ndarray, key: jax.Array, spec: ActionSpec, tag: str) -> dict:
    cfg = ActorCriticConfig()
    raw = jnp.asarray(raw)
    vector, sample = heads.policy_sample(raw, key, spec, cfg)
    mode_vector, mode_sample = heads.policy_mode(raw, spec, cfg)

    def log_prob_objective(raw: jax.Array) -> jax.Array:
        return jnp.sum(heads.policy_log_prob(raw, sample, spec, cfg))

    def entropy_objective(raw: jax.Array) -> jax.Array:
        return jnp.sum(heads.policy_entropy(raw, spec, cfg))

    return {
        f"{tag}_vector": vector,
        f"{tag}_sample": sample,
        f"{tag}_mode_vector": mode_vector,
        f"{tag}_mode_sample": mode_sample,
        f"{tag}_log_prob": heads.policy_log_prob(raw, sample, spec, cfg),
        f"{tag}_entropy": heads.policy_entropy(raw, spec, cfg),
        f"{tag}_log_prob_grad": jax.grad(log_prob_objective)(raw),
        f"{tag}_entropy_grad": jax.grad(entropy_objective)(raw),
    }


def rssm_reference(x: dict[str, np.ndarray], k: dict[str, jax.Array]) -> dict[str, np.ndarray]:
    """observe + imagine of a small RSSM (8 latents of 32 classes), and the gradients."""
    rssm = RSSM(RSSM_CFG, ACTIONS)
    params = rssm.init(k["rssm_params"], RSSM_EMBED)
    spec, cfg = ActionSpec(discrete=True, size=ACTIONS), ActorCriticConfig()
    actor_weights = jax.random.normal(k["rssm_params"], (RSSM_CFG.feat_size, ACTIONS)) * 0.1
    embed, action = jnp.asarray(x["rssm_embed"]), jnp.asarray(x["rssm_action"])
    is_first = jnp.asarray(x["rssm_is_first"])

    def policy(feat: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return heads.policy_sample(feat @ actor_weights, key, spec, cfg)

    def objective(params):
        states, post, prior = rssm.observe(params, embed, action, is_first, k["rssm_observe"])
        start = jax.tree.map(lambda s: s.reshape((-1,) + s.shape[2:]), states)
        imagined, records = rssm.imagine(params, policy, start, RSSM_HORIZON, k["rssm_imagine"])
        weights = jnp.linspace(-1.0, 1.0, RSSM_CFG.stoch_size).reshape(RSSM_CFG.stoch, -1)
        loss = (
            jnp.sum(wm_losses.kl_divergence(post, prior))
            + jnp.sum(states["stoch"] * weights)
            + jnp.sum(imagined["stoch"][-1] * weights)
        )
        return loss, (states, post, prior, imagined, records)

    # One compiled program for the values and the gradients (the test runs this too).
    grad_fn = jax.jit(jax.value_and_grad(objective, has_aux=True))
    (_, (states, post, prior, imagined, records)), grads = grad_fn(params)
    grad_leaves = {
        "rssm_grad_" + jax.tree_util.keystr(path).replace("'", "").replace("][", "/").strip("[]"): v
        for path, v in jax.tree_util.tree_leaves_with_path(grads)
    }
    return {
        "rssm_post_stoch": states["stoch"],
        "rssm_post_deter": states["deter"],
        "rssm_post_log_probs": post,
        "rssm_prior_log_probs": prior,
        "rssm_imagined_stoch": imagined["stoch"],
        "rssm_imagined_deter": imagined["deter"],
        "rssm_imagined_actions": records,
        **grad_leaves,
    }


def reference() -> dict[str, np.ndarray]:
    x, k = inputs(), keys()
    out = {}
    out.update(latent_reference(x, k["latent"]))
    out.update(policy_reference(x["actor_raw"], k["actor"], ActionSpec(True, ACTIONS), "actor"))
    out.update(
        policy_reference(x["normal_raw"], k["normal"], ActionSpec(False, NORMAL_DIMS), "normal")
    )
    out.update(rssm_reference(x, k))
    return {name: np.asarray(value) for name, value in out.items()}


def main() -> None:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
    ).stdout.strip()
    arrays = reference()
    np.savez_compressed(
        OUT, commit=np.array(commit), jax_version=np.array(jax.__version__), **arrays
    )
    print(f"wrote {OUT} ({len(arrays)} arrays, commit {commit}, jax {jax.__version__})")


if __name__ == "__main__":
    main()
