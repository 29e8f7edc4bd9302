"""Env steps/s of Ray collector actors against the subprocess collector, and one call's overhead.

Lines (``--policies``):

- ``ray_collect/collector`` per (backend, collectors, policy): a collect phase of ``--steps``
  policy calls through ``train``'s collection interface, timed end to end on the learner (for
  Ray: the request, the actors stepping, the steps' transfer and their copy into the queue).
  ``random``: the warm-up policy, frames stored (a pixel agent's replay). ``agent``: HanoiWorld's
  real path: the frozen encoder once per env step (a random bundle, ``tiny`` backbone) and the
  agent's act function (preset ``--agent-size``) where the envs are, embeddings stored.
  ``backend=subprocess`` is :class:`~hanoiworld_jax.training.collection.LocalCollection`
  (1 env in process, 2 in worker processes), ``backend=ray`` one env per actor (1 CPU each).
- ``ray_collect/rollout_overhead``: one collect request of 0 env steps to 1 actor (request,
  actor call, empty result): what a phase pays per request beyond stepping.

A local cluster is started with this machine's CPUs (``init_ray``); actors start (and compile
their act function) before timing: ``startup_s`` and ``compile_s`` report that.

Run: ``PYTHONPATH=. .venv/bin/python -m benchmarks.bench_ray_collect [--tasks highway-fast]``.
"""

from __future__ import annotations

import argparse
import functools
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

POLICIES = ("random", "agent")


def _saved_bundle(smoke: bool, root: Path) -> Path:
    """A random encoder bundle written to disk (actors receive its files)."""
    import jax

    from benchmarks.bench_encoder import random_bundle
    from hanoiworld_jax.encoder.bundle import save_bundle
    from hanoiworld_jax.encoder.config import HeadConfig

    head = HeadConfig(features=16, hidden=16, pool_grid=(2, 2)) if smoke else HeadConfig()
    bundle = random_bundle("tiny", head)
    return save_bundle(
        root / "bundle",
        bundle.backbone_config,
        jax.device_get(bundle.params["backbone"]),
        bundle.head,
        jax.device_get(bundle.params["head"]),
        bundle.image_size,
        metadata={"random": True},
        clip_frames=bundle.clip_frames,
    )


def _setup(policy: str, task: str, args: argparse.Namespace, root: Path) -> dict[str, Any]:
    """Config, observation, agent, act function and parameters of one policy kind."""
    import jax
    import numpy as np

    from hanoiworld_jax.agents.registry import agent_module
    from hanoiworld_jax.training import TrainConfig, build_agent, setup_observation

    preset = "debug" if args.smoke else "quick"
    if policy == "agent":
        cfg = TrainConfig(
            agent="hanoiworld",
            task=task,
            preset=preset,
            encoder=_saved_bundle(args.smoke, root),
            progress=False,
        )
    else:
        cfg = TrainConfig(agent="dreamerv3", task=task, preset=preset, progress=False)
    obs = setup_observation(cfg)
    agent = build_agent(cfg, obs)
    api = agent_module(agent)
    params = api.init_state(agent, jax.random.PRNGKey(0)).params
    spec = {obs.key: obs.spec, "action": ((), np.int32)}
    return {
        "cfg": cfg,
        "obs": obs,
        "agent": agent,
        "act_fn": api.make_act_fn(agent),
        "params": params,
        "spec": spec,
    }


def _collection(backend: str, envs: int, s: dict[str, Any], capacity: int) -> Any:
    from hanoiworld_jax.envs import make_task_env
    from hanoiworld_jax.replay import TransitionQueue
    from hanoiworld_jax.training.collection import LocalCollection, PolicyHost, make_collector

    cfg, obs = s["cfg"], s["obs"]
    env_fn = functools.partial(make_task_env, cfg.task, reward=cfg.reward, action=cfg.action)
    queue = TransitionQueue(capacity * envs, envs, s["spec"], seed=0)
    if backend == "ray":
        from hanoiworld_jax.distributed.collectors import RayCollection

        return RayCollection(cfg, obs, env_fn, queue, seed=0, num_envs=envs, envs_per_actor=1)
    collector = make_collector(obs, env_fn, envs, queue, seed=0)
    return LocalCollection(collector, PolicyHost(s["agent"], s["act_fn"], envs))


