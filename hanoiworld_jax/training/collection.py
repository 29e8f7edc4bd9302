"""Collection backends of ``train`` (host): what a collect phase asks for, and who steps the envs.

A collect phase asks a backend for ``num_steps`` policy calls under a :class:`PolicySpec`
(the random warm-up policy with its seed, or the agent's exploring policy with its root key)
and the current parameters. The backend builds the host policy from the spec where the envs
are, steps them, writes the steps into the run's transition queue and returns a
:class:`CollectResult`. Two backends, one interface (``collect``, ``stats``, ``close``):

- :class:`LocalCollection` (the default, ``--collector subprocess``): the envs of a
  :class:`~hanoiworld_jax.envs.collector.Collector` (subprocess workers for N > 1), the policy
  in this process;
- ``RayCollection`` (``--collector ray``, :mod:`hanoiworld_jax.distributed.collectors`): Ray
  actors that each own a few envs, the frozen encoder and the act function on a copy of the
  parameters.

Both build the policy with :class:`PolicyHost`, so the same spec gives the same actions: the
warm-up draws its actions for all N envs from one generator (an actor keeps its own rows), and
the agent's policy is one :class:`~hanoiworld_jax.training.policies.AgentPolicy` per set of
envs, kept across phases (its RSSM carry follows the episodes).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import numpy as np

from hanoiworld_jax.training.curves import ActionCounter
from hanoiworld_jax.training.policies import AgentPolicy, RandomPolicy


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """The collection policy of one collect phase, as data (it travels to collector actors).

    Attributes:
        kind: "random" (the warm-up) or "agent" (the agent's act function).
        seed: the random policy's generator seed (one generator for all N envs).
        key: the agent policy's root key (``jax.random.key_data``, uint32 [2]) as a tuple; the
            policy is rebuilt (carry reset) only when it changes.
        explore: sample actions (training) or take the mode.
    """

    kind: Literal["random", "agent"]
    seed: int = 0
    key: tuple[int, ...] | None = None
    explore: bool = True

    def __post_init__(self) -> None:
        if self.kind not in ("random", "agent"):
            raise ValueError(f"PolicySpec.kind must be 'random' or 'agent', got {self.kind!r}")
        if self.kind == "agent" and self.key is None:
            raise ValueError("PolicySpec(kind='agent') needs the policy's root key")


@dataclasses.dataclass
class CollectResult:
    """What a collect phase returns.

    Attributes:
        episodes: the episodes that finished, in the order one collector stepping all N envs
            would report them (by step, then env index).
        action_counts: [A] the discrete actions the policy took (None for continuous actions).
        dropped_episodes: episodes cut short because their env, worker or collector actor
            was lost (their last stored step is marked truncated).
    """

    episodes: list[Any]
    action_counts: np.ndarray | None
    dropped_episodes: int = 0


class _Rows:
    """A policy over all N envs whose actions for ``rows`` only are kept."""

    def __init__(self, policy: Any, rows: slice) -> None:
        self.policy, self.rows = policy, rows

    def __call__(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        return np.asarray(self.policy(obs, is_first))[self.rows]


class PolicyHost:
    """Builds the host policy of a :class:`PolicySpec` for a set of envs, and keeps it.

    Args:
        agent: the run's agent (its ``action_spec``).
        act_fn: the agent's jitted act function.
        num_envs: envs this host's policy acts for.
        convert: the collector's policy input -> the act function's (``Observation.policy_obs``).
        rows: which of the run's ``total_envs`` envs these are (default: all of them).
        total_envs: the run's number of envs (default ``num_envs``).
        key_fold: fold this into the agent policy's key (collector actors pass their index
            when there are several, so that their samples are independent; None: the key as
            given, as one collector stepping every env uses it).
        encoder: HanoiWorld's encoder bundle (``Observation.bundle``): the agent policy then
            runs it inside its act call, one jitted call per step
            (:func:`~hanoiworld_jax.training.policies.policy_step`); None: the collector
            encodes, then calls the policy.
    """

    def __init__(
        self,
        agent: Any,
        act_fn: Any,
        num_envs: int,
        *,
        convert: Any = None,
        rows: slice | None = None,
        total_envs: int | None = None,
        key_fold: int | None = None,
        encoder: Any = None,
    ) -> None:
        self.agent, self.act_fn, self.num_envs, self.convert = agent, act_fn, num_envs, convert
        self.encoder = encoder
        self.total_envs = num_envs if total_envs is None else int(total_envs)
        self.rows = slice(0, num_envs) if rows is None else rows
        self.key_fold = key_fold
        self._agent_policy: AgentPolicy | None = None
        self._agent_key: tuple[int, ...] | None = None

    def policy(self, spec: PolicySpec, params: Any) -> Any:
        """The host policy ``(obs [n, ...], is_first [n]) -> actions [n]`` for ``spec``."""
        if spec.kind == "random":
            random = RandomPolicy(self.agent.action_spec, self.total_envs, spec.seed)
            return random if self.total_envs == self.num_envs else _Rows(random, self.rows)
        if self._agent_policy is None or self._agent_key != spec.key:
            import jax

            key = jax.numpy.asarray(spec.key, jax.numpy.uint32)
            if self.key_fold is not None:
                key = jax.random.fold_in(key, self.key_fold)
            self._agent_policy = AgentPolicy(
                self.agent,
                self.act_fn,
                params,
                self.num_envs,
                key,
                explore=spec.explore,
                convert=self.convert,
                encoder=self.encoder,
            )
            self._agent_key = spec.key
        # The train step donates its state: act with the parameters of this phase.
        self._agent_policy.params = params
        return self._agent_policy


def make_collector(
    obs: Any, env_fn: Any, num_envs: int, queue: Any, *, seed: int, **kwargs: Any
) -> Any:
    """The :class:`~hanoiworld_jax.envs.collector.Collector` of a run's observation: the frozen
    encoder once per step (HanoiWorld, the policy acting on its output), frames stored for the
    pixel agents; ``kwargs`` pass through (an actor's ``seed_index``, ``subprocess=False``...)."""
    from hanoiworld_jax.envs.collector import Collector

    return Collector(
        env_fn,
        num_envs,
        queue,
        seed=seed,
        encode=obs.encode,
        store_frames=obs.key == "frame",
        policy_on_embed=obs.encode is not None,
        clip_frames=obs.clip_frames,
        **kwargs,
    )


def counting(policy: Any, agent: Any) -> ActionCounter:
    """``policy`` wrapped to count its discrete actions."""
    return ActionCounter(policy, agent.action_spec.size)


class LocalCollection:
    """The default backend: a :class:`~hanoiworld_jax.envs.collector.Collector` in this
    process (its envs in subprocess workers when N > 1) and the policy here.

    Args:
        collector: writes into the run's transition queue.
        policies: the :class:`PolicyHost` of its N envs.
    """

    name = "subprocess"

    def __init__(self, collector: Any, policies: PolicyHost) -> None:
        self.collector, self.policies = collector, policies

    @property
    def stats(self) -> Any:
        """The collector's :class:`~hanoiworld_jax.envs.collector.CollectorStats`."""
        return self.collector.stats

    def collect(
        self, spec: PolicySpec, params: Any, num_steps: int, params_version: int = 0
    ) -> CollectResult:
        """``num_steps`` policy calls of every env into the queue (``params_version`` is for
        backends that ship parameters; here the policy reads ``params`` directly)."""
        del params_version
        counter = counting(self.policies.policy(spec, params), self.policies.agent)
        restarts = self.collector.stats.worker_restarts
        episodes = self.collector.collect(counter, num_steps)
        counts = counter.counts if self.policies.agent.action_spec.discrete else None
        # Each worker restart cut the episode in flight (marked truncated in the queue).
        dropped = self.collector.stats.worker_restarts - restarts
        return CollectResult(episodes, counts, dropped)

    def close(self) -> None:
        self.collector.close()
