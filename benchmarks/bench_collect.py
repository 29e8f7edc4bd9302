"""Env steps/s of the collector per task, with 1 and N workers and a jitted policy in the loop.

One ``collect/collector`` line per (task, workers, policy):

- ``random``: a jitted uniform-random policy on the frames; frames are stored (as a pixel
  agent's collector does).
- ``agent``: the real HanoiWorld collection path: the encoder bundle's jitted ``embed`` once per
  env step (a random-parameter bundle, ``tiny`` backbone, E = 2048), then the agent's jitted
  act function on the embeddings (``hanoiworld_jax.training.AgentPolicy``, preset
  ``--agent-size``); only embeddings are stored, as ``hanoiworld train`` does.

Every env is wrapped so that it records the time spent inside its own ``reset``/``step``
(in the worker process); ``host_s_per_call`` is then the wall time of a policy call minus the
slowest worker's time inside the env: encoding, acting, queue writes, pickling and pipes.
``compile_s`` is the first ``collect`` call (jit compiles of policy and encoder + one step).

JAX is imported inside functions only: the env workers are spawned and import this module (for
:class:`TimedEnv`), and should not pay for importing JAX.

Run: ``PYTHONPATH=. .venv/bin/python -m benchmarks.bench_collect [--tasks highway-fast]``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

POLICIES = ("random", "agent")


class TimedEnv:
    """Wraps an env and records (start, seconds) of every ``reset``/``step`` it serves.

    Picklable through its constructor arguments (it is built inside the worker process). On
    ``close`` it writes the records to ``log_dir`` as JSON, one file per env instance.
    """

    def __init__(self, env_fn: Callable[[], Any], log_dir: str) -> None:
        self.env = env_fn()
        self.log_dir = log_dir
        self.calls: list[tuple[float, float]] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
        start = time.monotonic()
        out = self.env.reset(seed=seed, options=options)
        self.calls.append((start, time.monotonic() - start))
        return out

    def step(self, action: Any) -> Any:
        start = time.monotonic()
        out = self.env.step(action)
        self.calls.append((start, time.monotonic() - start))
        return out

    def close(self) -> None:
        path = Path(self.log_dir) / f"env-{os.getpid()}-{id(self)}.json"
        path.write_text(json.dumps(self.calls))
        self.env.close()


def _env_seconds(log_dir: Path, windows: Sequence[tuple[float, float]]) -> np.ndarray:
    """[workers, windows] seconds inside the env for calls starting in each window."""
    per_env = []
    for file in sorted(log_dir.glob("env-*.json")):
        calls = np.asarray(json.loads(file.read_text()), np.float64).reshape(-1, 2)
        row = [
            float(calls[(calls[:, 0] >= lo) & (calls[:, 0] < hi), 1].sum()) for lo, hi in windows
        ]
        per_env.append(row)
    return np.asarray(per_env, np.float64).reshape(-1, len(windows))


class _Timed:
    """Wraps a host callable and sums the seconds spent in it."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn
        self.seconds = 0.0

    def __call__(self, *args: Any) -> Any:
        start = time.perf_counter()
        out = np.asarray(self.fn(*args))
        self.seconds += time.perf_counter() - start
        return out


