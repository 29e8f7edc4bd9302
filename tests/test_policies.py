"""The collector's act path (training.policies.policy_step): one jitted call per step of N envs,
the frozen encoder fused in, giving the steps the separate calls gave."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from hanoiworld_jax.agents.registry import agent_module
from hanoiworld_jax.encoder import bundle as bundle_lib
from hanoiworld_jax.encoder.config import DEBUG_BACKBONE, HeadConfig, HeadTrainConfig
from hanoiworld_jax.encoder.steps import make_head_step
from hanoiworld_jax.envs import make_task_env
from hanoiworld_jax.envs.collector import Collector
from hanoiworld_jax.replay import TransitionQueue
from hanoiworld_jax.training import TrainConfig
from hanoiworld_jax.training.agent import build_agent
from hanoiworld_jax.training.curves import ActionCounter
from hanoiworld_jax.training.observation import Observation
from hanoiworld_jax.training.policies import AgentPolicy
from hanoiworld_jax.vjepa2.model import VisionTransformer

HEAD = HeadConfig(features=8, hidden=8, pool_grid=(2, 2))


def random_bundle() -> bundle_lib.EncoderBundle:
    """A debug-size encoder with random weights and a non-trivial standardisation."""
    key_backbone, key_head = jax.random.split(jax.random.key(0))
    video = jnp.zeros((1, 1, 64, 64, 3))
    backbone = jax.jit(VisionTransformer(DEBUG_BACKBONE).init)(key_backbone, video)["params"]
    head = make_head_step(DEBUG_BACKBONE, HEAD, HeadTrainConfig(steps=2), 64)[0](key_head).params
    dim = HEAD.embed_dim()
    norm = {
        "mean": np.linspace(-0.5, 0.5, dim).astype(np.float32),
        "std": np.linspace(0.5, 2.0, dim).astype(np.float32),
    }
    return bundle_lib.EncoderBundle(DEBUG_BACKBONE, backbone, HEAD, head, 64, embed_norm=norm)


def collect(obs, agent, act_fn, params, fused: bool) -> tuple[TransitionQueue, dict, Any]:
    """12 steps of 2 envs under the agent's policy: (the queue, the collector's encode calls
    and the fused act calls, the policy's RSSM carry after them)."""
    queue = TransitionQueue(100, 2, {"embed": obs.spec, "action": ((), np.int32)}, seed=0)
    calls = {"encode": 0, "act": 0}

    def encode(clips):
        calls["encode"] += 1
        return obs.encode(clips)

    collector = Collector(
        lambda: make_task_env("highway-fast"), 2, queue, seed=7, encode=encode,
        store_frames=False, policy_on_embed=True, subprocess=False,
    )  # fmt: skip
    policy = AgentPolicy(
        agent, act_fn, params, 2, jax.random.PRNGKey(3), explore=True,
        convert=obs.policy_obs, encoder=obs.bundle if fused else None,
    )  # fmt: skip
    if fused:
        step = policy._fused

        def counted(*args, **kwargs):
            calls["act"] += 1
            return step(*args, **kwargs)

        policy._fused = counted
    collector.collect(ActionCounter(policy, 5), 12)
    collector.close()
    return queue, calls, policy.carry


def test_agent_policy__fused_act_path_is_one_call_with_the_separate_calls_steps():
    bundle = random_bundle()
    obs = Observation("embed", ((HEAD.embed_dim(),), np.float16), bundle.embed, None, bundle=bundle)
    agent = build_agent(TrainConfig(preset="debug", task="highway-fast", progress=False), obs)
    api = agent_module(agent)
    act_fn = api.make_act_fn(agent)
    params = api.init_state(agent, jax.random.PRNGKey(1)).params
    plain, calls, plain_carry = collect(obs, agent, act_fn, params, fused=False)
    assert calls["encode"] == 12
    fused, calls, fused_carry = collect(obs, agent, act_fn, params, fused=True)
    # One jitted call per step (encoder + RSSM step + actor): the collector's encode unused.
    assert calls == {"encode": 0, "act": 12}
    for stream in (0, 1):
        want, got = plain.read_stream(stream), fused.read_stream(stream)
        for name in want:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    assert len(np.unique(want["action"])) > 1  # the policy acted, not a constant
    # The RSSM read the same (float16-rounded) embeddings: bit for bit the same state.
    for a, b in zip(jax.tree.leaves(plain_carry), jax.tree.leaves(fused_carry), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
