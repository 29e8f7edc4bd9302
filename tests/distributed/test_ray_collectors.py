"""Ray collector actors: the same episodes as the local collector, a debug run end to end,
a collector lost mid-collection, a lost node (``--collector ray``)."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest
import ray

from hanoiworld_jax.agents.registry import agent_module
from hanoiworld_jax.distributed.collectors import RayCollection, split_rows
from hanoiworld_jax.encoder import PRESETS, pretrain_encoder
from hanoiworld_jax.envs import make_task_env
from hanoiworld_jax.envs.collector import Collector
from hanoiworld_jax.evaluation import EvalConfig, run_evaluation
from hanoiworld_jax.logging import read_metrics
from hanoiworld_jax.replay import TransitionQueue
from hanoiworld_jax.training import (
    TrainConfig,
    build_agent,
    evaluate_run,
    setup_observation,
    train,
)
from hanoiworld_jax.training.collection import LocalCollection, PolicyHost, PolicySpec
from hanoiworld_jax.training.run_eval import evaluate_agent
from tests.distributed import crashing_env

pytestmark = [pytest.mark.xdist_group("ray")]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    out = tmp_path_factory.mktemp("encoder")
    cfg = dataclasses.replace(PRESETS["debug"], task="highway-fast", out_dir=out, probe=False)
    return pretrain_encoder(cfg)


def _setup(cfg):
    obs = setup_observation(cfg)
    agent = build_agent(cfg, obs)
    api = agent_module(agent)
    state = api.init_state(agent, jax.random.PRNGKey(3))
    spec = {obs.key: obs.spec, "action": ((), np.int32)}
    return obs, agent, api.make_act_fn(agent), state.params, spec


def _env_fn(cfg):
    import functools

    return functools.partial(make_task_env, cfg.task, reward=cfg.reward, action=cfg.action)


def _collect_twice(collection, params):
    """A warm-up phase then an agent phase, as `train` does them."""
    first = collection.collect(PolicySpec("random", seed=11), None, WARMUP)
    key = tuple(int(k) for k in np.asarray(jax.random.PRNGKey(5)))
    second = collection.collect(PolicySpec("agent", key=key), params, 10, params_version=1)
    return first, second


WARMUP = 48
"""Warm-up steps of the identity test: long enough for random driving to end episodes (so the
seeds of later episodes are compared too)."""


def _queue_arrays(queue):
    return {k: v[:, : WARMUP + 10].copy() for k, v in queue._data.items()}


def test_split_rows__consecutive_groups():
    assert split_rows(5, 2) == [(0, 2), (2, 4), (4, 5)]
    assert split_rows(2, 1) == [(0, 1), (1, 2)]
    with pytest.raises(ValueError):
        split_rows(0, 1)


def test_ray_collectors__same_steps_and_evaluation_as_the_local_collector(ray_local, tmp_path):
    """Frames agent (its frames are in replay): warm-up steps identical with 2 actors, every
    step identical with 1 actor owning both envs, evaluation records identical; frames real."""
    cfg = TrainConfig(agent="dreamerv3", task="highway-fast", preset="debug", progress=False)
    obs, agent, act_fn, params, spec = _setup(cfg)
    env_fn = _env_fn(cfg)

    local_queue = TransitionQueue(200, 2, spec, seed=0)
    collector = Collector(env_fn, 2, local_queue, seed=7, store_frames=True, subprocess=False)
    local = LocalCollection(collector, PolicyHost(agent, act_fn, 2, convert=obs.policy_obs))
    local_results = _collect_twice(local, params)
    local.close()
    want = _queue_arrays(local_queue)

    warm = slice(0, WARMUP)  # the warm-up phase's steps
    # Two actors, one env each (two processes): the warm-up's steps are the local ones, and the
    # frames drawn inside the actors are real.
    queue = TransitionQueue(200, 2, spec, seed=0)
    two = RayCollection(cfg, obs, env_fn, queue, seed=7, num_envs=2, envs_per_actor=1)
    try:
        first = two.collect(PolicySpec("random", seed=11), None, WARMUP)
        assert len({w["pid"] for w in two.where()}) == 2
    finally:
        two.close()
    got = _queue_arrays(queue)
    for key in want:
        np.testing.assert_array_equal(got[key][:, warm], want[key][:, warm], err_msg=key)
    np.testing.assert_array_equal(first.action_counts, local_results[0].action_counts)
    # Episodes ended and new ones began: their seeds (seed + env + N * k) were compared too.
    assert local_results[0].episodes and got["is_first"][:, 1:WARMUP].any()
    assert [(e.seed, e.episode_return) for e in first.episodes] == [
        (e.seed, e.episode_return) for e in local_results[0].episodes
    ]
    frames = got["frame"][:, warm]
    assert frames.std() > 10 and (frames.reshape(-1, 3).max(0) > 100).all()

    # One actor stepping both envs samples with the local key: every step is the local one's,
    # and so are the evaluation records.
    queue = TransitionQueue(200, 2, spec, seed=0)
    one = RayCollection(cfg, obs, env_fn, queue, seed=7, num_envs=2, envs_per_actor=2)
    try:
        results = _collect_twice(one, params)
        got = _queue_arrays(queue)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        for phase in (0, 1):
            assert [(e.seed, e.episode_return) for e in results[phase].episodes] == [
                (e.seed, e.episode_return) for e in local_results[phase].episodes
            ]
        key = jax.random.PRNGKey(9)
        common = dict(episodes=3, seed=100_000, video_episodes=0)
        args = (cfg, agent, act_fn, params, obs, key)
        here = evaluate_agent(*args, out=tmp_path / "a", **common)
        there = evaluate_agent(
            *args, out=tmp_path / "b", collection=one, params_version=1, **common
        )
    finally:
        one.close()
    local_records = (tmp_path / "a/episodes.jsonl").read_text()
    assert local_records == (tmp_path / "b/episodes.jsonl").read_text()
    assert len(local_records.splitlines()) == 3 and here["reward"] == there["reward"]


def _ray_debug_config(run_dir, bundle, task, **kwargs):
    """A debug HanoiWorld run on Ray collectors: 60 env steps, 20 of warm-up, 2 eval episodes."""
    defaults = dict(
        preset="debug",
        task=task,
        encoder=bundle,
        run_dir=run_dir,
        env_steps=60,
        warmup_steps=20,
        eval_episodes=2,
        collector="ray",
        progress=False,
    )
    return TrainConfig(**{**defaults, **kwargs})


def test_train__collector_ray_run_survives_a_dead_actor_and_reaches_its_evaluation(
    ray_local, tmp_path, bundle
):
    """A debug run on two collector actors (warm-up, agent collection, the evaluation on the
    actors) in which an env's process dies once mid-collection (``os._exit``): the actor is
    restarted, its episode in flight dropped and counted, all env steps delivered, the run
    reaches its evaluation; then ``evaluate --run-dir --backend ray`` gives the local records.
    (One run for both: each costs a minute of CI on 2 cores.)"""
    marker = tmp_path / "crashed"
    crashing_env.PLAN.write_text(json.dumps({"marker": str(marker), "at_step": 9}))
    run_dir = tmp_path / "run"
    try:
        task = "tests.distributed.crashing_env:make"
        summary = train(_ray_debug_config(run_dir, bundle, task, num_envs=2))
    finally:
        crashing_env.PLAN.unlink(missing_ok=True)
    assert marker.exists(), "no env process died: the test did not test anything"
    assert summary["episodes"] == 2 and summary["first_seed"] == 100_000
    timings = json.loads((run_dir / "timings.json").read_text())
    # All env steps were delivered; the dead actor's one env lost its episode in flight.
    assert timings["env_steps"] == 60 and timings["dropped_episodes"] == 1
    records = read_metrics(run_dir / "metrics.jsonl", kind="collector")
    assert records and records[-1]["dropped_episodes"] == 1
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["train"]["collector"] == "ray"
    assert ray_local.is_initialized()  # the test's cluster: not the run's to shut down
    # `hanoiworld evaluate --run-dir --backend ray`: the same records as the local harness.
    common = dict(run_dir=run_dir, task="hanoiworld/bandit", episodes=3, seed=7)
    local = evaluate_run(EvalConfig(out=tmp_path / "local", **common))
    # One actor: the agent's factory travels whole (config, bundle files, parameters).
    remote = evaluate_run(EvalConfig(out=tmp_path / "ray", backend="ray", ray_workers=1, **common))
    assert (tmp_path / "local/episodes.jsonl").read_text() == (
        tmp_path / "ray/episodes.jsonl"
    ).read_text()
    assert local["reward"] == remote["reward"]


def test_evaluate__scripted_floor_on_ray_gives_the_local_records(ray_local, tmp_path):
    common = dict(task="highway-fast", policy="random", episodes=3, seed=0, render=False)
    run_evaluation(EvalConfig(out=tmp_path / "local", **common))
    run_evaluation(EvalConfig(out=tmp_path / "ray", backend="ray", ray_workers=2, **common))
    local = (tmp_path / "local/episodes.jsonl").read_text()
    assert local == (tmp_path / "ray/episodes.jsonl").read_text()
    assert len(local.splitlines()) == 3
    with pytest.raises(ValueError, match="--backend ray"):
        EvalConfig(ray_address="127.0.0.1:6379")


def test_ray_collection__survives_losing_the_node_its_collector_lives_on(tmp_path, bundle):
    """Two nodes (``ray.cluster_utils.Cluster``); the collector starts on the second, which is
    then removed: the next phase restarts it on the head, drops and counts the episode that
    was in flight (its last stored step marked truncated) and delivers all its steps."""
    from ray.cluster_utils import Cluster
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    from hanoiworld_jax.distributed.runtime import init_ray

    if ray.is_initialized():
        ray.shutdown()  # the shared local cluster; the next test that needs it restarts it
    cluster = Cluster(
        initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False}
    )
    collection = None
    try:
        node_b = cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        init_ray(cluster.address)
        cfg = TrainConfig(task="hanoiworld/bandit", preset="debug", encoder=bundle, progress=False)
        obs, agent, act_fn, params, spec = _setup(cfg)
        queue = TransitionQueue(100, 1, spec, seed=0)
        collection = RayCollection(
            cfg,
            obs,
            _env_fn(cfg),
            queue,
            seed=7,
            num_envs=1,
            address=cluster.address,
            scheduling=[NodeAffinitySchedulingStrategy(node_b.node_id, soft=True)],
        )
        assert collection.where()[0]["node_id"] == node_b.node_id
        first = collection.collect(PolicySpec("random", seed=1), None, 6)
        assert first.dropped_episodes == 0
        cluster.remove_node(node_b)
        second = collection.collect(PolicySpec("random", seed=2), None, 6)
        assert second.dropped_episodes == 1 and collection.actor_failures == 1
        assert collection.where()[0]["node_id"] != node_b.node_id
        assert len(queue) == 12
        # The step stored last before the loss ends its (lost) episode; the next one starts one.
        assert queue._data["is_last"][0, 5] and queue._data["is_first"][0, 6]
    finally:
        if collection is not None:
            collection.close()
        ray.shutdown()
        cluster.shutdown()
