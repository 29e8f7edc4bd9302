"""Ray collector actors behind ``train``'s collection interface (host; ``--collector ray``).

Each :class:`CollectorActor` owns a few envs (in its own process, one after the other), the
frozen encoder (HanoiWorld) and the agent's act function on a copy of the parameters: the policy
runs where the envs are. :class:`RayCollection` is the learner's side, with the interface of
:class:`~hanoiworld_jax.training.collection.LocalCollection`:

- once per collect phase the learner puts the parameters into the object store (``ray.put``,
  tagged with a version, the number of updates) and asks every actor for ``num_steps`` policy
  calls; an actor fetches the parameters only when their version changed. One request per actor
  is in flight at a time, so the object store holds at most two parameter versions and the
  learner never queues work faster than the actors step (backpressure);
- actors return numpy steps (embeddings float16 for HanoiWorld, frames uint8 for the pixel
  agents, state vectors for the kinematics control) that the learner copies into the run's
  transition queue (object-store arrays are read-only) under the envs' global stream indices;
- env ``g`` of the run's N envs resets with the seed one local collector would give it
  (``seed + g + N * k``), and the warm-up's random actions are drawn for all N envs from one
  generator of which each actor keeps its rows, so warm-up steps are identical to the local
  collector's; the agent's exploring samples are identical with one actor (the same key over
  the same N rows) and independent per actor with several (the key folded with the actor's
  index);
- an actor that dies (its process, or its node) is restarted by Ray (``max_restarts=-1``); the
  learner marks the episodes that were in flight on its envs truncated (their steps from the
  failed request never arrived), counts them in ``CollectResult.dropped_episodes`` (the run's
  ``dropped_episodes`` counter and metric), restarts the envs with the seeds that come next and
  asks again, so the phase still delivers its steps and the run goes on.

The evaluation protocol's episodes run on the same actors (:meth:`CollectorActor.evaluate`,
:meth:`RayCollection.evaluate`), records identical to the local harness's for the same seeds.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hanoiworld_jax.distributed.runtime import (
    actor_errors,
    init_ray,
    pin_current_process,
    require_ray,
    worker_env,
)
from hanoiworld_jax.training.collection import (
    CollectResult,
    PolicyHost,
    PolicySpec,
    make_collector,
)

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------- bundle shipping


def bundle_files(path: str | Path | None) -> dict[str, bytes] | None:
    """The files of an encoder bundle directory as ``{relative path: bytes}`` (small: the
    frozen encoder's parameters), so actors on other nodes need no shared filesystem."""
    if path is None:
        return None
    root = Path(path)
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@contextlib.contextmanager
def written_bundle(files: dict[str, bytes] | None) -> Iterator[str | None]:
    """Writes shipped bundle files into a temporary directory for ``load_bundle``; yields its
    path (None without files) and removes it on exit: the bundle is read whole when loaded,
    and an actor that kept it would leave one directory in /tmp per actor per run."""
    if files is None:
        yield None
        return
    with tempfile.TemporaryDirectory(prefix="hanoiworld-bundle-") as tmp:
        root = Path(tmp)
        for rel, data in files.items():
            target = root / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
        yield str(root)


# --------------------------------------------------------------------------- the actor side


class StepRecorder:
    """What a :class:`~hanoiworld_jax.envs.collector.Collector` writes to, inside an actor:
    the queue's writer interface (``spec``, ``num_streams``, ``add_batch``, ``mark_last``),
    keeping the steps of one request for the learner.

    ``mark_last`` of a stream with no step recorded in this request refers to the newest step
    already in the learner's queue: it is reported in ``mark_last_before`` for the learner to
    apply.
    """

    def __init__(self, spec: dict[str, Any], num_streams: int) -> None:
        self.spec = dict(spec)
        self.num_streams = int(num_streams)
        self.steps: list[dict[str, np.ndarray]] = []
        self.mark_last_before: list[int] = []

    def add_batch(self, steps: dict[str, Any], streams: Sequence[int] | None = None) -> None:
        order = np.arange(self.num_streams) if streams is None else np.asarray(streams)
        if not np.array_equal(order, np.arange(self.num_streams)):
            raise ValueError("a collector actor's recorder takes all its streams in order")
        self.steps.append({k: np.array(v, copy=True) for k, v in steps.items()})

    def mark_last(self, stream: int) -> bool:
        if self.steps:
            self.steps[-1]["is_last"][stream] = True
            self.steps[-1]["action"][stream] = 0
        else:
            self.mark_last_before.append(int(stream))
        return True

    def take(self) -> tuple[dict[str, np.ndarray] | None, list[int]]:
        """(``{key: [T, n, ...]}`` or None when nothing was recorded, mark_last_before); then
        starts afresh."""
        steps = None
        if self.steps:
            steps = {k: np.stack([s[k] for s in self.steps]) for k in self.steps[0]}
        before = self.mark_last_before
        self.steps, self.mark_last_before = [], []
        return steps, before


class CollectorNotStarted(RuntimeError):
    """The actor has no envs: it was restarted (its constructor reran) since its last start."""


@dataclasses.dataclass(frozen=True)
class ActorSetup:
    """What a collector actor is built from (pickled into the actor).

    Attributes:
        train_cfg: the run's ``TrainConfig`` (agent, task, sizes, overrides).
        bundle: the encoder bundle's files (HanoiWorld) as ``[ObjectRef]`` (boxed: the actor
            fetches them; the learner holds the reference, so a restarted actor finds them
            again), as the files themselves, or None.
        env_fn: picklable zero-argument env factory (the run's).
        spec: the transition queue's spec.
        slot: this actor's index among the run's actors.
        rows: ``(start, stop)``: which of the run's envs it owns.
        total_envs: the run's number of envs N.
        num_actors: how many actors the run has.
        num_cpus: cores this actor declared (and is pinned to).
    """

    train_cfg: Any
    bundle: dict[str, bytes] | None
    env_fn: Callable[[], Any]
    spec: dict[str, Any]
    slot: int
    rows: tuple[int, int]
    total_envs: int
    num_actors: int
    num_cpus: int = 1


class CollectorActor:
    """A Ray actor (see :func:`collector_actor_class`): envs + encoder + act function.

    The constructor builds the observation, agent and act function (compiled at the first
    step); :meth:`start` makes the envs; :meth:`collect` steps them; :meth:`evaluate` runs
    evaluation episodes with the greedy agent.
    """

    def __init__(self, setup: ActorSetup) -> None:
        pin_current_process(setup.num_cpus, setup.slot)
        from hanoiworld_jax.agents.registry import agent_module
        from hanoiworld_jax.training.agent import build_agent
        from hanoiworld_jax.training.observation import setup_observation

        self.setup = setup
        files = setup.bundle
        if isinstance(files, list):
            import ray

            files = ray.get(files[0])
        with written_bundle(files) as bundle_path:
            self.obs = setup_observation(setup.train_cfg, bundle_path)
        self.agent = build_agent(setup.train_cfg, self.obs)
        self.api = agent_module(self.agent)
        self.act_fn = self.api.make_act_fn(self.agent)
        start, stop = setup.rows
        self.rows = np.arange(start, stop)
        self.policies = PolicyHost(
            self.agent,
            self.act_fn,
            len(self.rows),
            convert=self.obs.policy_obs,
            rows=slice(start, stop),
            total_envs=setup.total_envs,
            # One actor uses the key as one local collector would: identical samples.
            key_fold=None if setup.num_actors == 1 else setup.slot,
            encoder=self.obs.bundle,  # the local collector's one-call act path
        )
        self.collector: Any = None
        self.recorder: StepRecorder | None = None
        self._params: Any = None
        self._version: int | None = None
        self._eval_envs: dict[tuple[Any, ...], Any] = {}

    def ping(self) -> dict[str, Any]:
        """Where this actor runs: pid, node, cores."""
        import ray

        return {
            "pid": os.getpid(),
            "node_id": ray.get_runtime_context().get_node_id(),
            "cores": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [],
            "started": self.collector is not None,
        }

    def start(self, seed: int, episode_index: Sequence[int]) -> dict[str, Any]:
        """(Re)makes the envs; env ``g`` of the run starts episode ``k = episode_index[i]``."""
        if self.collector is not None:
            self.collector.close()
        self.recorder = StepRecorder(self.setup.spec, len(self.rows))
        self.collector = make_collector(
            self.obs,
            self.setup.env_fn,
            len(self.rows),
            self.recorder,
            seed=seed,
            # The actor is the parallel unit: its envs step in its own process.
            subprocess=False,
            seed_index=self.rows,
            seed_stride=self.setup.total_envs,
            episode_index=episode_index,
        )
        return self.ping()

    def _fetch_params(self, params_box: list[Any] | None, version: int) -> Any:
        """The parameters of ``version``: fetched from the object store only when new."""
        if params_box is None:
            return None
        if self._version != version:
            import jax
            import ray

            self._params = jax.device_put(ray.get(params_box[0]))
            self._version = version
        return self._params

    def collect(
        self, spec: PolicySpec, params_box: list[Any] | None, version: int, num_steps: int
    ) -> dict[str, Any]:
        """``num_steps`` policy calls of this actor's envs.

        Args:
            spec: the phase's policy.
            params_box: ``[ObjectRef]`` of the parameters (boxed so that Ray does not fetch
                them before the call: the actor fetches a version once), or None (warm-up).
            version: the parameters' version (the learner's update count).
            num_steps: policy calls.

        Returns:
            ``steps`` ({key: [T, n, ...]}), ``mark_last_before`` (local streams), ``episodes``
            ([(step, EpisodeStats)] with global env indices), ``counts`` ([A] or None),
            ``episode_index`` (the k of each env's next episode), ``restarts`` (env restarts).

        Raises:
            CollectorNotStarted: :meth:`start` was not called since the actor (re)started.
        """
        if self.collector is None or self.recorder is None:
            raise CollectorNotStarted("collector actor has no envs: call start() first")
        from hanoiworld_jax.training.collection import counting

        params = self._fetch_params(params_box, version)
        counter = counting(self.policies.policy(spec, params), self.agent)
        restarts = self.collector.stats.worker_restarts
        episodes = []
        start_row = int(self.rows[0])
        for t in range(num_steps):
            for ep in self.collector.collect(counter, 1):
                episodes.append((t, dataclasses.replace(ep, env_index=start_row + ep.env_index)))
        steps, before = self.recorder.take()
        return {
            "steps": steps,
            "mark_last_before": before,
            "episodes": episodes,
            "counts": counter.counts if self.agent.action_spec.discrete else None,
            "episode_index": self.collector.episode_index,
            "restarts": self.collector.stats.worker_restarts - restarts,
        }

    def evaluate(
        self,
        eval_cfg: Any,
        params_box: list[Any],
        version: int,
        key: tuple[int, ...],
        items: Sequence[tuple[int, int, bool]],
        render: bool,
    ) -> list[tuple[Any, list[np.ndarray] | None]]:
        """Evaluation episodes with the greedy agent: ``items`` = (index, seed, video).

        Returns:
            [(record, frames or None)]; each record counts its episode's discrete actions.
        """
        import jax

        from hanoiworld_jax.training.policies import EvalAgentPolicy
        from hanoiworld_jax.training.run_eval import eval_env_factory

        params = self._fetch_params(params_box, version)
        policy = EvalAgentPolicy(
            self.agent,
            self.act_fn,
            params,
            self.obs,
            jax.numpy.asarray(key, jax.numpy.uint32),
        )
        factory, _ = eval_env_factory(self.obs)
        cache = (eval_cfg.task, eval_cfg.reward, eval_cfg.action, render)
        if cache not in self._eval_envs:
            self._eval_envs[cache] = make_eval_env(eval_cfg, factory, render)
        return run_items(self._eval_envs[cache], policy, eval_cfg, items)

    def close(self) -> None:
        if self.collector is not None:
            self.collector.close()
            self.collector = None
        for env in self._eval_envs.values():
            env.close()
        self._eval_envs = {}


def make_eval_env(eval_cfg: Any, factory: Callable[..., Any] | None, render: bool) -> Any:
    """The evaluation env as :func:`hanoiworld_jax.evaluation.run_evaluation` makes it."""
    if factory is None:
        from hanoiworld_jax.envs import make_task_env as factory
    return factory(eval_cfg.task, reward=eval_cfg.reward, action=eval_cfg.action, render=render)


def run_items(
    env: Any, policy: Any, eval_cfg: Any, items: Sequence[tuple[int, int, bool]]
) -> list[tuple[Any, list[np.ndarray] | None]]:
    """Runs evaluation episodes ``(index, seed, video)`` on ``env``: (record, frames or None)."""
    from hanoiworld_jax.evaluation import run_episode

    out = []
    for index, seed, video in items:
        frames: list[np.ndarray] | None = [] if video else None
        record = run_episode(
            env, policy, seed=seed, index=index, reward_mode=eval_cfg.reward, frames=frames
        )
        out.append((record, frames))
    return out


def collector_actor_options(num_cpus: int) -> dict[str, Any]:
    """Ray options of a :class:`CollectorActor`: ``num_cpus`` declared, restarted after any
    crash (``max_restarts=-1``; its constructor reruns), calls not retried (the learner
    decides what a lost request means), the project's worker environment."""
    return {
        "num_cpus": num_cpus,
        "max_restarts": -1,
        "max_task_retries": 0,
        "runtime_env": {"env_vars": worker_env(num_cpus)},
    }


# --------------------------------------------------------------------------- the learner side


def split_rows(total: int, per_actor: int) -> list[tuple[int, int]]:
    """The run's envs ``0..total-1`` in consecutive groups of at most ``per_actor``."""
    if total < 1 or per_actor < 1:
        raise ValueError(f"need total >= 1 and per_actor >= 1, got {total}, {per_actor}")
    return [(s, min(s + per_actor, total)) for s in range(0, total, per_actor)]


class RayCollection:
    """``train``'s collection backend on Ray actors (see the module docstring).

    Args:
        train_cfg: the run's config.
        obs: the run's observation (its bundle is shipped to the actors).
        env_fn: the run's env factory (picklable; must import on every node).
        queue: the run's transition queue.
        seed: the collectors' base seed (the local collector's).
        num_envs: N, the run's envs.
        envs_per_actor: envs each actor owns (the last may own fewer).
        address: cluster address, or None for a local cluster.
        num_cpus: CPUs each actor declares.
        restart_timeout_s: how long to wait for a restarted actor before giving up.
        max_failures: actor failures tolerated over the collection's life before the run stops.
        scheduling: optional per-actor Ray ``scheduling_strategy`` (tests place actors on nodes).
        shutdown: shut Ray down on :meth:`close`; default (None): iff this call started or
            joined it (``train`` starts Ray before JAX and passes what it did).
    """

    name = "ray"

    def __init__(
        self,
        train_cfg: Any,
        obs: Any,
        env_fn: Callable[[], Any],
        queue: Any,
        *,
        seed: int,
        num_envs: int,
        envs_per_actor: int = 1,
        address: str | None = None,
        num_cpus: int = 1,
        restart_timeout_s: float = 300.0,
        max_failures: int = 20,
        scheduling: Sequence[Any] | None = None,
        shutdown: bool | None = None,
    ) -> None:
        from hanoiworld_jax.envs.collector import CollectorStats

        # init_ray before the first `import ray`: Ray reads its auth mode at import.
        started = init_ray(address)
        self.owns_ray = started if shutdown is None else shutdown
        self.ray = require_ray()
        self.queue, self.seed, self.num_envs = queue, int(seed), int(num_envs)
        self.restart_timeout_s, self.max_failures = restart_timeout_s, max_failures
        self.rows = split_rows(num_envs, envs_per_actor)
        self.stats = CollectorStats()
        self.actor_failures = 0
        self.episode_index = np.zeros(num_envs, np.int64)
        self._params_ref: Any = None
        self._params_version: int | None = None
        self._dropped_pending = 0
        bundle = bundle_files(obs.bundle_path)
        cls = self.ray.remote(CollectorActor)
        self.actors = []
        # The bundle's files in the object store, referenced here for the actors' lives: a
        # restart reruns the constructor, which fetches them again. (Passed boxed, so the
        # constructor's own arguments stay small and inline.)
        self._bundle_ref = None if bundle is None else self.ray.put(bundle)
        bundle_box = None if bundle is None else [self._bundle_ref]
        self._setups: list[Any] = []
        try:
            for slot, rows in enumerate(self.rows):
                options = collector_actor_options(num_cpus)
                if scheduling is not None and scheduling[slot] is not None:
                    options["scheduling_strategy"] = scheduling[slot]
                setup = ActorSetup(
                    train_cfg=train_cfg,
                    bundle=bundle_box,
                    env_fn=env_fn,
                    spec=dict(queue.spec),
                    slot=slot,
                    rows=rows,
                    total_envs=num_envs,
                    num_actors=len(self.rows),
                    num_cpus=num_cpus,
                )
                # The constructor's argument, held here for the actor's life: a restart
                # reruns the constructor on it (Ray frees unreferenced arguments).
                self._setups.append(self.ray.put(setup))
                self.actors.append(cls.options(**options).remote(self._setups[-1]))
            self.ray.get([self._start(j) for j in range(len(self.actors))])
        except BaseException:
            self.close()
            raise

    def _start(self, j: int) -> Any:
        start, stop = self.rows[j]
        return self.actors[j].start.remote(self.seed, self.episode_index[start:stop].tolist())

    def where(self) -> list[dict[str, Any]]:
        """Each actor's pid, node and cores."""
        return self.ray.get([a.ping.remote() for a in self.actors])

    def _params_box(self, params: Any, version: int) -> list[Any]:
        """The parameters in the object store (one ``ray.put`` per new version)."""
        if self._params_version != version or self._params_ref is None:
            import jax

            self._params_ref = self.ray.put(jax.device_get(params))
            self._params_version = version
        return [self._params_ref]

    def _lost(self, j: int, error: BaseException) -> None:
        """Actor ``j`` died: truncate its envs' episodes in the queue, count, restart them."""
        self.actor_failures += 1
        start, stop = self.rows[j]
        log.warning(
            "collector actor %d (envs %d..%d) was lost (%s: %s); its %d episode(s) in flight are "
            "dropped and it is restarted (failure %d of at most %d)",
            j,
            start,
            stop - 1,
            type(error).__name__,
            str(error).splitlines()[0] if str(error) else "",
            stop - start,
            self.actor_failures,
            self.max_failures,
        )
        if self.actor_failures > self.max_failures:
            raise RuntimeError(
                f"collector actors failed {self.actor_failures} times, more than "
                f"max_failures={self.max_failures}; last failure: {error!r}"
            ) from error
        for stream in range(start, stop):
            self.queue.mark_last(stream)
        deadline = time.monotonic() + self.restart_timeout_s
        while True:
            try:
                self.ray.get(self._start(j), timeout=max(1.0, deadline - time.monotonic()))
                return
            except actor_errors() as again:
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"collector actor {j} did not come back within "
                        f"{self.restart_timeout_s:.0f} s after a failure: {again!r}"
                    ) from again
                time.sleep(0.5)

    def _is_restarted(self, error: BaseException) -> bool:
        """A task error raised because the actor restarted between two requests."""
        cause = getattr(error, "cause", None)
        return isinstance(error, CollectorNotStarted) or isinstance(cause, CollectorNotStarted)

    def collect(
        self, spec: PolicySpec, params: Any, num_steps: int, params_version: int = 0
    ) -> CollectResult:
        """``num_steps`` policy calls of every env, written into the queue (see the module
        docstring for ordering, seeds and failures)."""
        box = self._params_box(params, params_version) if spec.kind == "agent" else None
        results: dict[int, dict[str, Any]] = {}
        dropped, self._dropped_pending = self._dropped_pending, 0
        pending = {
            self.actors[j].collect.remote(spec, box, params_version, num_steps): j
            for j in range(len(self.actors))
        }
        while pending:
            ready, _ = self.ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            j = pending.pop(ref)
            try:
                results[j] = self.ray.get(ref)
                continue
            except actor_errors() as error:
                self._lost(j, error)
            except self.ray.exceptions.RayTaskError as error:
                if not self._is_restarted(error):
                    raise
                self._lost(j, error)
            dropped += self.rows[j][1] - self.rows[j][0]
            pending[self.actors[j].collect.remote(spec, box, params_version, num_steps)] = j
        episodes = []
        counts = None
        for j in range(len(self.actors)):
            start, stop = self.rows[j]
            result = results[j]
            for stream in result["mark_last_before"]:
                self.queue.mark_last(start + stream)
            steps = result["steps"]
            if steps is not None:
                streams = np.arange(start, stop)
                for t in range(next(iter(steps.values())).shape[0]):
                    # Copies: arrays from the object store are read-only views.
                    self.queue.add_batch({k: np.array(v[t]) for k, v in steps.items()}, streams)
            episodes.extend(result["episodes"])
            if result["counts"] is not None:
                counts = result["counts"] if counts is None else counts + result["counts"]
            self.episode_index[start:stop] = result["episode_index"]
            dropped += result["restarts"]
            self.stats.worker_restarts += result["restarts"]
        # The order one collector stepping every env reports them in: by step, then env.
        episodes.sort(key=lambda item: (item[0], item[1].env_index))
        self.stats.policy_steps += num_steps
        self.stats.env_steps += num_steps * self.num_envs
        self.stats.episodes += len(episodes)
        return CollectResult([ep for _, ep in episodes], counts, dropped)

    def evaluate(
        self,
        eval_cfg: Any,
        params: Any,
        params_version: int,
        key: Any,
        items: Sequence[tuple[int, int, bool]],
        render: bool,
    ) -> list[tuple[Any, list[np.ndarray] | None]]:
        """Evaluation episodes ``(index, seed, video)`` spread over the actors (round robin),
        returned in index order. An actor lost
        here is restarted and its share rerun (an evaluation episode is a pure function of its
        seed and the parameters)."""
        box = self._params_box(params, params_version)
        key = tuple(int(k) for k in np.asarray(key))
        shares = [list(items[j :: len(self.actors)]) for j in range(len(self.actors))]

        def submit(j: int) -> Any:
            return self.actors[j].evaluate.remote(
                eval_cfg, box, params_version, key, shares[j], render
            )

        pending = {submit(j): j for j, share in enumerate(shares) if share}
        out: list[tuple[Any, list[np.ndarray] | None]] = []
        while pending:
            ready, _ = self.ray.wait(list(pending), num_returns=1)
            j = pending.pop(ready[0])
            try:
                out.extend(self.ray.get(ready[0]))
            except actor_errors() as error:
                self._lost(j, error)
                # Its collection envs went with it: their episodes count as dropped at the
                # next collect phase.
                self._dropped_pending += self.rows[j][1] - self.rows[j][0]
                pending[submit(j)] = j
        return sorted(out, key=lambda item: item[0].index)

    def close(self) -> None:
        """Stops the actors (and the local cluster this collection started)."""
        for actor in getattr(self, "actors", []):
            try:
                self.ray.kill(actor)
            except Exception as err:  # noqa: BLE001 - the others still have to go
                log.debug("killing a collector actor: %s", err)
        self.actors = []
        if getattr(self, "owns_ray", False):
            self.ray.shutdown()
            self.owns_ray = False
