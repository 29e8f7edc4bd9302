"""The actor-critic update alone learns a contextual bandit, at each preset's real settings.

A frozen, hand-built imagined world replaces the world model: N starts, each in one of
A = 5 contexts c (a fixed random feature vector of the preset's feature size), a state that
never changes over the horizon, reward r_{t+1} = GAP when a_t is the context's best action
k*(c) and 0 otherwise, continue 1. The actions are sampled from the actor at every imagined
step exactly as the train step's imagination samples them (``heads.policy_sample``), and the
update is the train step's own :func:`~hanoiworld_jax.agents.world_model_agent.
actor_critic_update` (lambda-returns, return normalisation, REINFORCE with the entropy bonus,
two-hot and slow critic, Adam with the preset's learning rates, epsilon and clip). Only the
number of starts is smaller than a train batch's B*T.

At each preset's own rates the actor's mode must become every context's best action and the
mean entropy must fall measurably below uniform within a short run; at lr 1e-3 (debug sizes)
the entropy must fall below ENTROPY_BELOW = 1.0. The numbers are a finding, not a wish: at the
presets' actor and critic learning rate of 3e-5, reaching entropy 1.0 on this easy task takes
914 (paper) to more than 4000 (debug) updates (the table above LEARNS_AT_PRESET_RATE, measured
in issue 16).

Checked by hand that the test can fail (issue 16): with actor_lr 1e-9 every entropy bound is
missed (the entropy stays at 1.6094), and with the advantage's sign flipped in
``actor_loss`` the mode is the best action for 0% of the starts. (A tiny learning rate alone
still gets the mode right: the first Adam step breaks the zero-initialised tie in the right
direction; the entropy bound is what catches a learning rate too small.)
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.agents import world_model_agent as wma
from hanoiworld_jax.agents.config import ActionSpec, AgentConfig, agent_config
from hanoiworld_jax.agents.hanoiworld import make_agent
from hanoiworld_jax.nets import heads

SPEC = ActionSpec(True, 5)
BEST = np.array([3, 0, 4, 1, 2])
"""k*(c): the best action of context c (a permutation: every action is best somewhere)."""
STARTS_PER_CONTEXT = 2
GAP = 1.0
"""Reward of the best action per step (the others get 0)."""
ENTROPY_BELOW = 1.0
"""Mean policy entropy (nats) to reach; ln 5 = 1.609 is uniform, 1% unimix floors it at 0.058."""


def bandit_rollout(
    agent: wma.WorldModelAgent,
    actor: dict,
    context_feat: jax.Array,
    best: jax.Array,
    key: jax.Array,
    gap: float = GAP,
) -> wma.Imagination:
    """One imagined rollout of the frozen bandit world: the state stays f(c) for H steps.

    Args:
        agent: the networks (the actor samples a_t at every step).
        actor: actor parameters.
        context_feat: [N, F] the start's feature, repeated over the horizon.
        best: [N] int32 the start's best action.
        key: PRNG key of the action samples.
        gap: reward of the best action.

    Returns:
        The :class:`~hanoiworld_jax.agents.world_model_agent.Imagination`.
    """
    ac = agent.cfg.actor_critic
    num = context_feat.shape[0]
    feat = jnp.broadcast_to(context_feat[None], (ac.horizon + 1,) + context_feat.shape)

    def sample(feat_t: jax.Array, key_t: jax.Array) -> jax.Array:
        _, action = heads.policy_sample(agent.actor.apply(actor, feat_t), key_t, SPEC, ac)
        return action

    action = jax.vmap(sample)(feat[:-1], jax.random.split(key, ac.horizon))  # [H, N]
    reward = gap * (action == best[None]).astype(jnp.float32)
    ones = jnp.ones((ac.horizon, num), jnp.float32)
    return wma.Imagination(
        feat=feat, action=action, reward=reward, cont=ones, start_cont=jnp.ones((num,))
    )


@functools.partial(jax.jit, static_argnums=0)
def actor_critic_state(agent: wma.WorldModelAgent, key: jax.Array) -> wma.TrainState:
    """A TrainState with only what :func:`actor_critic_update` reads (no world model).

    Actor, critic, optimiser states, slow critic and return scale are made as
    :func:`~hanoiworld_jax.agents.world_model_agent.init_state` makes them (jitted like it:
    op by op the init takes seconds on XLA:CPU).
    """
    feat = jnp.zeros((1, agent.cfg.world_model.feat_size), jnp.float32)
    key_actor, key_critic, key_root = jax.random.split(key, 3)
    params = {
        "actor": agent.actor.init(key_actor, feat),
        "critic": agent.critic.init(key_critic, feat),
    }
    opts = agent.optimizers()
    return wma.TrainState(
        params=params,
        opt_state={name: opts[name].init(params[name]) for name in params},
        slow_critic=jax.tree.map(jnp.copy, params["critic"]),
        return_scale=jnp.zeros((), jnp.float32),
        step=jnp.zeros((), jnp.int32),
        key=key_root,
    )


def contexts(agent: wma.WorldModelAgent, seed: int) -> tuple[jax.Array, jax.Array]:
    """[N, F] start features (random normal, one vector per context) and [N] best actions."""
    rng = np.random.default_rng(seed)
    feat_size = agent.cfg.world_model.feat_size
    context_feat = rng.normal(size=(SPEC.size, feat_size)).astype(np.float32)
    index = np.repeat(np.arange(SPEC.size), STARTS_PER_CONTEXT)
    return jnp.asarray(context_feat[index]), jnp.asarray(BEST[index], jnp.int32)


@functools.partial(jax.jit, static_argnames=("agent", "num_updates", "gap"))
def train(
    agent: wma.WorldModelAgent,
    state: wma.TrainState,
    context_feat: jax.Array,
    best: jax.Array,
    key: jax.Array,
    *,
    num_updates: int,
    gap: float = GAP,
) -> tuple[wma.TrainState, dict[str, jax.Array]]:
    """``num_updates`` actor-critic updates on fresh bandit rollouts (one ``lax.scan``).

    Returns:
        (state, per-update traces [num_updates]: ``entropy`` (the update's mean policy
        entropy), ``accuracy`` (fraction of starts whose mode, after the update, is the best
        action), ``grad_norm`` (actor), ``return_scale``, ``value`` (critic mean)).
    """
    ac = agent.cfg.actor_critic

    def body(state: wma.TrainState, key_t: jax.Array):
        imagination = bandit_rollout(agent, state.params["actor"], context_feat, best, key_t, gap)
        state, metrics = wma.actor_critic_update(agent, state, imagination)
        raw = agent.actor.apply(state.params["actor"], context_feat)
        _, mode = heads.policy_mode(raw, SPEC, ac)
        trace = {
            "entropy": metrics["actor/entropy"],
            "accuracy": jnp.mean((mode == best).astype(jnp.float32)),
            "grad_norm": metrics["grad_norm/actor"],
            "return_scale": metrics["return/scale"],
            "value": metrics["value/mean"],
        }
        return state, trace

    return jax.lax.scan(body, state, jax.random.split(key, num_updates))


def updates_to_learn(trace: dict[str, np.ndarray], entropy_below: float = ENTROPY_BELOW) -> int:
    """First update (1-based) after which every mode is best and the entropy is low; -1: never."""
    done = (np.asarray(trace["accuracy"]) == 1.0) & (np.asarray(trace["entropy"]) < entropy_below)
    return int(np.argmax(done)) + 1 if done.any() else -1


def run_preset(cfg: AgentConfig, num_updates: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Train a fresh actor-critic of ``cfg`` on the bandit; the per-update traces."""
    agent = make_agent(cfg, 8, SPEC)
    state = actor_critic_state(agent, jax.random.PRNGKey(seed))
    context_feat, best = contexts(agent, seed)
    _, trace = train(
        agent, state, context_feat, best, jax.random.PRNGKey(seed + 1), num_updates=num_updates
    )
    return jax.device_get(trace)