def _spec(policy: str) -> Any:
    import jax
    import numpy as np

    from hanoiworld_jax.training.collection import PolicySpec

    if policy == "random":
        return PolicySpec("random", seed=0)
    return PolicySpec("agent", key=tuple(int(k) for k in np.asarray(jax.random.PRNGKey(1))))


def bench_config(
    backend: str, envs: int, policy: str, s: dict[str, Any], args: argparse.Namespace
) -> dict[str, Any]:
    from benchmarks import common

    calls_total = args.steps * (args.repeats + args.warmup) + 2
    config = {
        "task": s["cfg"].task,
        "backend": backend,
        "collectors": envs,
        "envs": envs,
        "policy": policy,
        "steps_per_call": args.steps,
    }
    spec = _spec(policy)
    params = s["params"] if policy == "agent" else None
    t0 = time.perf_counter()
    collection = _collection(backend, envs, s, calls_total)
    startup_s = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        collection.collect(spec, params, 1)  # compiles the policy (and encoder) where it runs
        first_s = time.perf_counter() - t0
        for _ in range(args.warmup):
            collection.collect(spec, params, args.steps)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            collection.collect(spec, params, args.steps)
            times.append(time.perf_counter() - t0)
        overhead = None
        if backend == "ray" and envs == 1:
            empty = []
            for _ in range(max(5, args.repeats)):
                t0 = time.perf_counter()
                collection.collect(spec, params, 0)
                empty.append(time.perf_counter() - t0)
            overhead = common.summarize(empty)
    finally:
        collection.close()
    line = common.record(
        "ray_collect/collector",
        config,
        {"compile_s": first_s, **common.summarize(times)},
        items=args.steps * envs,
        unit="env_steps/s",
        startup_s=startup_s,
        note="compile_s is the first collect call (jit compiles where the policy runs + 1 step)",
    )
    lines = [line]
    if overhead is not None:
        lines.append(
            common.record(
                "ray_collect/rollout_overhead",
                {**config, "steps_per_call": 0},
                {"compile_s": None, **overhead},
                items=1,
                unit="calls/s",
                note="one collect request of 0 env steps to 1 actor: request + call + result",
            )
        )
    return lines


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from benchmarks import common

    parser.add_argument(
        "--tasks", type=common.csv_list, default=None, help="tasks (default highway-fast)"
    )
    parser.add_argument(
        "--collectors", type=common.int_list, default=None, help="env/actor counts (default 1,2)"
    )
    parser.add_argument(
        "--policies", type=common.csv_list, default=None, help="random, agent (default both)"
    )
    parser.add_argument(
        "--backends",
        type=common.csv_list,
        default=None,
        help="subprocess, ray (default both)",
    )
    parser.add_argument(
        "--steps", type=int, default=None, help="policy calls per timed repeat (default 64)"
    )


def main(argv: Sequence[str] | None = None) -> None:
    from benchmarks import common

    args = common.parse_args(__doc__.splitlines()[0], argv, add_arguments, repeats=5, warmup=1)
    args.tasks = args.tasks or ["highway-fast"]
    args.collectors = args.collectors or ([1] if args.smoke else [1, 2])
    args.policies = args.policies or (["random"] if args.smoke else list(POLICIES))
    args.backends = args.backends or ["subprocess", "ray"]
    args.steps = args.steps or (2 if args.smoke else 64)
    for name in args.policies:
        if name not in POLICIES:
            raise SystemExit(f"unknown policy {name!r}; choose from {POLICIES}")
    for name in args.backends:
        if name not in ("subprocess", "ray"):
            raise SystemExit(f"unknown backend {name!r}; choose from subprocess, ray")
    from hanoiworld_jax.distributed.runtime import init_ray

    # Before JAX starts its threads (Ray forks its daemons from this process).
    started = init_ray() if "ray" in args.backends else False
    try:
        with tempfile.TemporaryDirectory(prefix="bench_ray_collect_") as tmp:
            for task in args.tasks:
                for policy in args.policies:
                    setup = _setup(policy, task, args, Path(tmp))
                    for backend in args.backends:
                        for envs in args.collectors:
                            for line in bench_config(backend, envs, policy, setup, args):
                                common.emit(line, args.out)
    finally:
        if started:
            import ray

            ray.shutdown()


if __name__ == "__main__":
    main()
