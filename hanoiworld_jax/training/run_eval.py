"""Run evaluation (host): the trained agent's greedy policy on held-out seeds, at the end of
``train`` and for ``hanoiworld evaluate --run-dir DIR``, through the same harness as the
scripted floors.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hanoiworld_jax.training.agent import build_agent
from hanoiworld_jax.training.config import TrainConfig
from hanoiworld_jax.training.observation import Observation, setup_observation
from hanoiworld_jax.training.policies import EvalAgentPolicy

log = logging.getLogger(__name__)


def eval_env_factory(
    obs: Observation, action_repeat: int = 1
) -> tuple[Callable[..., Any] | None, bool]:
    """``(env_factory, needs_frames)`` of the harness for a run's observation and action
    repeat (the run's ``cfg.action_repeat``: its agent decides every that many task steps).

    The frame agents read the rendered frames (the harness's default env, None, when there is
    no repeat). The kinematics control reads the env's state vector, so its env is made with
    ``obs="kinematics"``: the policy gets the vector, and the frames, drawn when a video is
    recorded, reach the video through ``info["frame"]``.
    """
    if obs.key != "vector" and action_repeat == 1:
        return None, True
    from hanoiworld_jax.envs import make_agent_env

    mode = "kinematics" if obs.key == "vector" else "frames"
    factory = functools.partial(make_agent_env, obs=mode, action_repeat=action_repeat)
    return factory, mode == "frames"


def run_keys(seed: int) -> tuple[Any, Any, Any, Any]:
    """A run's four root keys from its seed: ``(init, act, train, eval)``.

    One split for the train loop and ``hanoiworld evaluate --run-dir``: the latter acts with
    the eval key the run's own final and selected evaluations used (the RSSM agents sample
    their posterior even when the action is the mode), so on the run's evaluation seeds it
    gives those episodes again.
    """
    import jax

    return tuple(jax.random.split(jax.random.PRNGKey(seed), 4))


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
    seed: int | None = None,
    video_episodes: int | None = None,
    collection: Any = None,
    params_version: int = 0,
    env_factory: Callable[..., Any] | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Greedy-policy evaluation on held-out seeds through the common harness.

    Args:
        episodes, seed, video_episodes: default the final evaluation's (the preset's episodes
            and video, ``cfg.eval_seed``); the evaluations during training pass their own.
        collection: the run's collection backend; one with an ``evaluate`` method (Ray
            collector actors) runs the episodes, the records the same as here.
        params_version: the parameters' version (update count) for such a backend.
        env_factory: builds the env of the local episodes, called as ``make_task_env`` is
            (default: the observation's, :func:`eval_env_factory`); the asynchronous
            evaluation during training passes one whose env lives in a worker process.
        workers: local episodes at once, each env in a worker process and its policy in a
            thread here (``EvalConfig.workers``; the same records as 1); the final and the
            selected checkpoint's evaluations pass the preset's ``eval_workers``. Not used
            when ``collection`` runs the episodes.
    """
    from hanoiworld_jax.evaluation import EvalConfig, run_evaluation

    sched = cfg.schedule
    default_factory, needs_frames = eval_env_factory(obs, cfg.action_repeat)
    env_factory = default_factory if env_factory is None else env_factory
    eval_cfg = EvalConfig(
        task=cfg.task,
        policy=cfg.agent_name,
        episodes=episodes or sched.eval_episodes,
        seed=cfg.eval_seed if seed is None else seed,
        reward=cfg.reward,
        action=cfg.action,
        out=out,
        video_episodes=sched.video_episodes if video_episodes is None else video_episodes,
        # The frame agents always need frames; the kinematics control only for its videos.
        render=True if needs_frames else None,
        workers=1 if hasattr(collection, "evaluate") else workers,
    )

    def policy_factory() -> EvalAgentPolicy:
        return EvalAgentPolicy(agent, act_fn, params, obs, key)

    policy = policy_factory()
    runner = None
    if hasattr(collection, "evaluate"):

        def runner(items: list[tuple[int, int, bool]], render: bool) -> list[Any]:
            return collection.evaluate(eval_cfg, params, params_version, key, items, render)

    return run_evaluation(
        eval_cfg,
        policy=policy,
        policy_name=cfg.agent_name,
        needs_frames=needs_frames,
        env_factory=env_factory,
        episode_runner=runner,
        policy_factory=policy_factory,
    )


def train_config_from_json(saved: dict[str, Any]) -> TrainConfig:
    """The ``TrainConfig`` of a run from its ``config.json`` ``train`` entry (paths and the
    nested ``--agent-config``/``--pixel-config``/``--vqvae-config`` overrides rebuilt;
    ``resume``/``fresh_replay`` dropped; keys of other versions ignored)."""
    from hanoiworld_jax.config_overrides import overrides_from_dict
    from hanoiworld_jax.training import config as config_module

    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    overrides = {
        "agent_config": config_module.AgentConfigOverrides.target,
        "pixel_config": config_module.PixelConfigOverrides.target,
        "vqvae_config": config_module.VQAgentConfigOverrides.target,
    }
    values: dict[str, Any] = {}
    for key, value in saved.items():
        if key not in fields or key in ("resume", "fresh_replay"):
            continue
        if key in overrides:
            value = overrides_from_dict(overrides[key], value)
        elif key in ("encoder", "run_dir") and value is not None:
            value = Path(value)
        values[key] = value
    return TrainConfig(**values)