class JaxRandomPolicy:
    """Uniform discrete actions from a jitted ``jax.random.randint`` (keys by fold_in)."""

    def __init__(self, num_envs: int, seed: int = 0) -> None:
        import jax

        self.jax = jax
        self.key = jax.random.PRNGKey(seed)
        self.calls = 0
        self.sample = jax.jit(
            lambda key: jax.random.randint(key, (num_envs,), 0, 5, dtype=np.int32)
        )

    def __call__(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        key = self.jax.random.fold_in(self.key, self.calls)
        self.calls += 1
        return np.asarray(self.sample(key))


def _agent_policy(args: argparse.Namespace, num_envs: int, bundle: Any) -> Any:
    import jax

    from hanoiworld_jax.agents.config import agent_config
    from hanoiworld_jax.agents.hanoiworld import make_agent
    from hanoiworld_jax.agents.world_model_agent import init_state, make_act_fn
    from hanoiworld_jax.training import AgentPolicy, make_action_spec

    agent = make_agent(
        agent_config(args.agent_size), bundle.embed_dim, make_action_spec(args.tasks[0], "discrete")
    )
    state = jax.jit(functools.partial(init_state, agent))(jax.random.PRNGKey(0))
    return AgentPolicy(
        agent, make_act_fn(agent), state.params, num_envs, jax.random.PRNGKey(1), explore=True
    )


@functools.lru_cache(maxsize=2)
def _bundle(backbone: str, smoke: bool) -> Any:
    from benchmarks.bench_encoder import random_bundle
    from hanoiworld_jax.encoder.config import HeadConfig

    head = HeadConfig(features=16, hidden=16, pool_grid=(2, 2)) if smoke else HeadConfig()
    return random_bundle(backbone, head)


def bench_config(task: str, workers: int, policy_name: str, args: argparse.Namespace) -> dict:
    from benchmarks import common
    from hanoiworld_jax.envs import make_env
    from hanoiworld_jax.envs.collector import Collector
    from hanoiworld_jax.replay import TransitionQueue, transition_spec

    calls_total = args.steps * (args.repeats + args.warmup) + 2
    config: dict[str, Any] = {
        "task": task,
        "workers": workers,
        "policy": policy_name,
        "steps_per_call": args.steps,
    }
    encode = policy = None
    if policy_name == "agent":
        bundle = _bundle(args.bundle_backbone, args.smoke)
        encode = _Timed(bundle.embed)
        policy = _Timed(_agent_policy(args, workers, bundle))
        spec = transition_spec(frame_shape=None, embed_dim=bundle.embed_dim)
        config.update(
            backbone=args.bundle_backbone, embed_dim=bundle.embed_dim, agent=args.agent_size
        )
    else:
        policy = _Timed(JaxRandomPolicy(workers))
        spec = transition_spec(frame_shape=(64, 64, 3), embed_dim=None)
    queue = TransitionQueue(max(workers * calls_total, 2 * workers), workers, spec, seed=0)

    with tempfile.TemporaryDirectory(prefix="bench_collect_") as log_dir:
        env_fn = functools.partial(TimedEnv, functools.partial(make_env, task), log_dir)
        t0 = time.perf_counter()
        collector = Collector(
            env_fn,
            workers,
            queue,
            seed=0,
            encode=encode,
            store_frames=policy_name != "agent",
            policy_on_embed=policy_name == "agent",
            clip_frames=bundle.clip_frames if policy_name == "agent" else 1,
        )
        startup_s = time.perf_counter() - t0
        windows: list[tuple[float, float]] = []
        policy_s: list[float] = []
        encode_s: list[float] = []
        try:
            t0 = time.perf_counter()
            collector.collect(policy, 1)  # compiles the policy (and encoder)
            first_s = time.perf_counter() - t0
            for _ in range(args.warmup):
                collector.collect(policy, args.steps)
            for _ in range(args.repeats):
                p0 = policy.seconds
                e0 = encode.seconds if encode is not None else 0.0
                lo = time.monotonic()
                collector.collect(policy, args.steps)
                windows.append((lo, time.monotonic()))
                policy_s.append(policy.seconds - p0)
                encode_s.append((encode.seconds if encode is not None else 0.0) - e0)
            stats = collector.stats
        finally:
            collector.close()
        env_s = _env_seconds(Path(log_dir), windows)
    wall = np.asarray([hi - lo for lo, hi in windows])
    slowest = env_s.max(axis=0) if env_s.size else np.zeros_like(wall)
    timing = {"compile_s": first_s, **common.summarize(wall.tolist())}
    calls = args.steps
    return common.record(
        "collect/collector",
        config,
        timing,
        items=calls * workers,
        unit="env_steps/s",
        startup_s=startup_s,
        env_s_per_step=float(np.median(env_s.mean(axis=0) / calls)) if env_s.size else None,
        host_s_per_call=float(np.median((wall - slowest) / calls)),
        policy_s_per_call=float(np.median(policy_s) / calls),
        encode_s_per_call=float(np.median(encode_s) / calls) if encode is not None else None,
        episodes=stats.episodes,
        worker_restarts=stats.worker_restarts,
        note="compile_s is the first collect call (jit compiles + one step)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from benchmarks import common

    parser.add_argument(
        "--tasks",
        type=common.csv_list,
        default=None,
        help="tasks (default all; smoke highway-fast)",
    )
    parser.add_argument(
        "--workers", type=common.int_list, default=None, help="worker counts (default 1,2)"
    )
    parser.add_argument(
        "--policies", type=common.csv_list, default=None, help="random, agent (default both)"
    )
    parser.add_argument(
        "--steps", type=int, default=None, help="policy calls per timed repeat (default 100)"
    )
    parser.add_argument(
        "--agent-size", default=None, help="agent preset of the act function (default quick)"
    )
    parser.add_argument(
        "--bundle-backbone", default=None, help="backbone of the random encoder (default tiny)"
    )


def main(argv: Sequence[str] | None = None) -> None:
    from benchmarks import common
    from hanoiworld_jax.envs import TASKS

    args = common.parse_args(__doc__.splitlines()[0], argv, add_arguments, repeats=5, warmup=1)
    if args.tasks is None:
        args.tasks = ["highway-fast"] if args.smoke else list(TASKS)
    if args.steps is None:
        args.steps = 2 if args.smoke else 100
    if args.agent_size is None:
        args.agent_size = "debug" if args.smoke else "quick"
    if args.bundle_backbone is None:
        args.bundle_backbone = "debug" if args.smoke else "tiny"
    if args.smoke and args.workers is None and args.policies is None:
        # Both code paths at the least cost: the agent in-process, random with 2 workers.
        pairs = [("agent", 1), ("random", 2)]
    else:
        pairs = [(p, w) for p in args.policies or POLICIES for w in args.workers or [1, 2]]
    unknown = sorted({p for p, _ in pairs if p not in POLICIES})
    if unknown:
        raise SystemExit(f"unknown --policies {unknown}; choose from {POLICIES}")
    for task in args.tasks:
        one_worker: dict[str, float] = {}
        for policy_name, workers in pairs:
            line = bench_config(task, workers, policy_name, args)
            if workers == 1:
                one_worker[policy_name] = line["throughput"]
            elif policy_name in one_worker:
                line["speedup_vs_1_worker"] = line["throughput"] / one_worker[policy_name]
            common.emit(line, args.out)


if __name__ == "__main__":
    main()