# Updates until every start's mode is its best action and the mean entropy is below 1.0
# (seed 0), measured in issue 16 with actor_lr = critic_lr = lr, everything else the preset's:
#
#     lr      debug   quick   paper
#     3e-5    >4000    1685     914    (debug: entropy 1.096 after 4000)
#     3e-4      447     174      78
#     1e-3      122      48      28
#
# The count scales as 1/lr and falls with the width of the actor (Adam moves every weight by
# about lr per update, so a logit moves about lr times the fan-in): at the presets' 3e-5 the
# small presets need more than a thousand updates although the reward gap here (1 per step,
# every step) is far larger than anything a driving task's imagination shows. The entropy
# also falls slowly at first (zero-initialised output layer: the deficit from ln 5 grows with
# the square of the logits' spread): at 3e-5 it stays within 0.002 of ln 5 for about 60
# (paper), 130 (quick) and 500 (debug) updates. Runs that long do not fit a unit test, so at
# the presets' own rate the test asserts what a short run shows (LEARNS_AT_PRESET_RATE: every
# mode best, the entropy measurably below uniform), and the whole criterion at lr 1e-3.
LEARNS_AT_PRESET_RATE = {
    # preset: (updates, the entropy after them must be below this). Measured at seed 0 (ln 5 =
    # 1.60944): debug 1.6075 after 500, paper 1.6029 after 100; the bounds sit halfway between.
    # With actor_lr 1e-9 the entropy stays at 1.6094.
    "debug": (500, 1.6085),
    "paper": (100, 1.6062),
}
QUICK_UPDATES = 260
"""The quick preset (actor and critic at 3e-4 since issue 16) meets the whole criterion in 174
updates (seed 0, the table above)."""


@pytest.mark.parametrize("preset", sorted(LEARNS_AT_PRESET_RATE))
def test_actor_critic__at_the_presets_learning_rates_the_mode_becomes_the_best_action(preset):
    cfg = agent_config(preset)  # actor_lr = critic_lr = 3e-5
    updates, entropy_below = LEARNS_AT_PRESET_RATE[preset]
    trace = run_preset(cfg, updates)
    entropy, accuracy = trace["entropy"], trace["accuracy"]
    assert entropy[0] == pytest.approx(np.log(SPEC.size), abs=1e-3)  # starts uniform
    assert accuracy[-1] == 1.0, f"the mode is best for {accuracy[-1]:.0%} of the starts"
    assert entropy[-1] < entropy_below, f"entropy {entropy[-1]:.4f} after {updates} updates"


def test_actor_critic__the_quick_preset_learns_the_bandit_within_its_budget():
    cfg = agent_config("quick")
    assert cfg.actor_critic.actor_lr == cfg.actor_critic.critic_lr == 3e-4
    trace = run_preset(cfg, QUICK_UPDATES)
    learned = updates_to_learn(trace)
    assert learned != -1, (
        f"after {QUICK_UPDATES} updates: entropy {trace['entropy'][-1]:.3f}, "
        f"mode best for {trace['accuracy'][-1]:.0%} of the starts"
    )
