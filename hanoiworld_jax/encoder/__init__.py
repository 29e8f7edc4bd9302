"""The HanoiWorld encoder stage: frames -> JEPA-trained encoder bundle -> embeddings.

Host entry points:

- :func:`pretrain_encoder` (``hanoiworld pretrain-encoder``): collects frames, pretrains a small
  V-JEPA backbone from scratch (or loads a converted checkpoint), trains the bottleneck +
  spatial predictor against an EMA teacher, writes checkpoints, curves, metrics, the probe and
  the bundle. Configured by :class:`PretrainConfig` (presets in :data:`PRESETS`).
- :func:`load_bundle`: the agent's one-argument loader; ``bundle.embed(frames uint8
  [N, 64, 64, 3]) -> float32 [N, bundle.embed_dim]``, or clips ``[N, 2, 64, 64, 3]``
  ``(o_{t-1}, o_t)`` for a bundle with ``clip_frames == 2`` (the default; built by
  :class:`FrameHistory` for streams and :func:`clip_batch` for datasets).

Device code lives in :mod:`~hanoiworld_jax.encoder.masking`, :mod:`~hanoiworld_jax.encoder.steps`
and :mod:`~hanoiworld_jax.encoder.embed`; the modules importing gymnasium/highway-env do so
lazily inside host functions only.
"""

from hanoiworld_jax.encoder.bundle import (
    EncoderBundle,
    EncoderBundleError,
    load_bundle,
    save_bundle,
)
from hanoiworld_jax.encoder.clips import FrameHistory, clip_batch
from hanoiworld_jax.encoder.config import (
    PRESETS,
    BackboneTrainConfig,
    HeadConfig,
    HeadTrainConfig,
    PretrainConfig,
)
from hanoiworld_jax.encoder.frames import FrameSet, collect_frames, load_frame_dir
from hanoiworld_jax.encoder.pipeline import pretrain_encoder
from hanoiworld_jax.encoder.probe import linear_probe

__all__ = [
    "PRESETS",
    "BackboneTrainConfig",
    "EncoderBundle",
    "EncoderBundleError",
    "FrameHistory",
    "FrameSet",
    "HeadConfig",
    "HeadTrainConfig",
    "PretrainConfig",
    "clip_batch",
    "collect_frames",
    "linear_probe",
    "load_bundle",
    "load_frame_dir",
    "pretrain_encoder",
    "save_bundle",
]
