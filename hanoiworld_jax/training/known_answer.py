"""The known-answer learning check: which agent learns the toy tasks, with what settings (host).

One place for what ``tests/test_learning.py`` asserts and ``experiments/known_answer.py``
runs as command lines: the ``debug`` sizes with the overrides in :data:`LEARNING`, one update
per env step (``train_ratio = B * T``), :data:`ENV_STEPS` env steps per task, and the bar a
greedy evaluation on held-out seeds must reach (:func:`bar`).

Measured (issue 16; 2-core CPU, seed 0, 20 held-out episodes): at the debug preset's B2 x T8
no RSSM agent learned either task in 760 updates (the batch is too noisy; dreamerv3 1.25 of 4
on the bandit); at B16 x T8 dreamerv3 learned two of the bandit's three contexts (2.8).
hanoiworld at B16 returns 1.2 on the bandit with a raw embedding and, with the standardised
one (:func:`hanoiworld_jax.encoder.bundle.embedding_statistics`), 0.9 on the delayed task (800
env steps) and 4.0 on the bandit (1200 env steps). dreamerv3 on the delayed task ended at
-0.10 (one lane whatever the cue) while the RSSM concatenated the action with z (its prior's
imagined final reward was about 0 under either action); with the action's own input layer
(``WorldModelConfig.action_input = "separate"``) it returns 1.00 at 800 env steps (760
updates, 772 s on the shared machine; at 500 env steps still -0.10) and -0.10 with the actor's
learning rate at 1e-9. It costs about 0.25 s per debug update alone (its CNN); its test took
521 s in a fresh-clone CI run, so it is marked ``expensive`` (``pytest -m expensive``), not in
CI, and the bandit (1200 env steps) has no test for it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hanoiworld_jax.training.config import TrainConfig

TASKS = ("hanoiworld/delayed", "hanoiworld/bandit")
"""The toy tasks (:mod:`hanoiworld_jax.envs.toy`)."""

_RSSM = {
    "agent_config": {
        "world_model": {"lr": 1e-3},
        # Actor 3e-4, not 1e-3: with the RSSM's separate action layer, hanoiworld at 1e-3 took
        # the bandit's three cues to an entropy of 0.07 with one cue wrong (seed 0: 2.40 of 4);
        # at 3e-4 it returns 4.0 on seeds 0 and 1.
        "actor_critic": {"actor_lr": 3e-4, "critic_lr": 1e-3},
        # B2 (the debug preset's) is too noisy a batch to learn the cue-action relation.
        "batch_size": 16,
    }
}
LEARNING: dict[str, dict[str, Any]] = {
    "hanoiworld": _RSSM,
    "dreamerv3": _RSSM,
    # policy_lr 1e-3 collapses PPO's entropy to ~0.05 within 100 updates (one action whatever
    # the cue); 3e-4 keeps it near 0.6 and learns the task.
    "vqvae": {"vqvae_config": {"wm_lr": 1e-3, "policy_lr": 3e-4}},
}
"""Per agent: config overrides of the debug preset (``TrainConfig`` fields, nested dicts)."""

ENV_STEPS = {"hanoiworld/delayed": 800, "hanoiworld/bandit": 1200}
"""Env steps per run (the debug preset warms up for 40)."""
EVAL_EPISODES = 20
"""Greedy episodes on held-out seeds 100000.. (the toy episodes are 4-5 steps)."""
FRACTION = 0.75
"""The greedy return must reach this fraction of the optimal return ..."""
MARGIN = {"hanoiworld/delayed": 0.5, "hanoiworld/bandit": 1.0}
"""... and beat the uniform policy's return by this much (delayed: optimal 1, uniform 0;
bandit: optimal 4, uniform 4/3)."""


TRAIN_RATIO = {"hanoiworld": 128.0, "dreamerv3": 128.0, "vqvae": 16.0}
"""Replayed steps per env step: one update per env step for the RSSM agents (B16 x T8) and for
the VQ-VAE agent as its test has always run (its debug world-model batch, 16 steps)."""


def bar(task: str) -> float:
    """The greedy return a run must reach: max(FRACTION x optimal, uniform + margin)."""
    import gymnasium

    import hanoiworld_jax.envs  # noqa: F401  (registers the toy ids)

    env = gymnasium.make(task).unwrapped
    return max(FRACTION * env.optimal_return, env.uniform_return + MARGIN[task])


def _flags(prefix: str, values: dict[str, Any]) -> list[str]:
    flags = []
    for key, value in values.items():
        name = f"{prefix}.{key.replace('_', '-')}"
        if isinstance(value, dict):
            flags += _flags(name, value)
        else:
            flags += [f"--{name}", str(value)]
    return flags


def cli_args(agent: str, task: str) -> list[str]:
    """The ``hanoiworld train`` arguments of a known-answer run (without --run-dir, --seed)."""
    args = [
        "--agent", agent, "--task", task, "--preset", "debug",
        "--env-steps", str(ENV_STEPS[task]), "--train-ratio", str(TRAIN_RATIO[agent]),
        "--eval-episodes", str(EVAL_EPISODES), "--checkpoint-every", "100000",
    ]  # fmt: skip
    for field, values in LEARNING[agent].items():
        args += _flags(field.replace("_", "-"), values)
    return args


def train_config(
    agent: str, task: str, run_dir: Path, seed: int = 0, **overrides: Any
) -> TrainConfig:
    """The :class:`TrainConfig` of a known-answer run; ``overrides`` replace or extend
    :data:`LEARNING`'s fields (e.g. ``agent_config={"actor_critic": {"actor_lr": 1e-9}}``)."""
    from hanoiworld_jax.agents.config import AgentConfig
    from hanoiworld_jax.agents.vqvae import VQAgentConfig
    from hanoiworld_jax.config_overrides import overrides_from_dict

    kwargs: dict[str, Any] = {}
    for field, values in {**LEARNING[agent], **overrides}.items():
        cls = VQAgentConfig if field == "vqvae_config" else AgentConfig
        kwargs[field] = overrides_from_dict(cls, values)
    return TrainConfig(
        agent=agent,
        task=task,
        preset="debug",
        seed=seed,
        env_steps=ENV_STEPS[task],
        train_ratio=TRAIN_RATIO[agent],
        eval_episodes=EVAL_EPISODES,
        checkpoint_every=100_000,  # one checkpoint, at the end: saves cost seconds each
        run_dir=run_dir,
        progress=False,
        **kwargs,
    )
