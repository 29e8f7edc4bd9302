"""The encoder bundle: what the agent loads with one argument (host world: file I/O).

Layout of a bundle directory::

    bundle/
      bundle.json     {"format": "hanoiworld-encoder-bundle", "version": 1, "embed_dim": E,
                       "image_size": S, "clip_frames": 1 | 2, "token_grid": [h, w],
                       "head": {...HeadConfig...}, "metadata": {...},
                       "sha256": {"head.msgpack": hex}}
      backbone/       the frozen backbone, written by hanoiworld_jax.vjepa2.save
      head.msgpack    the student head's parameters (bottleneck, spatial predictor, mask token)
      embed_norm.msgpack  optional: per-dimension mean and std of the embedding (bundle.json
                      then has "embed_norm": "embed_norm.msgpack" and its sha256); ``embed``
                      returns the standardised embedding (x - mean) / std

It is written into a temporary sibling directory and renamed into place, so a crash never leaves
a half-written bundle; ``bundle.json`` (and the backbone's ``config.json``) hold a sha256 of each
parameter file, checked at load, so a file damaged later is an :class:`EncoderBundleError`
naming it (bundles written before the checksums load unchecked). :func:`load_bundle` gives an
:class:`EncoderBundle` whose ``embed`` is the jitted batched embedding collectors call once per
environment step. ``clip_frames`` says what one input is: a still frame (1) or the clip
``(o_{t-1}, o_t)`` (2, see :mod:`~hanoiworld_jax.encoder.clips`); bundles written before the
field existed are 1.
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from hanoiworld_jax.atomic import atomic_directory
from hanoiworld_jax.encoder.clips import check_clip_frames
from hanoiworld_jax.encoder.config import HeadConfig
from hanoiworld_jax.encoder.embed import make_embed_fn, make_token_features_fn, token_grid
from hanoiworld_jax.vjepa2 import io as vjepa2_io
from hanoiworld_jax.vjepa2.configs import VJEPA2Config

BUNDLE_FORMAT = "hanoiworld-encoder-bundle"
BUNDLE_VERSION = 1
BUNDLE_FILE = "bundle.json"
BACKBONE_DIR = "backbone"
HEAD_FILE = "head.msgpack"
NORM_FILE = "embed_norm.msgpack"
"""Optional: the per-dimension mean and std that standardise the embedding (see
:func:`embedding_statistics`); a bundle without it embeds unnormalised (bundles written before
the file existed, and runs trained on them, keep their behaviour)."""
STD_FLOOR_FRACTION = 1e-2
"""A dimension's std is floored at this fraction of the median std (a near-constant dimension
is not blown up into quantisation noise)."""


def embedding_statistics(embeddings: np.ndarray) -> dict[str, np.ndarray]:
    """The per-dimension standardisation of a set of embeddings.

    Why: the head's pooled output is mostly a constant offset (measured on the quick
    highway-fast and roundabout-fast bundles: per-dimension std 0.03 around means of
    magnitude 0.93), so the RSSM's posterior, whose first layer mixes the embedding with h
    before a layer norm, and the embedding decoder's squared error saw almost none of what
    changes between frames (on the toy bandit the reward head's correlation with the observed
    reward was 0.16 raw, 0.70 standardised; README, "Deviations from the paper").
    Standardised, every dimension varies by about 1, as DreamerV3's vector inputs do.

    Args:
        embeddings: ``[N, E]`` unnormalised embeddings (N >= 2) of representative frames.

    Returns:
        ``{"mean": [E], "std": [E]}`` float32; ``std`` floored at
        :data:`STD_FLOOR_FRACTION` x its median (and at 1e-8).
    """
    x = np.asarray(embeddings, np.float64)
    if x.ndim != 2 or len(x) < 2:
        raise ValueError(f"embedding statistics need [N >= 2, E] embeddings, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("embedding statistics: the embeddings hold NaN or inf")
    std = x.std(axis=0)
    floor = max(float(np.median(std)) * STD_FLOOR_FRACTION, 1e-8)
    return {
        "mean": x.mean(axis=0).astype(np.float32),
        "std": np.maximum(std, floor).astype(np.float32),
    }


def _check_norm(norm: Mapping[str, Any], embed_dim: int, where: str) -> dict[str, np.ndarray]:
    """``{"mean", "std"}`` as float32 [E] arrays, or EncoderBundleError naming the problem."""
    try:
        mean = np.asarray(norm["mean"], np.float32)
        std = np.asarray(norm["std"], np.float32)
    except (KeyError, TypeError, ValueError) as err:
        raise EncoderBundleError(
            f"{where}: embedding statistics need 'mean' and 'std' ({err})"
        ) from None
    if mean.shape != (embed_dim,) or std.shape != (embed_dim,):
        raise EncoderBundleError(
            f"{where}: embedding statistics have shapes {mean.shape}, {std.shape}; the "
            f"embedding has {embed_dim} dimensions"
        )
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
        raise EncoderBundleError(f"{where}: embedding statistics hold NaN, inf or a std <= 0")
    return {"mean": mean, "std": std}


class EncoderBundleError(ValueError):
    """An encoder bundle is missing, malformed, truncated or inconsistent."""


def head_param_shapes(head: HeadConfig, backbone_width: int, grid: tuple[int, int]) -> Any:
    """Shape tree of :class:`JEPAHead` params (computed with ``jax.eval_shape``)."""
    tokens = jax.ShapeDtypeStruct((1, grid[0] * grid[1], backbone_width), jnp.float32)
    mask = jax.ShapeDtypeStruct((1, grid[0] * grid[1]), jnp.bool_)
    module = head.module()
    variables = jax.eval_shape(
        lambda t, m: module.init(jax.random.key(0), t, m, grid), tokens, mask
    )
    return variables["params"]


def save_bundle(
    path: str | Path,
    backbone_config: VJEPA2Config,
    backbone_params: Mapping[str, Any],
    head: HeadConfig,
    head_params: Mapping[str, Any],
    image_size: int,
    metadata: Mapping[str, Any] | None = None,
    clip_frames: int = 1,
    embed_norm: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Writes an encoder bundle atomically (temporary directory + rename).

    Args:
        path: bundle directory to create or replace.
        backbone_config: architecture of the frozen backbone.
        backbone_params: its ``VisionTransformer`` params.
        head: head architecture and pooling.
        head_params: the student :class:`JEPAHead` params.
        image_size: backbone input side in pixels.
        metadata: JSON-serialisable extras (task, steps, probe numbers, ...).
        clip_frames: frames per encoder input (1 still frame, 2 previous + current).
        embed_norm: ``{"mean": [E], "std": [E]}`` (:func:`embedding_statistics` of the raw
            embeddings): the loaded bundle's ``embed`` then returns ``(x - mean) / std``.
            None: unnormalised.

    Returns:
        The bundle path.

    Raises:
        ValueError: params that do not match the configs.
        EncoderBundleError: ``path`` exists and is not an encoder bundle.
    """
    path = Path(path)
    check_clip_frames(clip_frames, backbone_config.tubelet_size)
    grid = token_grid(backbone_config, image_size)
    problems = vjepa2_io.check_param_tree(
        head_params, head_param_shapes(head, backbone_config.width, grid)
    )
    if problems:
        raise ValueError("head params do not match the head config: " + "; ".join(problems))
    if path.exists() and not (path / BUNDLE_FILE).is_file():
        raise EncoderBundleError(
            f"{path} exists and is not an encoder bundle; refusing to replace it. Choose a new "
            "path or remove it first."
        )
    meta = {
        "format": BUNDLE_FORMAT,
        "version": BUNDLE_VERSION,
        "embed_dim": head.embed_dim(),
        "image_size": int(image_size),
        "clip_frames": int(clip_frames),
        "token_grid": list(grid),
        "head": head.to_dict(),
        "metadata": dict(metadata or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    head_numpy = jax.tree.map(lambda x: np.asarray(x, np.float32), head_params)
    head_bytes = serialization.msgpack_serialize(head_numpy)
    meta["sha256"] = {HEAD_FILE: hashlib.sha256(head_bytes).hexdigest()}
    norm_bytes = None
    if embed_norm is not None:
        try:
            norm = _check_norm(embed_norm, head.embed_dim(), "save_bundle")
        except EncoderBundleError as err:
            raise ValueError(str(err)) from None
        norm_bytes = serialization.msgpack_serialize(norm)
        meta["embed_norm"] = NORM_FILE
        meta["sha256"][NORM_FILE] = hashlib.sha256(norm_bytes).hexdigest()
    with atomic_directory(path) as tmp:
        vjepa2_io.save(tmp / BACKBONE_DIR, backbone_config, backbone_params)
        (tmp / HEAD_FILE).write_bytes(head_bytes)
        if norm_bytes is not None:
            (tmp / NORM_FILE).write_bytes(norm_bytes)
        (tmp / BUNDLE_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return path


@functools.lru_cache(maxsize=16)
def jitted_embed_fn(
    backbone_config: VJEPA2Config, head: HeadConfig, image_size: int
) -> Callable[[Any, Any], jax.Array]:
    """One jitted embed per architecture, shared by every bundle that has it.

    Params are a jit argument, not closed-over constants (a ViT-L would otherwise be baked into
    the compiled program), so a trained encoder and a randomly initialised one of the same
    architecture share compiled code: one compile per distinct batch size.
    """
    return jax.jit(make_embed_fn(backbone_config, head, image_size))


@functools.lru_cache(maxsize=16)
def jitted_token_features_fn(
    backbone_config: VJEPA2Config, head: HeadConfig, image_size: int
) -> Callable[[Any, Any], jax.Array]:
    """One jitted pooled-backbone-token function per architecture (probe diagnostic)."""
    return jax.jit(make_token_features_fn(backbone_config, head, image_size))


def map_in_chunks(
    fn: Callable[[Any], Any], frames: np.ndarray, chunk: int, out_dim: int
) -> np.ndarray:
    """``fn`` over ``frames`` in fixed-size chunks (the last one zero-padded), so every call has
    the same shape and ``fn`` compiles once.

    Args:
        fn: ``[chunk, ...] -> [chunk, F]``.
        frames: ``[N, ...]``.
        chunk: rows per call.
        out_dim: F (the shape of an empty result).

    Returns:
        ``[N, F]`` float32 NumPy.
    """
    frames = np.asarray(frames)
    parts = [np.zeros((0, out_dim), np.float32)]
    for start in range(0, len(frames), chunk):
        part = frames[start : start + chunk]
        count = len(part)
        if count < chunk:
            pad = np.zeros((chunk - count, *part.shape[1:]), part.dtype)
            part = np.concatenate([part, pad])
        parts.append(np.asarray(fn(part), np.float32)[:count])
    return np.concatenate(parts)


class EncoderBundle:
    """A loaded encoder: frozen backbone + student head + pooling, with a jitted ``embed``.

    Attributes:
        path: where it was loaded from (None if built in memory).
        backbone_config: backbone architecture.
        head: head architecture and pooling.
        image_size: backbone input side in pixels.
        clip_frames: frames per input: 1 (``embed`` takes still frames ``[N, H, W, 3]``) or
            2 (clips ``[N, 2, H, W, 3]`` = ``(o_{t-1}, o_t)``).
        params: ``{"backbone": ..., "head": ...}`` device arrays.
        metadata: the bundle's metadata dict.
        embed_norm: ``{"mean": [E], "std": [E]}`` that ``embed`` standardises with, or None
            (``embed`` returns the head's pooled output as it is).
    """

    def __init__(
        self,
        backbone_config: VJEPA2Config,
        backbone_params: Any,
        head: HeadConfig,
        head_params: Any,
        image_size: int,
        metadata: Mapping[str, Any] | None = None,
        path: Path | None = None,
        clip_frames: int = 1,
        embed_norm: Mapping[str, Any] | None = None,
    ) -> None:
        self.path = path
        self.clip_frames = check_clip_frames(clip_frames, backbone_config.tubelet_size)
        self.backbone_config = backbone_config
        self.head = head
        self.image_size = int(image_size)
        self.metadata = dict(metadata or {})
        self.params = jax.tree.map(jnp.asarray, {"backbone": backbone_params, "head": head_params})
        self._embed = jitted_embed_fn(backbone_config, head, self.image_size)
        self.embed_norm = None
        self._norm = None
        if embed_norm is not None:
            self.embed_norm = _check_norm(embed_norm, head.embed_dim(), "EncoderBundle")
            self._norm = (jnp.asarray(self.embed_norm["mean"]), jnp.asarray(self.embed_norm["std"]))

    def with_embed_norm(self, embed_norm: Mapping[str, Any] | None) -> EncoderBundle:
        """The same encoder standardising with ``embed_norm`` (None: unnormalised)."""
        return EncoderBundle(
            self.backbone_config,
            self.params["backbone"],
            self.head,
            self.params["head"],
            self.image_size,
            metadata=self.metadata,
            path=self.path,
            clip_frames=self.clip_frames,
            embed_norm=embed_norm,
        )

    @property
    def embed_dim(self) -> int:
        """E, the length of one frame's embedding."""
        return self.head.embed_dim()

    @property
    def input_shape(self) -> str:
        """What one ``embed`` call takes, in words (for messages)."""
        if self.clip_frames == 1:
            return "[N, H, W, 3]"
        return "[N, 2, H, W, 3] clips (previous frame, current frame)"

    def embed(self, frames: Any) -> jax.Array:
        """Embeds a batch of frames (clip_frames 1) or clips (clip_frames 2).

        Args:
            frames: uint8 RGB (NumPy or JAX): ``[N, H, W, 3]`` still frames when
                ``clip_frames == 1``; ``[N, 2, H, W, 3]`` clips ``(o_{t-1}, o_t)`` when
                ``clip_frames == 2`` (build them with
                :func:`~hanoiworld_jax.encoder.clips.clip_batch` or
                :class:`~hanoiworld_jax.encoder.clips.FrameHistory`). Resized to
                ``image_size`` on device when ``H, W`` differ.

        Returns:
            ``[N, embed_dim]`` float32 (a device array; ``np.asarray`` it on the host),
            standardised with :attr:`embed_norm` when the bundle has it.

        Raises:
            ValueError: wrong dtype or shape, naming what was expected.
        """
        self._check_frames(frames)
        out = self._embed(self.params, frames)
        if self._norm is not None:
            out = (out - self._norm[0]) / self._norm[1]
        return out

    def _check_frames(self, frames: Any) -> None:
        """Raises ValueError unless ``frames`` is what :meth:`embed` takes."""
        dtype = getattr(frames, "dtype", None)
        shape = tuple(getattr(frames, "shape", ()))
        if dtype != np.uint8:
            raise ValueError(
                f"frames must be uint8 RGB {self.input_shape}, got dtype {dtype}; pass the raw "
                "environment frames (embed normalises them itself)"
            )
        expected_ndim = 4 if self.clip_frames == 1 else 5
        if (
            len(shape) != expected_ndim
            or shape[-1] != 3
            or shape[0] < 1
            or (self.clip_frames == 2 and shape[1] != 2)
        ):
            hint = (
                "add a batch axis with frames[None] for a single frame"
                if self.clip_frames == 1
                else "this bundle encodes two-frame clips: build them with "
                "hanoiworld_jax.encoder.clips.FrameHistory (streams) or clip_batch (datasets)"
            )
            raise ValueError(
                f"frames must be {self.input_shape} with N >= 1, got shape {shape}; {hint}"
            )

    def embed_many(self, frames: np.ndarray, chunk: int = 64) -> np.ndarray:
        """Embeds any number of frames in fixed-size chunks (the last one zero-padded), so
        every call has the same shape and the embed compiles once.

        Args:
            frames: ``[N, ...]`` uint8, what :meth:`embed` takes.
            chunk: frames per call.

        Returns:
            ``[N, embed_dim]`` float32 NumPy.
        """
        return map_in_chunks(self.embed, frames, chunk, self.embed_dim)

    def backbone_features_many(self, frames: np.ndarray, chunk: int = 64) -> np.ndarray:
        """The frozen backbone's tokens pooled like the embedding, without the head (what the
        probe compares to tell backbone pretraining from the head stage).

        Args:
            frames: ``[N, ...]`` uint8, what :meth:`embed` takes.
            chunk: frames per call.

        Returns:
            ``[N, cells * width]`` float32 NumPy (``[N, width]`` for "mean" pooling).
        """
        frames = np.asarray(frames)
        if len(frames):
            self._check_frames(frames)
        features = jitted_token_features_fn(self.backbone_config, self.head, self.image_size)
        cells = self.head.embed_dim() // self.head.features  # pooled cells (1 for "mean")
        return map_in_chunks(
            lambda part: features(self.params["backbone"], part),
            frames,
            chunk,
            cells * self.backbone_config.width,
        )


def _read_json(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise FileNotFoundError(
            f"no encoder bundle at {path}: the path does not exist. Create one with "
            "`hanoiworld pretrain-encoder` (hanoiworld_jax.encoder.pretrain_encoder)"
        )
    if not path.is_dir():
        raise EncoderBundleError(f"{path} is a file; an encoder bundle is a directory")
    file = path / BUNDLE_FILE
    try:
        meta = json.loads(file.read_text())
    except FileNotFoundError:
        raise EncoderBundleError(
            f"{path} has no {BUNDLE_FILE}: it is not an encoder bundle (was it written by "
            "pretrain_encoder? A V-JEPA 2 backbone alone is loaded with hanoiworld_jax.vjepa2.load)"
        ) from None
    except ValueError as err:
        raise EncoderBundleError(
            f"{file} is not valid JSON ({err}); re-create the bundle"
        ) from None
    if not isinstance(meta, dict) or meta.get("format") != BUNDLE_FORMAT:
        raise EncoderBundleError(f"{file} is not a {BUNDLE_FORMAT} file; re-create the bundle")
    if meta.get("version") != BUNDLE_VERSION:
        raise EncoderBundleError(
            f"{file} has version {meta.get('version')!r}; this code reads version {BUNDLE_VERSION}"
        )
    return meta


def bundle_head_objective(path: str | Path) -> str | None:
    """The head-stage objective a bundle was trained with (``PretrainConfig.head_objective``,
    recorded in its metadata); bundles written before the option are "masked". None when
    ``path`` holds no readable ``bundle.json`` (a V-JEPA 2 checkpoint, a missing path)."""
    try:
        meta = json.loads((Path(path) / BUNDLE_FILE).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(meta, dict) or meta.get("format") != BUNDLE_FORMAT:
        return None
    return str((meta.get("metadata") or {}).get("head_objective", "masked"))


def load_bundle(path: str | Path) -> EncoderBundle:
    """Loads an encoder bundle written by :func:`save_bundle` / ``pretrain_encoder``.

    Args:
        path: the bundle directory.

    Returns:
        An :class:`EncoderBundle`; ``bundle.embed(frames uint8 [N, 64, 64, 3])`` (or clips
        ``[N, 2, 64, 64, 3]`` when ``bundle.clip_frames == 2``) gives
        ``float32 [N, bundle.embed_dim]``.

    Raises:
        FileNotFoundError: the path does not exist.
        EncoderBundleError: it is not a bundle, is truncated, or its parts disagree.
    """
    path = Path(path)
    meta = _read_json(path)
    try:
        head = HeadConfig.from_dict(meta["head"])
        image_size = int(meta["image_size"])
        clip_frames = int(meta.get("clip_frames", 1))  # bundles before the field: still frames
    except (KeyError, TypeError, ValueError) as err:
        raise EncoderBundleError(
            f"{path / BUNDLE_FILE} holds an invalid head config: {err}"
        ) from None
    try:
        backbone, backbone_params = vjepa2_io.load(path / BACKBONE_DIR)
    except vjepa2_io.BundleError as err:
        raise EncoderBundleError(f"bad backbone in encoder bundle {path}: {err}") from None
    config = backbone.config
    try:
        check_clip_frames(clip_frames, config.tubelet_size)
    except ValueError as err:
        raise EncoderBundleError(f"{path / BUNDLE_FILE}: {err}") from None
    grid = token_grid(config, image_size)
    if list(grid) != list(meta.get("token_grid", grid)):
        raise EncoderBundleError(
            f"{path}: bundle.json says token grid {meta['token_grid']} but the backbone gives "
            f"{list(grid)} at image_size={image_size}"
        )
    head_params = vjepa2_io.read_param_file(
        path / HEAD_FILE,
        head_param_shapes(head, config.width, grid),
        meta.get("sha256"),
        error=EncoderBundleError,
        against="bundle.json",
    )
    embed_dim = meta.get("embed_dim")
    if embed_dim != head.embed_dim():
        raise EncoderBundleError(
            f"{path / BUNDLE_FILE}: embed_dim {embed_dim} disagrees with the head config "
            f"({head.embed_dim()})"
        )
    embed_norm = _read_norm(path, meta, head.embed_dim())
    return EncoderBundle(
        config,
        backbone_params,
        head,
        head_params,
        image_size,
        metadata=meta.get("metadata", {}),
        path=path,
        clip_frames=clip_frames,
        embed_norm=embed_norm,
    )


def _read_norm(path: Path, meta: Mapping[str, Any], embed_dim: int) -> dict[str, np.ndarray] | None:
    """The bundle's embedding statistics (None when bundle.json names none), checked like the
    head's parameters (present, sha256, shapes) and then for finite, positive stds."""
    if meta.get("embed_norm") is None:
        return None
    shape = jax.ShapeDtypeStruct((embed_dim,), jnp.float32)
    norm = vjepa2_io.read_param_file(
        path / NORM_FILE,
        {"mean": shape, "std": shape},
        meta.get("sha256"),
        error=EncoderBundleError,
        against=f"the embedding's {embed_dim} dimensions",
    )
    return _check_norm(norm, embed_dim, str(path / NORM_FILE))