def _restore_final(run_dir: Path, template: Any, keep: int) -> Any:
    """The state of the run's newest checkpoint that restores (each damaged newer one is a
    warning). A reader takes no lock and changes nothing: it may run beside a live `train`."""
    from hanoiworld_jax.checkpoint import Checkpointer

    if not (run_dir / "checkpoints").is_dir():
        raise FileNotFoundError(f"{run_dir / 'checkpoints'} holds no checkpoint to evaluate")
    checkpointer = Checkpointer(run_dir / "checkpoints", keep=keep, read_only=True)
    try:
        restored = checkpointer.restore_newest(template)
    finally:
        checkpointer.close()
    if restored is None:
        raise FileNotFoundError(f"{run_dir / 'checkpoints'} holds no checkpoint to evaluate")
    return restored[1]


def _restore_selected(run_dir: Path, template: Any) -> Any:
    """The state of the run's selected checkpoint (the best evaluation during training)."""
    from hanoiworld_jax.training.selection import SELECTED_DIR, CurveSelection

    if not (run_dir / SELECTED_DIR).is_dir():
        raise FileNotFoundError(
            f"{run_dir / SELECTED_DIR} does not exist: the run made no evaluation during "
            "training (eval_every 0) or predates checkpoint selection; evaluate its final "
            "checkpoint instead (--checkpoint final)"
        )
    selection = CurveSelection(run_dir, read_only=True)
    try:
        state, point = selection.restore(template)
    finally:
        selection.close()
    log.info(
        "evaluating the selected checkpoint: update %s, env step %s (curve return %s, "
        "collision rate %s)",
        point.get("updates"),
        point.get("env_steps"),
        point.get("reward"),
        point.get("collision_rate"),
    )
    return state


@dataclasses.dataclass(frozen=True)
class TrainedAgent:
    """A run's trained agent, rebuilt from its directory (:func:`load_trained_agent`)."""

    train_cfg: TrainConfig
    saved: dict[str, Any]
    """The run's ``config.json``."""
    obs: Observation
    agent: Any
    state: Any
    """The restored train state (``state.params`` are the agent's parameters)."""


def load_trained_agent(run_dir: str | Path, checkpoint: str = "final") -> TrainedAgent:
    """The agent of a run directory: its config, observation pipeline, networks and the state
    of its ``final`` (newest restorable) or ``selected`` checkpoint. Reads only.

    Raises:
        FileNotFoundError: not a run directory, or no such checkpoint (the message names the
            fix).
    """
    import jax

    from hanoiworld_jax.agents.registry import agent_module

    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    if not config_path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    saved = json.loads(config_path.read_text())
    train_cfg = train_config_from_json(saved["train"])
    obs = setup_observation(train_cfg, saved["encoder_bundle"])
    agent = build_agent(train_cfg, obs)
    state = agent_module(agent).init_state(agent, jax.random.PRNGKey(0))
    if checkpoint == "selected":
        state = _restore_selected(run_dir, state)
    else:
        state = _restore_final(run_dir, state, train_cfg.keep_checkpoints)
    return TrainedAgent(train_cfg, saved, obs, agent, state)


def evaluate_run(eval_cfg: Any) -> dict[str, Any]:
    """``hanoiworld evaluate --run-dir DIR``: the trained agent of a run on the given seeds."""
    from hanoiworld_jax.agents.registry import agent_module
    from hanoiworld_jax.evaluation import run_evaluation

    run_dir = Path(eval_cfg.run_dir)
    trained = load_trained_agent(run_dir, eval_cfg.checkpoint)
    train_cfg, saved, obs, agent = trained.train_cfg, trained.saved, trained.obs, trained.agent
    state = trained.state
    api = agent_module(agent)
    eval_cfg = dataclasses.replace(
        eval_cfg,
        task=train_cfg.task if eval_cfg.task is None else eval_cfg.task,
        action=train_cfg.action if eval_cfg.action is None else eval_cfg.action,
    )
    if eval_cfg.task != train_cfg.task:
        log.warning("evaluating an agent trained on %s on %s", train_cfg.task, eval_cfg.task)
    # The run's own eval key, not one from the episode seeds: the final evaluation's seeds
    # then give its episodes again (each episode folds its seed into the key).
    key_eval = run_keys(train_cfg.seed)[3]
    act_fn = api.make_act_fn(agent)

    def policy_factory() -> EvalAgentPolicy:
        return EvalAgentPolicy(agent, act_fn, state.params, obs, key_eval, sample=eval_cfg.sample)

    policy = policy_factory()
    cfg = dataclasses.replace(eval_cfg, out=eval_cfg.out_dir)
    env_factory, needs_frames = eval_env_factory(obs, train_cfg.action_repeat)
    runner = None
    if cfg.backend == "ray":
        from hanoiworld_jax.distributed.collectors import bundle_files
        from hanoiworld_jax.distributed.evaluation import (
            AgentPolicyFactory,
            params_to_numpy,
            ray_episode_runner,
        )

        # The agent travels whole (config, encoder files, parameters): no shared filesystem.
        factory = AgentPolicyFactory(
            train_cfg,
            bundle_files(saved["encoder_bundle"]),
            params_to_numpy(state.params),
            tuple(int(k) for k in np.asarray(key_eval)),
            sample=eval_cfg.sample,
        )
        runner = ray_episode_runner(
            cfg,
            factory,
            env_factory=env_factory,
            workers=cfg.ray_workers,
            address=cfg.ray_address,
        )
    return run_evaluation(
        cfg,
        policy=policy,
        policy_name=train_cfg.agent_name,
        needs_frames=needs_frames,
        env_factory=env_factory,
        episode_runner=runner,
        policy_factory=policy_factory,
    )
