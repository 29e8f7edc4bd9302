"""The evaluation protocol's episodes on Ray actors (host; ``hanoiworld evaluate --backend ray``).

Episode ``i`` is reset with seed ``seed + i`` wherever it runs, and every policy the harness
evaluates is a pure function of that seed (the scripted ones reseed per episode, the trained
agent folds the seed into its key), so spreading the episodes over actors gives the records the
local harness gives, byte for byte in ``episodes.jsonl``; the harness
(:func:`hanoiworld_jax.evaluation.run_evaluation`) writes them, the summary and the videos as it
does locally. Episodes are dealt round robin (index ``i`` to actor ``i mod K``), each actor
running its share on one env, one after the other.

The policy is built inside each actor by a picklable factory: a scripted policy by name, or
the trained agent from its config, its encoder bundle's files and its parameters (shipped, so
no shared filesystem is needed). Training's own evaluations (end of ``train``, the learning
curve) run on the run's collector actors instead (``RayCollection.evaluate``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from hanoiworld_jax.distributed.collectors import make_eval_env, run_items, written_bundle
from hanoiworld_jax.distributed.runtime import (
    init_ray,
    pin_current_process,
    require_ray,
    worker_env,
)


@dataclasses.dataclass(frozen=True)
class AgentPolicyFactory:
    """Builds a trained agent's greedy evaluation policy inside an actor.

    Attributes:
        train_cfg: the run's ``TrainConfig``.
        bundle: its encoder bundle's files (``collectors.bundle_files``) or None.
        params: the agent's parameters as numpy arrays.
        key: the evaluation key (``jax.random.key_data``) as a tuple.
    """

    train_cfg: Any
    bundle: dict[str, bytes] | None
    params: Any
    key: tuple[int, ...]
    sample: bool = False
    """Draw actions from the policy instead of its mode (``EvalAgentPolicy``)."""

    def __call__(self) -> Any:
        import jax

        from hanoiworld_jax.agents.registry import agent_module
        from hanoiworld_jax.training.agent import build_agent
        from hanoiworld_jax.training.observation import setup_observation
        from hanoiworld_jax.training.policies import EvalAgentPolicy

        with written_bundle(self.bundle) as bundle_path:
            obs = setup_observation(self.train_cfg, bundle_path)
        agent = build_agent(self.train_cfg, obs)
        act_fn = agent_module(agent).make_act_fn(agent)
        key = jax.numpy.asarray(self.key, jax.numpy.uint32)
        params = jax.device_put(self.params)
        return EvalAgentPolicy(agent, act_fn, params, obs, key, sample=self.sample)


def scripted_policy_factory(name: str, *, action: str, seed: int, scripted: bool) -> Callable:
    """The factory of a scripted policy (``random`` over the action space on a task that is
    not a driving task), as the local harness builds it."""
    if not scripted:
        from hanoiworld_jax.envs.external import SpaceRandomPolicy

        return functools.partial(SpaceRandomPolicy, seed)
    from hanoiworld_jax.envs.scripted import make_scripted_policy

    return functools.partial(make_scripted_policy, name, action=action, seed=seed)


class EvalActor:
    """A Ray actor with one evaluation env and one policy; runs its share of the episodes."""

    def __init__(
        self,
        eval_cfg: Any,
        policy_factory: Callable[[], Any],
        env_factory: Callable[..., Any] | None,
        render: bool,
        slot: int,
        num_cpus: int = 1,
    ) -> None:
        pin_current_process(num_cpus, slot)
        self.eval_cfg = eval_cfg
        self.policy = policy_factory()
        self.env = make_eval_env(eval_cfg, env_factory, render)

    def run(self, items: Sequence[tuple[int, int, bool]]) -> list[tuple[Any, Any]]:
        return run_items(self.env, self.policy, self.eval_cfg, items)

    def close(self) -> None:
        self.env.close()


def ray_episode_runner(
    eval_cfg: Any,
    policy_factory: Callable[[], Any],
    *,
    env_factory: Callable[..., Any] | None = None,
    workers: int = 2,
    address: str | None = None,
    num_cpus: int = 1,
) -> Callable[[Sequence[tuple[int, int, bool]], bool], list[tuple[Any, Any]]]:
    """An ``episode_runner`` for :func:`~hanoiworld_jax.evaluation.run_evaluation`: the
    episodes dealt round robin over ``workers`` :class:`EvalActor`\\ s (started per call and
    stopped after it; a local cluster this call started is shut down after it).

    An actor that dies is restarted by Ray and its share rerun (``max_task_retries``): an
    episode is a pure function of its seed, so a rerun gives the same record.
    """
    if workers < 1:
        raise ValueError(f"ray workers must be >= 1, got {workers}")

    def run(items: Sequence[tuple[int, int, bool]], render: bool) -> list[tuple[Any, Any]]:
        owns = init_ray(address)  # before `import ray`: Ray reads its auth mode at import
        ray = require_ray()
        actors = []
        try:
            cls = ray.remote(EvalActor).options(
                num_cpus=num_cpus,
                max_restarts=3,
                max_task_retries=3,
                runtime_env={"env_vars": worker_env(num_cpus)},
            )
            count = max(1, min(workers, len(items)))
            actors = [
                cls.remote(eval_cfg, policy_factory, env_factory, render, slot, num_cpus)
                for slot in range(count)
            ]
            shares = [list(items[j::count]) for j in range(count)]
            results = ray.get([a.run.remote(s) for a, s in zip(actors, shares, strict=True)])
        finally:
            for actor in actors:
                ray.kill(actor)
            if owns:
                ray.shutdown()
        out = [item for share in results for item in share]
        return sorted(out, key=lambda item: item[0].index)

    return run


def params_to_numpy(params: Any) -> Any:
    """A parameter pytree as numpy arrays (what pickles into an actor)."""
    import jax

    return jax.tree.map(np.asarray, jax.device_get(params))
