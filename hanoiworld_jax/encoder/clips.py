"""Encoder input clips ``(o_{t-1}, o_t)`` from frames (host world: NumPy only).

V-JEPA 2 embeds video in tubelets of two frames. Fed one image, it repeats the image to fill the
tubelet, and motion is invisible: from a single ego-centred bird's-eye frame nothing tells a car
at 20 m/s from one at 30 m/s (the camera moves with the ego). With ``clip_frames = 2`` every
observation o_t is encoded together with the frame before it, ``(o_{t-1}, o_t)``, as one real
tubelet; at an episode's first frame there is no previous one and ``o_t`` is repeated (the
still-image case). The embedding stays one vector per environment step.

Two builders with the same rule:

- :func:`clip_batch` for stored datasets (frames with episode ids, consecutive in time);
- :class:`FrameHistory` for streams (collectors, evaluation), which remembers each row's
  previous frame and is told where episodes start.
"""

from __future__ import annotations

import numpy as np

CLIP_FRAMES = (1, 2)
"""Supported frames per encoder input: 1 (a still image, repeated to fill a tubelet) or 2
(the previous and the current frame as one tubelet)."""


def check_clip_frames(clip_frames: int, tubelet_size: int | None = None) -> int:
    """Validates a clip length; with ``tubelet_size``, 2 must equal the backbone's tubelet.

    Raises:
        ValueError: naming the allowed values.
    """
    if isinstance(clip_frames, bool) or clip_frames not in CLIP_FRAMES:
        raise ValueError(
            f"clip_frames must be 1 (still frame) or 2 (previous + current frame), "
            f"got {clip_frames!r}"
        )
    if clip_frames == 2 and tubelet_size is not None and tubelet_size != 2:
        raise ValueError(
            f"clip_frames=2 needs a backbone with tubelet_size 2 (one tubelet per clip); this "
            f"backbone has tubelet_size {tubelet_size}: use clip_frames=1"
        )
    return int(clip_frames)


def previous_index(episode: np.ndarray) -> np.ndarray:
    """Index of each frame's predecessor in its episode (itself at an episode's first frame).

    Args:
        episode: ``[N]`` episode id per frame; frames of an episode are consecutive in time.

    Returns:
        ``[N]`` int64.
    """
    episode = np.asarray(episode)
    index = np.arange(len(episode))
    prev = index - 1
    starts = np.ones(len(episode), bool)
    starts[1:] = episode[1:] != episode[:-1]
    prev[starts] = index[starts]
    return prev


def next_pair_index(episode: np.ndarray) -> np.ndarray:
    """Frames ``t`` whose next frame ``t + 1`` belongs to the same episode.

    The pairs ``(t, t + 1)`` of the head stage's "next" objective: an episode's last frame has
    no successor (the frame after it starts another episode), so it is never a ``t``.

    Args:
        episode: ``[N]`` episode id per frame; frames of an episode are consecutive in time.

    Returns:
        ``[M]`` int64, ascending; ``M = N - (number of episode runs)``.
    """
    episode = np.asarray(episode)
    return np.flatnonzero(episode[1:] == episode[:-1]).astype(np.int64)


def clip_batch(
    frames: np.ndarray,
    episode: np.ndarray,
    clip_frames: int,
    index: np.ndarray | None = None,
) -> np.ndarray:
    """Encoder inputs for stored frames: each frame with the ``clip_frames - 1`` before it.

    Args:
        frames: ``[N, H, W, 3]`` uint8, consecutive in time within an episode.
        episode: ``[N]`` episode ids.
        clip_frames: C >= 1 (1 or 2 for an encoder bundle; backbone pretraining may use
            longer clips, e.g. 4 = two tubelets). Frames before an episode's start are its
            first frame, repeated.
        index: ``[M]`` which frames to return clips of (all when None).

    Returns:
        ``[M, H, W, 3]`` (C = 1) or ``[M, C, H, W, 3]`` oldest first, ``(..., o_{t-1}, o_t)``.
    """
    if isinstance(clip_frames, bool) or not isinstance(clip_frames, int) or clip_frames < 1:
        raise ValueError(f"clip_frames must be an int >= 1, got {clip_frames!r}")
    index = np.arange(len(frames)) if index is None else np.asarray(index)
    if clip_frames == 1:
        return frames[index]
    prev = previous_index(episode)
    steps = [index]
    for _ in range(clip_frames - 1):
        steps.append(prev[steps[-1]])
    return np.stack([frames[i] for i in reversed(steps)], axis=1)


class FrameHistory:
    """Builds clips for N streams of frames, one step at a time.

    ``clips(frames, is_first)`` returns ``(o_{t-1}, o_t)`` per row and remembers ``o_t``;
    rows with ``is_first`` (or the first call) use ``o_t`` twice.
    """

    def __init__(self, clip_frames: int) -> None:
        self.clip_frames = check_clip_frames(clip_frames)
        self._prev: np.ndarray | None = None

    def reset(self) -> None:
        """Forgets every row's previous frame (the next call starts every row afresh)."""
        self._prev = None

    def clips(self, frames: np.ndarray, is_first: np.ndarray | None = None) -> np.ndarray:
        """Args:
            frames: ``[N, H, W, 3]`` uint8, the current frame of each stream.
            is_first: ``[N]`` bool, rows whose episode starts at this frame.

        Returns:
            ``frames`` itself (clip_frames 1) or ``[N, 2, H, W, 3]``.
        """
        frames = np.asarray(frames)
        if self.clip_frames == 1:
            return frames
        if self._prev is None or self._prev.shape != frames.shape:
            prev = frames.copy()
        else:
            prev = self._prev.copy()
            if is_first is not None:
                first = np.asarray(is_first, bool)
                prev[first] = frames[first]
        self._prev = frames.copy()
        return np.stack([prev, frames], axis=1)
