"""``hanoiworld train``: the whole pipeline of one run (host).

1. Encoder bundle: ``--encoder PATH`` (a bundle from ``hanoiworld pretrain-encoder``), or one
   trained now with the preset's encoder-stage config (cached under ``runs/encoders/``).
2. Warm-up: ``warmup_steps`` env steps with a uniformly random policy.
3. Alternating collection (the agent's exploring policy, ``collect_chunk`` policy calls) and
   training (``train_ratio`` replayed steps per env step, i.e. one update per
   ``B * T / train_ratio`` env steps), checkpoints every ``checkpoint_every`` updates.
4. Evaluation on held-out seeds (``eval_seed``, +1, ...) with the agent's greedy policy, through
   the same harness as the scripted floors; then the report (tables, curves, video).

The frozen encoder runs once per env step inside the collector; the policy acts on the same
embedding (rounded to float16, as the world model sees it in replay), so no frame is encoded
twice and replayed samples are never re-encoded.

Resume (``--resume``): the complete train state (parameters, optimiser states, slow critic,
return normalisation, counters, RNG key) comes from the newest orbax checkpoint that restores
and verifies, with the transition-queue file saved in a pair with it (``replay/<update>.npz``),
so no completed work is lost; newer damaged checkpoints are named, set aside and recorded.
Episodes in flight at the kill are cut: their last stored step is marked truncated. Ctrl-C saves
first. A non-finite loss stops the run naming the loss, and the last good checkpoint is kept.
One process trains in a run directory at a time (a lock that dies with its process).

The package, one job per module:

- :mod:`~hanoiworld_jax.training.config`: ``TrainConfig``, the run presets (``RUN_PRESETS``);
- :mod:`~hanoiworld_jax.training.observation`: the encoder bundle of a run and the observation
  adaptor (what replay stores, what the act function reads);
- :mod:`~hanoiworld_jax.training.agent`: the agent (networks + config) of a run;
- :mod:`~hanoiworld_jax.training.policies`: host policies (warm-up random, the agent over N
  envs, the greedy agent in the evaluation protocol);
- :mod:`~hanoiworld_jax.training.loop`: ``train``, the loop above as named phases;
- :mod:`~hanoiworld_jax.training.run_eval`: evaluation of a trained agent (end of ``train``,
  ``hanoiworld evaluate --run-dir``);
- :mod:`~hanoiworld_jax.training.report`: the end-of-run report.
"""

from hanoiworld_jax.training.agent import build_agent, make_action_spec
from hanoiworld_jax.training.config import (
    AGENTS,
    PIXEL_AGENTS,
    RUN_PRESETS,
    NonFiniteLossError,
    RunPreset,
    TrainConfig,
)
from hanoiworld_jax.training.loop import Counters, Run, train
from hanoiworld_jax.training.observation import Observation, resolve_encoder, setup_observation
from hanoiworld_jax.training.policies import AgentPolicy, EvalAgentPolicy, RandomPolicy
from hanoiworld_jax.training.run_eval import evaluate_agent, evaluate_run

__all__ = [
    "AGENTS",
    "PIXEL_AGENTS",
    "RUN_PRESETS",
    "AgentPolicy",
    "Counters",
    "EvalAgentPolicy",
    "NonFiniteLossError",
    "Observation",
    "RandomPolicy",
    "Run",
    "RunPreset",
    "TrainConfig",
    "build_agent",
    "evaluate_agent",
    "evaluate_run",
    "make_action_spec",
    "resolve_encoder",
    "setup_observation",
    "train",
]
