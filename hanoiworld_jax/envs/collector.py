"""Collectors: N environments stepped by one policy callback, writing a transition queue.

Host world. The collector knows nothing about the driving tasks: it takes an ``env_fn``, a
picklable zero-argument callable returning a gymnasium env whose observations are uint8
``[H, W, 3]`` frames (e.g. ``functools.partial(make_env, "highway-fast")``), or float ``[D]``
state vectors stored as ``vector`` (``functools.partial(make_env, "highway-fast",
obs="kinematics", render=False)``, the state-observation control).

Stepping convention (that of :mod:`hanoiworld_jax.types` and DreamerV3's driver): every
:meth:`Collector.collect` step calls the policy once on the current observation of every env
and writes one step per env into the queue: o_t with the reward that led to it and its flags,
and the action a_t chosen at o_t. On a last observation (terminated or truncated) the policy
still sees o_t, but its action is discarded, a zero action is stored, and the env is reset
instead of stepped, so the next stored step of that stream is the new episode's first
observation. Streams therefore advance in lockstep, one step per policy call.

Seeds: env i resets with ``seed + i`` for its first episode and ``seed + i + N * k`` for its
k-th later episode, so a run is reproducible and no two envs share a scenario. A collector that
steps a share of a larger set of envs (a Ray collector actor) gives each env its index in the
whole set (``seed_index``) and the set's size (``seed_stride``), so the envs meet the same
scenarios as one collector stepping them all.

With more than one env (or ``subprocess=True``) each env lives in a worker process started with
the ``spawn`` method: the parent process holds JAX, whose threads make ``fork`` unsafe. Workers
step in parallel: all actions are sent, then all results received. A worker that dies (its
process exits, or its env raises) is restarted with a fresh env; the interrupted episode is
marked truncated in the queue, and the event is counted and logged.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import pickle
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from hanoiworld_jax.replay import TransitionQueue

log = logging.getLogger(__name__)

Policy = Callable[[np.ndarray, np.ndarray], Any]
"""``policy(obs [N, H, W, 3] uint8, is_first [N] bool) -> actions [N, ...]`` (host callable);
``obs`` is ``[N, D]`` float32 for vector observations."""

SUMMED_INFO_KEYS = ("reward_env", "reward_paper")
"""Numeric info fields summed over an episode into :class:`EpisodeStats`."""


@dataclasses.dataclass
class EpisodeStats:
    """One finished episode.

    Attributes:
        env_index: index i of the env in the collector.
        seed: the seed the episode was reset with.
        episode_return: sum of the rewards of the episode's transitions.
        length: number of env steps (transitions) in the episode.
        terminated: True if the env terminated (crash or task end), False if truncated.
        crashed: ``info["crashed"]`` of the last step, or None if the env does not report it.
        reward_env: sum of ``info["reward_env"]`` over the episode, or None if absent.
        reward_paper: sum of ``info["reward_paper"]`` over the episode, or None if absent.
        info: the info dict of the last step.
    """

    env_index: int
    seed: int
    episode_return: float
    length: int
    terminated: bool
    crashed: bool | None
    reward_env: float | None
    reward_paper: float | None
    info: dict[str, Any]


@dataclasses.dataclass
class CollectorStats:
    """Counters over the collector's life.

    Attributes:
        policy_steps: policy calls (each steps every env once).
        env_steps: ``env.step`` calls over all envs (resets excluded).
        episodes: episodes finished (those cut short by a worker failure excluded).
        worker_restarts: workers restarted after dying or raising.
    """

    policy_steps: int = 0
    env_steps: int = 0
    episodes: int = 0
    worker_restarts: int = 0


class WorkerFailure(RuntimeError):
    """A worker's process died or its env raised; the collector restarts it."""


# ------------------------------------------------------------------------------- workers


