"""Frame datasets for the encoder stage (host world: environments, files, NumPy).

A :class:`FrameSet` holds uint8 frames ``[N, 64, 64, 3]``, the episode each frame came from
(for episode-wise held-out splits) and optional probe labels read from the simulator while
collecting:

- ``speed``            ``[N]`` float32, the ego vehicle's speed (m/s);
- ``lane``             ``[N]`` int32, the ego's lane index on its road segment;
- ``leader_distance``  ``[N]`` float32, distance along the lane to the vehicle ahead in the
  ego's lane, clipped to :data:`LEADER_RANGE` (also the value when there is none).

Sources: :func:`collect_frames` (scripted policies, one seed per episode) or
:func:`load_frame_dir` (PNG files and/or ``.npz`` files).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hanoiworld_jax.encoder.clips import clip_batch, next_pair_index

LEADER_RANGE = 40.0
"""Metres; leader distances are clipped here. At highway scaling (1.25 px/m, ego at a quarter
of the 64 px frame) about 38 m ahead of the ego is in view, so farther leaders are invisible."""

LABEL_KEYS = ("speed", "lane", "leader_distance")
"""Probe label names, in the order probe.json reports them."""


@dataclasses.dataclass
class FrameSet:
    """Frames plus per-frame metadata (host arrays)."""

    frames: np.ndarray
    """``[N, H, W, 3]`` uint8 RGB."""
    episode: np.ndarray
    """``[N]`` int32 episode id of each frame (consecutive frames share it)."""
    labels: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    """Probe labels keyed by :data:`LABEL_KEYS` (empty when unknown)."""

    def __post_init__(self) -> None:
        frames = np.asarray(self.frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(
                f"frames must be uint8 [N, H, W, 3], got {frames.dtype} {frames.shape}"
            )
        self.frames = frames
        self.episode = np.asarray(self.episode, np.int32)
        if self.episode.shape != (len(frames),):
            raise ValueError(f"episode must be [N={len(frames)}], got {self.episode.shape}")
        for key, value in self.labels.items():
            if key not in LABEL_KEYS:
                raise ValueError(f"unknown label {key!r}; known labels: {LABEL_KEYS}")
            if np.shape(value) != (len(frames),):
                raise ValueError(f"label {key!r} must be [N={len(frames)}], got {np.shape(value)}")

    def __len__(self) -> int:
        return len(self.frames)

    def subset(self, index: np.ndarray) -> FrameSet:
        """Frames at ``index`` (int or bool array)."""
        return FrameSet(
            frames=self.frames[index],
            episode=self.episode[index],
            labels={k: v[index] for k, v in self.labels.items()},
        )

    def clips(self, clip_frames: int, index: np.ndarray | None = None) -> np.ndarray:
        """Encoder inputs of the frames at ``index`` (all when None): ``[M, H, W, 3]`` for
        ``clip_frames`` 1, ``[M, 2, H, W, 3]`` ``(o_{t-1}, o_t)`` for 2 (the frame itself at an
        episode's first frame); see :func:`hanoiworld_jax.encoder.clips.clip_batch`."""
        return clip_batch(self.frames, self.episode, clip_frames, index)

    def next_pair_index(self) -> np.ndarray:
        """``[M]`` frames t whose next frame t + 1 is in the same episode (see
        :func:`hanoiworld_jax.encoder.clips.next_pair_index`)."""
        return next_pair_index(self.episode)

    def next_clips(self, clip_frames: int, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Encoder inputs of the frames at ``index`` and of their next frames: ``(x_t,
        x_{t+1})``, each as :meth:`clips` gives them.

        Raises:
            ValueError: if a frame at ``index`` is its episode's last (no next frame in it).
        """
        index = np.asarray(index)
        bad = ~np.isin(index, self.next_pair_index())
        if bad.any():
            raise ValueError(
                f"frames {index[bad].tolist()} are the last of their episodes: they have no "
                "next frame in the same episode"
            )
        return self.clips(clip_frames, index), self.clips(clip_frames, index + 1)

    def sample(
        self, rng: np.random.Generator, batch_size: int, clip_frames: int, next_frame: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """A training batch: clips of ``batch_size`` frames drawn uniformly with replacement,
        or with ``next_frame`` the pairs ``(clips at t, clips at t + 1)`` of frames t drawn
        uniformly from :meth:`next_pair_index` (a pair never spans two episodes).

        Raises:
            ValueError: with ``next_frame``, if no episode has two frames.
        """
        if not next_frame:
            return self.clips(clip_frames, rng.integers(0, len(self), size=batch_size))
        pool = self.next_pair_index()
        if not len(pool):
            raise ValueError(
                f"none of the {len(self)} frames has a next frame in its episode (every episode "
                "is one frame long, e.g. a folder of PNG files): head_objective 'next' needs "
                "episodes of consecutive frames (.npz files with an `episode` array)"
            )
        return self.next_clips(clip_frames, pool[rng.integers(0, len(pool), size=batch_size)])

    def split_episodes(self, holdout_fraction: float, seed: int) -> tuple[FrameSet, FrameSet]:
        """Splits by whole episodes (no temporal leakage): ``(train, held_out)``.

        At least one episode goes to each side when there are two or more; with a single
        episode the frames are split in time instead (first part train).
        """
        episodes = np.unique(self.episode)
        if len(episodes) >= 2:
            rng = np.random.default_rng(seed)
            count = min(max(int(round(holdout_fraction * len(episodes))), 1), len(episodes) - 1)
            held = rng.choice(episodes, size=count, replace=False)
            is_held = np.isin(self.episode, held)
        else:
            cut = int(round((1.0 - holdout_fraction) * len(self)))
            is_held = np.arange(len(self)) >= cut
        return self.subset(~is_held), self.subset(is_held)

    def save(self, path: Path) -> None:
        """Writes an ``.npz`` readable by :meth:`load` and :func:`load_frame_dir`."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, frames=self.frames, episode=self.episode, **self.labels)
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> FrameSet:
        """Reads an ``.npz`` with a ``frames`` array and optional ``episode``/label arrays."""
        path = Path(path)
        try:
            data = np.load(path)
        except (OSError, ValueError) as err:
            raise ValueError(f"cannot read frames from {path}: {err}") from None
        with data:
            if "frames" not in data:
                raise ValueError(
                    f"{path} has no 'frames' array (keys: {sorted(data.keys())}); save frames "
                    "as np.savez(path, frames=uint8 [N, 64, 64, 3])"
                )
            frames = data["frames"]
            episode = data["episode"] if "episode" in data else np.zeros(len(frames), np.int32)
            labels = {k: data[k] for k in LABEL_KEYS if k in data}
        return cls(frames=frames, episode=episode, labels=labels)


def concatenate(sets: Sequence[FrameSet]) -> FrameSet:
    """Joins frame sets; episode ids are offset so they stay distinct; labels kept only if
    every set has them."""
    if not sets:
        raise ValueError("concatenate needs at least one FrameSet")
    keys = [k for k in LABEL_KEYS if all(k in s.labels for s in sets)]
    episodes, offset = [], 0
    for s in sets:
        episodes.append(s.episode + offset)
        offset = int(episodes[-1].max()) + 1 if len(s) else offset
    return FrameSet(
        frames=np.concatenate([s.frames for s in sets]),
        episode=np.concatenate(episodes),
        labels={k: np.concatenate([s.labels[k] for s in sets]) for k in keys},
    )


def simulator_labels(env: object) -> dict[str, float]:
    """Reads the probe labels of the current state from a highway-env environment.

    Args:
        env: a gymnasium env whose ``unwrapped`` is a highway-env ``AbstractEnv``.

    Returns:
        ``{"speed", "lane", "leader_distance"}`` for the ego vehicle.
    """
    base = env.unwrapped  # type: ignore[attr-defined]
    ego = base.vehicle
    lane_index = ego.lane_index
    front, _ = base.road.neighbour_vehicles(ego, lane_index)
    distance = LEADER_RANGE
    if front is not None:
        gap = float(ego.lane_distance_to(front))
        if not math.isnan(gap):
            distance = min(max(gap, 0.0), LEADER_RANGE)
    return {"speed": float(ego.speed), "lane": int(lane_index[2]), "leader_distance": distance}


def collect_frames(
    task: str,
    num_frames: int,
    policies: Sequence[str] = ("random", "idle", "slower", "safe"),
    seed: int = 0,
    max_episode_frames: int = 80,
    progress: bool = False,
) -> FrameSet:
    """Drives scripted policies in ``task`` and records every observed frame with labels.

    Policies are cycled per episode; episode ``e`` is reset with seed ``seed * 100_003 + e``
    (so different root seeds give different traffic) and is cut after
    ``max_episode_frames`` frames, which keeps the set diverse (many short drives rather than
    a few long ones).

    A task without scripted policies (any gymnasium task that is not a driving task, see
    :func:`hanoiworld_jax.envs.resolve_task`) is driven by a uniformly random policy over its
    own action space instead (``policies`` is ignored) and its frames carry no probe labels
    (there is no simulator to read them from; the probe is then skipped).

    Args:
        task: a key of ``hanoiworld_jax.envs.TASKS``, or another ``--task``.
        num_frames: N, frames to record (including each episode's reset frame).
        policies: scripted policy names (``hanoiworld_jax.envs.scripted``).
        seed: root seed.
        max_episode_frames: frames per episode at most.
        progress: show a tqdm bar.

    Returns:
        A :class:`FrameSet` of exactly ``num_frames`` frames, with labels on driving tasks.
    """
    # Host-only imports: gymnasium/highway-env must not load with the device modules.
    from tqdm.auto import tqdm

    from hanoiworld_jax.envs import make_scripted_policy, resolve_task
    from hanoiworld_jax.envs.external import SpaceRandomPolicy

    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if max_episode_frames < 1:
        raise ValueError(f"max_episode_frames must be >= 1, got {max_episode_frames}")
    if not policies:
        raise ValueError("policies must name at least one scripted policy")
    ref = resolve_task(task)
    if ref.scripted:
        built = {name: make_scripted_policy(name, seed=seed) for name in policies}
    else:
        policies = ("random",)
        built = {"random": SpaceRandomPolicy(seed)}
    env = ref.make(action="discrete" if ref.discrete else "continuous", render=True)
    frames = np.zeros((num_frames, 64, 64, 3), np.uint8)
    episode = np.zeros(num_frames, np.int32)
    labels = {k: np.zeros(num_frames, np.int32 if k == "lane" else np.float32) for k in LABEL_KEYS}
    if not ref.scripted:
        labels = {}
    bar = tqdm(total=num_frames, desc=f"frames ({task})", disable=not progress, unit="frame")
    count, episode_id = 0, 0
    try:
        while count < num_frames:
            policy = built[policies[episode_id % len(policies)]]
            episode_seed = seed * 100_003 + episode_id
            obs, _ = env.reset(seed=episode_seed)
            policy.reset(episode_seed)

            def record(obs: np.ndarray, episode_id: int = episode_id) -> None:
                nonlocal count
                if obs.shape != frames.shape[1:]:
                    raise ValueError(f"{task} gives frames {obs.shape}, expected (64, 64, 3)")
                frames[count] = obs
                episode[count] = episode_id
                if labels:
                    for key, value in simulator_labels(env).items():
                        labels[key][count] = value
                count += 1
                bar.update(1)

            for t in range(max_episode_frames):
                record(obs)
                if count == num_frames or t == max_episode_frames - 1:
                    break
                obs, _, terminated, truncated, _ = env.step(policy.act(obs, env))
                if terminated or truncated:
                    # Record the last frame too: crashes are informative scenes.
                    if count < num_frames:
                        record(obs)
                    break
            episode_id += 1
    finally:
        bar.close()
        env.close()
    return FrameSet(frames=frames, episode=episode, labels=labels)


def load_frame_dir(path: Path) -> FrameSet:
    """Reads every ``*.npz`` and ``*.png`` in a folder (sorted by name) into one FrameSet.

    ``.npz`` files need a uint8 ``frames`` array ``[N, H, W, 3]`` and may carry ``episode``
    and label arrays; each PNG is one frame and its own episode. Labels are kept only when
    every file has them (PNG files never do).

    Raises:
        ValueError: missing folder, no frame files, an unreadable file, or frames of
            different sizes; the message names the file.
    """
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"frame folder {path} does not exist or is not a directory")
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in (".npz", ".png"))
    if not files:
        raise ValueError(f"no .npz or .png frame files in {path}")
    sets = []
    for file in files:
        if file.suffix.lower() == ".npz":
            sets.append(FrameSet.load(file))
            continue
        import imageio.v3 as iio  # host-only dependency, loaded when PNGs are present

        try:
            image = np.asarray(iio.imread(file))
        except Exception as err:  # imageio raises many types for a bad file
            raise ValueError(f"cannot read PNG {file}: {err}") from None
        if image.ndim == 3 and image.shape[-1] == 4:
            image = image[..., :3]  # drop alpha
        if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
            raise ValueError(f"{file} is not an 8-bit RGB image ({image.dtype} {image.shape})")
        sets.append(FrameSet(frames=image[None], episode=np.zeros(1, np.int32)))
    shapes = {s.frames.shape[1:] for s in sets}
    if len(shapes) > 1:
        raise ValueError(f"frames in {path} have different sizes {sorted(shapes)}; resize them")
    return concatenate(sets)
