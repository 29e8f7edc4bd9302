"""Run evaluation (host): the trained agent's greedy policy on held-out seeds, at the end of
``train`` and for ``hanoiworld evaluate --run-dir DIR``, through the same harness as the
scripted floors.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

from hanoiworld_jax.training.agent import build_agent
from hanoiworld_jax.training.config import TrainConfig
from hanoiworld_jax.training.observation import Observation, setup_observation
from hanoiworld_jax.training.policies import EvalAgentPolicy

log = logging.getLogger(__name__)


def evaluate_agent(
    cfg: TrainConfig,
    agent: Any,
    act_fn: Any,
    params: Any,
    obs: Observation,
    key: Any,
    *,
    out: Path,
    episodes: int | None = None,
) -> dict[str, Any]:
    """Greedy-policy evaluation on held-out seeds through the common harness."""
    from hanoiworld_jax.evaluation import EvalConfig, run_evaluation

    sched = cfg.schedule
    eval_cfg = EvalConfig(
        task=cfg.task,
        policy=cfg.agent,
        episodes=episodes or sched.eval_episodes,
        seed=cfg.eval_seed,
        reward=cfg.reward,
        action=cfg.action,
        out=out,
        video_episodes=sched.video_episodes,
        render=True,
    )
    policy = EvalAgentPolicy(agent, act_fn, params, obs, key)
    return run_evaluation(eval_cfg, policy=policy, policy_name=cfg.agent, needs_frames=True)


def evaluate_run(eval_cfg: Any) -> dict[str, Any]:
    """``hanoiworld evaluate --run-dir DIR``: the trained agent of a run on the given seeds."""
    import jax

    from hanoiworld_jax.agents.registry import agent_module
    from hanoiworld_jax.checkpoint import Checkpointer
    from hanoiworld_jax.evaluation import run_evaluation

    run_dir = Path(eval_cfg.run_dir)
    config_path = run_dir / "config.json"
    if not config_path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    saved = json.loads(config_path.read_text())
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    train_cfg = TrainConfig(
        **{
            k: (Path(v) if k in ("encoder", "run_dir") and v is not None else v)
            for k, v in saved["train"].items()
            if k in train_fields and k not in ("resume", "fresh_replay")
        }
    )
    if eval_cfg.task != train_cfg.task:
        log.warning("evaluating an agent trained on %s on %s", train_cfg.task, eval_cfg.task)
    obs = setup_observation(train_cfg, saved["encoder_bundle"])
    agent = build_agent(train_cfg, obs)
    api = agent_module(agent)
    state = api.init_state(agent, jax.random.PRNGKey(0))
    if not (run_dir / "checkpoints").is_dir():
        raise FileNotFoundError(f"{run_dir / 'checkpoints'} holds no checkpoint to evaluate")
    # A reader takes no lock and changes nothing: it may run beside a live `train`, and it
    # evaluates the newest checkpoint that restores (each damaged newer one is a warning).
    checkpointer = Checkpointer(
        run_dir / "checkpoints", keep=train_cfg.keep_checkpoints, read_only=True
    )
    try:
        restored = checkpointer.restore_newest(state)
    finally:
        checkpointer.close()
    if restored is None:
        raise FileNotFoundError(f"{run_dir / 'checkpoints'} holds no checkpoint to evaluate")
    _, state, _, _, _ = restored
    policy = EvalAgentPolicy(
        agent, api.make_act_fn(agent), state.params, obs, jax.random.PRNGKey(eval_cfg.seed)
    )
    cfg = dataclasses.replace(eval_cfg, out=eval_cfg.out or run_dir / f"eval_seed{eval_cfg.seed}")
    return run_evaluation(cfg, policy=policy, policy_name=train_cfg.agent, needs_frames=True)