def _worker_main(conn: Connection, env_fn: Callable[[], Any]) -> None:
    """Subprocess loop: owns one env and answers ("reset", seed) / ("step", action) /
    ("action_space", None)."""
    try:
        env = env_fn()
        while True:
            command, payload = conn.recv()
            if command == "step":
                obs, reward, terminated, truncated, info = env.step(payload)
                conn.send(("ok", (obs, float(reward), bool(terminated), bool(truncated), info)))
            elif command == "reset":
                obs, info = env.reset(seed=payload)
                conn.send(("ok", (obs, info)))
            elif command == "action_space":
                conn.send(("ok", getattr(env, "action_space", None)))
            elif command == "close":
                env.close()
                return
            else:
                raise ValueError(f"unknown worker command {command!r}")
    except (EOFError, KeyboardInterrupt):
        return  # the parent went away or is shutting down
    except BaseException:  # noqa: BLE001 - reported to the parent, which restarts us
        try:
            conn.send(("error", traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass
    finally:
        conn.close()


class _InProcessWorker:
    """Runs the env in this process; ``send`` records the command, ``receive`` runs it."""

    def __init__(self, env_fn: Callable[[], Any]):
        self._env_fn = env_fn
        self._env = env_fn()
        self._pending: tuple[str, Any] | None = None

    pid = None

    def send(self, command: str, payload: Any) -> None:
        self._pending = (command, payload)

    def receive(self) -> Any:
        command, payload = self._pending
        self._pending = None
        try:
            if command == "reset":
                return self._env.reset(seed=payload)
            obs, reward, terminated, truncated, info = self._env.step(payload)
            return obs, float(reward), bool(terminated), bool(truncated), info
        except Exception as error:
            raise WorkerFailure(f"env raised {error!r}") from error

    def restart(self) -> None:
        try:
            self._env.close()
        except Exception:  # noqa: BLE001 - a broken env may fail to close; we replace it
            pass
        self._env = self._env_fn()

    def close(self) -> None:
        self._env.close()


class _SubprocessWorker:
    """Runs the env in a spawned worker process, talking over a pipe."""

    def __init__(self, env_fn: Callable[[], Any], context: Any, timeout_s: float | None):
        self._env_fn = env_fn
        self._context = context
        self._timeout_s = timeout_s
        self._start()

    def _start(self) -> None:
        self._conn, child_conn = self._context.Pipe()
        self._process = self._context.Process(
            target=_worker_main, args=(child_conn, self._env_fn), daemon=True
        )
        self._process.start()
        # Close our copy of the child's end, so a dead child shows up as EOF on recv.
        child_conn.close()

    @property
    def pid(self) -> int | None:
        return self._process.pid

    def send(self, command: str, payload: Any) -> None:
        try:
            self._conn.send((command, payload))
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass  # the failure surfaces in receive(), where it is handled in one place

    def receive(self) -> Any:
        try:
            if not self._conn.poll(self._timeout_s):
                raise WorkerFailure(f"worker pid {self.pid} gave no answer in {self._timeout_s} s")
            status, payload = self._conn.recv()
        except (EOFError, ConnectionResetError, BrokenPipeError, OSError) as error:
            self._process.join(timeout=1.0)
            raise WorkerFailure(
                f"worker pid {self.pid} died (exit code {self._process.exitcode})"
            ) from error
        if status == "error":
            raise WorkerFailure(f"worker pid {self.pid} raised:\n{payload}")
        return payload

    def _stop(self, graceful: bool) -> None:
        if graceful and self._process.is_alive():
            try:
                self._conn.send(("close", None))
            except (BrokenPipeError, ConnectionResetError, OSError):
                pass
            self._process.join(timeout=2.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=2.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
        self._conn.close()

    def restart(self) -> None:
        self._stop(graceful=False)
        self._start()

    def close(self) -> None:
        self._stop(graceful=True)


# ------------------------------------------------------------------------------ collector


class Collector:
    """Steps N environments with one policy and writes their steps into a transition queue.

    Args:
        env_fn: picklable zero-argument callable returning a gymnasium env with uint8
            ``[H, W, 3]`` observations.
        num_envs: N.
        queue: where steps go (env i -> stream ``streams[i]``), or None to only run episodes
            (e.g. evaluation). Its spec must hold ``action``, ``frame`` iff ``store_frames``,
            ``embed`` iff ``encode`` is given and ``vector`` iff ``store_vector``.
        seed: base seed; env i's k-th episode resets with ``seed + i + N * k``.
        encode: optional ``frames [N, H, W, 3] uint8 -> embeddings [N, E]``, called once per
            step; its output is stored as ``embed`` float16. With ``clip_frames=2`` it gets
            clips ``[N, 2, H, W, 3]`` = (previous frame, current frame) instead, the current
            frame twice at an episode's first step.
        clip_frames: frames per encoder input, 1 or 2 (the encoder bundle's ``clip_frames``).
        store_frames: store the frames as ``frame``.
        store_vector: the env's observations are float state vectors ``[D]`` (e.g. highway-env
            Kinematics), stored as ``vector`` float32 and given to the policy as ``[N, D]``;
            ``store_frames`` then does not apply. Default (None): True iff the queue's spec
            holds ``vector``, so a caller that builds the queue from an observation's key
            needs no other switch.
        subprocess: run envs in worker processes; default (None) when N > 1.
        max_restarts: total worker restarts allowed before collection fails.
        streams: queue stream of each env; default ``range(N)``.
        policy_on_embed: call the policy with the embeddings ``[N, E]`` (encode's output)
            instead of the frames, so an agent acting on embeddings does not encode twice.
        worker_timeout_s: a subprocess worker that does not answer a step or reset in this
            time counts as dead; None waits forever.
        seed_index: env i's index in the seed formula (default ``i``).
        seed_stride: the seed formula's stride between an env's episodes (default N).
        episode_index: the k of each env's first episode (default 0): a collector that takes
            over from one that was lost continues its envs' seed sequences.
    """

    def __init__(
        self,
        env_fn: Callable[[], Any],
        num_envs: int,
        queue: TransitionQueue | None,
        *,
        seed: int,
        encode: Callable[[np.ndarray], np.ndarray] | None = None,
        store_frames: bool = True,
        subprocess: bool | None = None,
        max_restarts: int = 10,
        streams: Sequence[int] | None = None,
        policy_on_embed: bool = False,
        worker_timeout_s: float | None = 120.0,
        clip_frames: int = 1,
        store_vector: bool | None = None,
        seed_index: Sequence[int] | None = None,
        seed_stride: int | None = None,
        episode_index: Sequence[int] | None = None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
        if policy_on_embed and encode is None:
            raise ValueError("policy_on_embed=True needs an encode function.")
        if store_vector is None:
            store_vector = queue is not None and "vector" in queue.spec
        if store_vector and encode is not None:
            raise ValueError("store_vector=True takes state vectors as they are: no encode.")
        self.store_vector = bool(store_vector)
        # There are no frames to store when the observations are vectors.
        store_frames = store_frames and not self.store_vector
        self.num_envs = int(num_envs)
        self.seed = int(seed)
        self.queue = queue
        self.encode = encode
        self._history = None
        if clip_frames != 1:
            # Imported only when needed: the encoder package loads JAX, which scripted-policy
            # collection (floors, frame collection) does not need.
            from hanoiworld_jax.encoder.clips import FrameHistory

            self._history = FrameHistory(clip_frames)
        self.store_frames = store_frames
        self.policy_on_embed = policy_on_embed
        self.max_restarts = int(max_restarts)
        self.streams = np.arange(num_envs) if streams is None else np.asarray(streams, np.int64)
        if queue is not None:
            self._check_queue(queue)
        self.subprocess = num_envs > 1 if subprocess is None else bool(subprocess)
        self.stats = CollectorStats()

        self._workers: list[_InProcessWorker | _SubprocessWorker] = []
        if self.subprocess:
            try:
                pickle.dumps(env_fn)
            except Exception as error:
                raise ValueError(
                    "env_fn must be picklable to run in a worker process: use a module-level "
                    "function or functools.partial of one (not a lambda or a local function); "
                    f"pickling failed with {error!r}."
                ) from error
            context = mp.get_context("spawn")
            for _ in range(num_envs):
                self._workers.append(_SubprocessWorker(env_fn, context, worker_timeout_s))
        else:
            for _ in range(num_envs):
                self._workers.append(_InProcessWorker(env_fn))

        n = self.num_envs
        self._obs: list[np.ndarray | None] = [None] * n
        self._reward = np.zeros(n, np.float32)
        self._is_first = np.zeros(n, bool)
        self._is_last = np.zeros(n, bool)
        self._is_terminal = np.zeros(n, bool)
        # k of the next episode each env starts (its seed: seed + seed_index + seed_stride * k)
        self._episode_index = np.zeros(n, np.int64)
        self._seed_index = np.arange(n, dtype=np.int64)
        self._seed_stride = n if seed_stride is None else int(seed_stride)
        for name, given in (("seed_index", seed_index), ("episode_index", episode_index)):
            if given is not None:
                values = np.asarray(given, np.int64)
                if values.shape != (n,) or values.min() < 0:
                    raise ValueError(f"{name} must be {n} non-negative integers, got {given!r}")
                getattr(self, f"_{name}")[:] = values
        if self._seed_stride < 1:
            raise ValueError(f"seed_stride must be >= 1, got {seed_stride}")
        self._episode_seed = np.zeros(n, np.int64)
        self._return = np.zeros(n, np.float64)
        self._length = np.zeros(n, np.int64)
        self._info_sums: list[dict[str, float]] = [{} for _ in range(n)]
        self._closed = False
        try:
            self._reset_all()
        except BaseException:
            self.close()
            raise

    def _check_queue(self, queue: TransitionQueue) -> None:
        expected = {"action"} | ({"frame"} if self.store_frames else set())
        expected |= {"embed"} if self.encode is not None else set()
        expected |= {"vector"} if self.store_vector else set()
        have = set(queue.spec) - {"reward", "is_first", "is_last", "is_terminal"}
        if have != expected:
            raise ValueError(
                f"queue spec keys {sorted(have)} do not match what this collector stores "
                f"{sorted(expected)} (store_frames={self.store_frames}, store_vector="
                f"{self.store_vector}, encode given: {self.encode is not None}); build the "
                "queue with a matching spec."
            )
        if self.streams.shape != (self.num_envs,) or len(set(self.streams.tolist())) != len(
            self.streams
        ):
            raise ValueError(f"streams must be {self.num_envs} distinct indices.")
        if self.streams.min() < 0 or self.streams.max() >= queue.num_streams:
            raise ValueError(
                f"streams {self.streams.tolist()} do not fit a queue with "
                f"{queue.num_streams} streams; give the queue num_streams >= num_envs."
            )

    # ------------------------------------------------------------------------- env plumbing

    @property
    def episode_index(self) -> np.ndarray:
        """[N] the k of the next episode each env will start (a copy)."""
        return self._episode_index.copy()

    def _next_seed(self, i: int) -> int:
        k = int(self._episode_index[i])
        seed = self.seed + int(self._seed_index[i]) + self._seed_stride * k
        self._episode_index[i] += 1
        return seed

    def _check_obs(self, i: int, obs: Any) -> np.ndarray:
        obs = np.asarray(obs)
        if self.store_vector:
            if obs.ndim != 1 or not np.issubdtype(obs.dtype, np.floating):
                raise ValueError(
                    f"env {i} returned an observation of shape {obs.shape} and dtype "
                    f"{obs.dtype}; store_vector needs float [D] state vectors (make the env "
                    "with obs='kinematics')."
                )
            return obs.astype(np.float32, copy=False)
        if obs.dtype != np.uint8 or obs.ndim != 3:
            raise ValueError(
                f"env {i} returned an observation of shape {obs.shape} and dtype {obs.dtype}; "
                "the collector needs uint8 [H, W, 3] frames (make the env render RGB frames)."
            )
        return obs

    def _begin_episode(self, i: int, seed: int, obs: Any) -> None:
        self._obs[i] = self._check_obs(i, obs)
        self._reward[i] = 0.0
        self._is_first[i] = True
        self._is_last[i] = False
        self._is_terminal[i] = False
        self._episode_seed[i] = seed
        self._return[i] = 0.0
        self._length[i] = 0
        self._info_sums[i] = {}

    def _reset_all(self) -> None:
        seeds = [self._next_seed(i) for i in range(self.num_envs)]
        for i, worker in enumerate(self._workers):
            worker.send("reset", seeds[i])
        for i, worker in enumerate(self._workers):
            try:
                obs, _ = worker.receive()
            except WorkerFailure as failure:
                # A worker that never came up points at the set-up, not at bad luck: retrying
                # would fail the same way, so say what is usually wrong instead.
                raise RuntimeError(
                    f"collector env {i} failed to start: {failure}\nCheck that env_fn builds "
                    "an env in a fresh interpreter; a script that creates a Collector must do "
                    "so under `if __name__ == '__main__':` (worker processes are spawned)."
                ) from failure
            self._begin_episode(i, seeds[i], obs)

    def _recover(self, i: int, failure: WorkerFailure) -> None:
        """Restarts worker i, truncates its episode in the queue and begins a new one."""
        while True:
            self.stats.worker_restarts += 1
            log.warning(
                "collector env %d (pid %s) failed during episode seed %d after %d steps; "
                "restarting it (restart %d of at most %d): %s",
                i,
                self._workers[i].pid,
                self._episode_seed[i],
                self._length[i],
                self.stats.worker_restarts,
                self.max_restarts,
                failure,
            )
            if self.stats.worker_restarts > self.max_restarts:
                raise RuntimeError(
                    f"collector workers failed {self.stats.worker_restarts} times, more than "
                    f"max_restarts={self.max_restarts}; last failure: {failure}"
                ) from failure
            if self.queue is not None:
                # The newest stored step of this stream was o_t with the action sent to the
                # dead env; it becomes a truncated last step (not terminal: the episode did
                # not end, we lost it).
                self.queue.mark_last(int(self.streams[i]))
            self._workers[i].restart()
            seed = self._next_seed(i)
            self._workers[i].send("reset", seed)
            try:
                obs, _ = self._workers[i].receive()
            except WorkerFailure as again:
                failure = again
                continue
            self._begin_episode(i, seed, obs)
            return

    def _end_step(self, i: int, result: tuple, episodes: list[EpisodeStats]) -> None:
        obs, reward, terminated, truncated, info = result
        self._obs[i] = self._check_obs(i, obs)
        self.stats.env_steps += 1
        self._reward[i] = reward
        self._is_first[i] = False
        self._is_last[i] = terminated or truncated
        self._is_terminal[i] = terminated
        self._return[i] += reward
        self._length[i] += 1
        sums = self._info_sums[i]
        for key in SUMMED_INFO_KEYS:
            if key in info:
                sums[key] = sums.get(key, 0.0) + float(info[key])
        if self._is_last[i]:
            self.stats.episodes += 1
            episodes.append(
                EpisodeStats(
                    env_index=i,
                    seed=int(self._episode_seed[i]),
                    episode_return=float(self._return[i]),
                    length=int(self._length[i]),
                    terminated=bool(terminated),
                    crashed=bool(info["crashed"]) if "crashed" in info else None,
                    reward_env=sums.get("reward_env"),
                    reward_paper=sums.get("reward_paper"),
                    info=dict(info),
                )
            )

    # ---------------------------------------------------------------------------- stepping

    def collect(self, policy: Policy, num_steps: int) -> list[EpisodeStats]:
        """Steps every env ``num_steps`` times (``num_steps`` policy calls).

        Args:
            policy: ``(obs [N, H, W, 3] uint8, is_first [N] bool) -> actions [N, ...]``
                (with ``policy_on_embed``: ``(embed [N, E], is_first [N])``, or, when the
                policy has ``encodes`` true, its ``encode_and_act(encoder input, is_first)
                -> (actions, embed [N, E])`` instead of ``encode`` then the policy; with
                ``store_vector``: ``(vectors [N, D] float32, is_first [N])``).
            num_steps: policy calls; each writes one step per env into the queue.

        Returns:
            The episodes that finished during this call, in the order they finished.
        """
        if self._closed:
            raise RuntimeError("collect() on a closed Collector.")
        if num_steps < 0:
            raise ValueError(f"num_steps must be >= 0, got {num_steps}.")
        n = self.num_envs
        episodes: list[EpisodeStats] = []
        # A policy that runs the encoder in its own jitted call (the agent's fused act path,
        # training.policies.policy_step) gets the encoder's input and returns the embeddings.
        fused = self.policy_on_embed and bool(getattr(policy, "encodes", False))
        for _ in range(num_steps):
            obs = np.stack(self._obs)
            is_first = self._is_first.copy()
            embed = None
            actions = None
            if self.encode is not None:
                clips = obs if self._history is None else self._history.clips(obs, is_first)
                if fused:
                    actions, embed = policy.encode_and_act(clips, is_first)
                    actions, embed = np.asarray(actions), np.asarray(embed)
                else:
                    embed = np.asarray(self.encode(clips))
                if embed.ndim < 1 or embed.shape[0] != n:
                    raise ValueError(
                        f"encode returned shape {embed.shape} for {n} frames; it must return "
                        f"[{n}, E]."
                    )
            if actions is None:
                policy_input = embed if self.policy_on_embed else obs
                actions = np.asarray(policy(policy_input, is_first))
            if actions.ndim < 1 or actions.shape[0] != n:
                raise ValueError(
                    f"policy returned actions of shape {actions.shape} for {n} envs; it must "
                    f"return [{n}, ...] (one action per env)."
                )
            self.stats.policy_steps += 1
            is_last = self._is_last.copy()

            if self.queue is not None:
                stored_action = actions.copy()
                stored_action[is_last] = 0  # the action at a last observation is never taken
                step = {
                    "action": stored_action,
                    "reward": self._reward.copy(),
                    "is_first": is_first,
                    "is_last": is_last,
                    "is_terminal": self._is_terminal.copy(),
                }
                if self.store_frames:
                    step["frame"] = obs
                if embed is not None:
                    step["embed"] = embed.astype(np.float16)
                if self.store_vector:
                    step["vector"] = obs
                self.queue.add_batch(step, streams=self.streams)

            # Send everything, then receive everything, so the workers step in parallel.
            reset_seeds: dict[int, int] = {}
            for i, worker in enumerate(self._workers):
                if is_last[i]:
                    reset_seeds[i] = self._next_seed(i)
                    worker.send("reset", reset_seeds[i])
                else:
                    action = actions[i]
                    worker.send("step", action.item() if action.ndim == 0 else action)
            for i, worker in enumerate(self._workers):
                try:
                    result = worker.receive()
                except WorkerFailure as failure:
                    self._recover(i, failure)
                    continue
                if i in reset_seeds:
                    self._begin_episode(i, reset_seeds[i], result[0])
                else:
                    self._end_step(i, result, episodes)
        return episodes

    def worker_pids(self) -> list[int | None]:
        """Process ids of the workers (None for in-process envs)."""
        return [worker.pid for worker in self._workers]

    def close(self) -> None:
        """Closes the envs and stops the worker processes."""
        if self._closed:
            return
        self._closed = True
        for worker in self._workers:
            try:
                worker.close()
            except Exception as error:  # noqa: BLE001 - closing the rest matters more
                log.warning("closing a collector worker failed: %r", error)

    def __enter__(self) -> Collector:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
