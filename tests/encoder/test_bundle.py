"""Preprocessing, the jitted embed, and the encoder bundle round trip and errors."""

from __future__ import annotations

import functools
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.encoder import bundle as bundle_lib
from hanoiworld_jax.encoder.config import DEBUG_BACKBONE, HeadConfig, HeadTrainConfig
from hanoiworld_jax.encoder.embed import IMAGENET_MEAN, IMAGENET_STD, preprocess_frames
from hanoiworld_jax.encoder.steps import make_head_step
from hanoiworld_jax.vjepa2.model import VisionTransformer

HEAD = HeadConfig(features=8, hidden=8, pool_grid=(2, 2))
# One jitted initialiser each, shared by every seed (a new module instance would recompile).
_INIT_BACKBONE = jax.jit(VisionTransformer(DEBUG_BACKBONE).init)
_INIT_HEAD = make_head_step(DEBUG_BACKBONE, HEAD, HeadTrainConfig(steps=2), 64)[0]


@functools.lru_cache(maxsize=2)
def _parts(seed: int = 0):
    """Random backbone and head params; cached: initialising compiles, which costs seconds."""
    key_backbone, key_head = jax.random.split(jax.random.key(seed))
    video = jnp.zeros((1, 1, 64, 64, 3))
    backbone = _INIT_BACKBONE(key_backbone, video)["params"]
    head = _INIT_HEAD(key_head).params
    # A non-zero mask token so the round trip checks every head leaf.
    head = dict(head, mask_token=jnp.linspace(-1.0, 1.0, HEAD.features))
    return backbone, head


def _frames(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)


def test_preprocess_frames__imagenet_normalisation_hand_value():
    frames = jnp.full((1, 64, 64, 3), 255, jnp.uint8)
    out = preprocess_frames(frames, 64)
    chex.assert_shape(out, (1, 1, 64, 64, 3))
    expected = (1.0 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
    np.testing.assert_allclose(out[0, 0, 3, 5], expected, rtol=1e-6)


def test_preprocess_frames__resizes_to_backbone_input():
    frames = jnp.zeros((2, 32, 48, 3), jnp.uint8)
    out = preprocess_frames(frames, 64)
    chex.assert_shape(out, (2, 1, 64, 64, 3))
    # A constant image stays constant under bilinear resizing.
    expected = -np.array(IMAGENET_MEAN) / np.array(IMAGENET_STD)
    np.testing.assert_allclose(out[0, 0, 10, 10], expected, rtol=1e-5)


@pytest.fixture
def counting_embed(monkeypatch):
    """Builds embed functions that raise if traced twice (fresh, not from the shared cache)."""
    original = bundle_lib.make_embed_fn
    monkeypatch.setattr(
        bundle_lib,
        "make_embed_fn",
        lambda *a, **k: chex.assert_max_traces(original(*a, **k), n=1),
    )
    bundle_lib.jitted_embed_fn.cache_clear()
    yield
    bundle_lib.jitted_embed_fn.cache_clear()  # later tests must not get the counting one


def test_embed__shapes_dtype_and_compiles_once(counting_embed):
    backbone, head = _parts()
    encoder = bundle_lib.EncoderBundle(DEBUG_BACKBONE, backbone, HEAD, head, 64)
    assert encoder.embed_dim == 2 * 2 * 8
    first = encoder.embed(_frames(4, seed=1))
    second = encoder.embed(_frames(4, seed=2))  # same shape: no retrace
    chex.assert_shape(first, (4, 32))
    assert first.dtype == jnp.float32
    assert not np.allclose(first, second)
    # Another bundle of the same architecture (e.g. the probe's random encoder) shares the
    # compiled function: still no second trace.
    other_backbone, other_head = _parts(seed=1)
    other = bundle_lib.EncoderBundle(DEBUG_BACKBONE, other_backbone, HEAD, other_head, 64)
    assert not np.allclose(other.embed(_frames(4, seed=1)), first)


def test_embed__rejects_float_frames_and_missing_batch_axis():
    backbone, head = _parts()
    encoder = bundle_lib.EncoderBundle(DEBUG_BACKBONE, backbone, HEAD, head, 64)
    with pytest.raises(ValueError, match="uint8"):
        encoder.embed(np.zeros((2, 64, 64, 3), np.float32))
    with pytest.raises(ValueError, match="batch axis"):
        encoder.embed(np.zeros((64, 64, 3), np.uint8))


def test_embed_many__matches_single_calls_with_padding():
    backbone, head = _parts()
    encoder = bundle_lib.EncoderBundle(DEBUG_BACKBONE, backbone, HEAD, head, 64)
    frames = _frames(6)
    many = encoder.embed_many(frames, chunk=4)  # chunks of 4 and 2 (padded to 4)
    chex.assert_shape(many, (6, 32))
    np.testing.assert_allclose(many[2:], np.asarray(encoder.embed(frames[2:])), atol=1e-6)
    np.testing.assert_allclose(many[:4], np.asarray(encoder.embed(frames[:4])), atol=1e-6)
    chex.assert_shape(encoder.embed_many(frames[:3], chunk=4), (3, 32))  # padded up


def test_backbone_features_many__pooled_backbone_tokens_by_hand():
    backbone, head = _parts()
    encoder = bundle_lib.EncoderBundle(DEBUG_BACKBONE, backbone, HEAD, head, 64)
    frames = _frames(3)
    features = encoder.backbone_features_many(frames, chunk=2)  # a padded second chunk
    width = DEBUG_BACKBONE.width
    chex.assert_shape(features, (3, 2 * 2 * width))
    # By hand: tokens on the 8x8 grid, each 4x4 quarter averaged, cells in raster order.
    tokens = VisionTransformer(DEBUG_BACKBONE).apply(
        {"params": backbone}, preprocess_frames(jnp.asarray(frames), 64)
    )
    grid = np.asarray(tokens).reshape(3, 8, 8, width)
    top_right = grid[:, :4, 4:].mean(axis=(1, 2))
    np.testing.assert_allclose(features[:, width : 2 * width], top_right, atol=1e-5)
    assert encoder.backbone_features_many(frames[:0]).shape == (0, 2 * 2 * width)
    with pytest.raises(ValueError, match="uint8"):
        encoder.backbone_features_many(frames.astype(np.float32))


def test_bundle__round_trip_gives_identical_embeddings(tmp_path):
    backbone, head = _parts()
    path = bundle_lib.save_bundle(
        tmp_path / "bundle", DEBUG_BACKBONE, backbone, HEAD, head, 64, metadata={"task": "x"}
    )
    before = bundle_lib.EncoderBundle(DEBUG_BACKBONE, backbone, HEAD, head, 64)
    loaded = bundle_lib.load_bundle(path)
    frames = _frames(4)
    np.testing.assert_array_equal(
        np.asarray(loaded.embed(frames)), np.asarray(before.embed(frames))
    )
    assert loaded.embed_dim == 32
    assert loaded.metadata == {"task": "x"}
    assert loaded.head == HEAD
    # Saving again replaces the bundle atomically (no temp dirs left behind).
    bundle_lib.save_bundle(path, DEBUG_BACKBONE, backbone, HEAD, head, 64)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle"]


def test_embedding_statistics__standardise_and_floor_a_constant_dimension():
    rng = np.random.default_rng(0)
    x = np.stack([0.9 + 0.03 * rng.normal(size=500), np.full(500, 2.0)], axis=1)
    stats = bundle_lib.embedding_statistics(x)
    np.testing.assert_allclose(stats["mean"], [x[:, 0].mean(), 2.0], rtol=1e-6)
    np.testing.assert_allclose(stats["std"][0], x[:, 0].std(), rtol=1e-5)
    # The constant dimension's std is floored at 1% of the median std, not 0.
    assert stats["std"][1] == pytest.approx(0.01 * np.median(x.std(axis=0)), rel=1e-5)
    with pytest.raises(ValueError, match="N >= 2"):
        bundle_lib.embedding_statistics(x[:1])
    with pytest.raises(ValueError, match="NaN"):
        bundle_lib.embedding_statistics(np.full((3, 2), np.nan))


def test_bundle__embed_norm_round_trip_standardises(tmp_path):
    backbone, head = _parts()
    raw = bundle_lib.EncoderBundle(DEBUG_BACKBONE, backbone, HEAD, head, 64)
    frames = _frames(6)
    norm = bundle_lib.embedding_statistics(np.asarray(raw.embed(frames)))
    path = bundle_lib.save_bundle(
        tmp_path / "b", DEBUG_BACKBONE, backbone, HEAD, head, 64, embed_norm=norm
    )
    assert (path / bundle_lib.NORM_FILE).is_file()
    loaded = bundle_lib.load_bundle(path)
    out = np.asarray(loaded.embed(frames))
    np.testing.assert_allclose(out, (np.asarray(raw.embed(frames)) - norm["mean"]) / norm["std"],
                               rtol=1e-5, atol=1e-5)  # fmt: skip
    np.testing.assert_allclose(out.mean(axis=0), 0.0, atol=1e-4)
    np.testing.assert_allclose(out.std(axis=0), 1.0, rtol=1e-3)
    # A bundle without statistics (written before they existed) embeds unnormalised.
    plain = bundle_lib.save_bundle(tmp_path / "p", DEBUG_BACKBONE, backbone, HEAD, head, 64)
    assert bundle_lib.load_bundle(plain).embed_norm is None
    assert not (plain / bundle_lib.NORM_FILE).exists()


def test_bundle__bad_embed_norm_is_named(tmp_path):
    backbone, head = _parts()
    norm = {"mean": np.zeros(32, np.float32), "std": np.ones(32, np.float32)}
    with pytest.raises(ValueError, match="32 dimensions"):
        bundle_lib.save_bundle(
            tmp_path / "x", DEBUG_BACKBONE, backbone, HEAD, head, 64,
            embed_norm={"mean": np.zeros(5), "std": np.ones(5)},
        )  # fmt: skip
    with pytest.raises(ValueError, match="std <= 0"):
        bundle_lib.save_bundle(
            tmp_path / "x", DEBUG_BACKBONE, backbone, HEAD, head, 64,
            embed_norm={"mean": np.zeros(32), "std": np.zeros(32)},
        )  # fmt: skip
    path = bundle_lib.save_bundle(
        tmp_path / "b", DEBUG_BACKBONE, backbone, HEAD, head, 64, embed_norm=norm
    )
    data = bytearray((path / bundle_lib.NORM_FILE).read_bytes())
    data[-20] ^= 0x01
    (path / bundle_lib.NORM_FILE).write_bytes(data)
    with pytest.raises(bundle_lib.EncoderBundleError, match="embed_norm.msgpack fails its sha256"):
        bundle_lib.load_bundle(path)
    (path / bundle_lib.NORM_FILE).unlink()
    with pytest.raises(bundle_lib.EncoderBundleError, match="embed_norm.msgpack is missing"):
        bundle_lib.load_bundle(path)


def test_load_bundle__missing_path_names_the_fix(tmp_path):
    with pytest.raises(FileNotFoundError, match="pretrain-encoder"):
        bundle_lib.load_bundle(tmp_path / "nope")


def test_load_bundle__directory_without_bundle_json(tmp_path):
    with pytest.raises(bundle_lib.EncoderBundleError, match="bundle.json"):
        bundle_lib.load_bundle(tmp_path)


def test_load_bundle__truncated_head_file(tmp_path):
    backbone, head = _parts()
    path = bundle_lib.save_bundle(tmp_path / "b", DEBUG_BACKBONE, backbone, HEAD, head, 64)
    data = (path / bundle_lib.HEAD_FILE).read_bytes()
    (path / bundle_lib.HEAD_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(bundle_lib.EncoderBundleError, match="truncated or corrupt"):
        bundle_lib.load_bundle(path)


def test_load_bundle__flipped_bit_or_missing_file_is_named(tmp_path):
    backbone, head = _parts()
    path = bundle_lib.save_bundle(tmp_path / "b", DEBUG_BACKBONE, backbone, HEAD, head, 64)
    data = bytearray((path / bundle_lib.HEAD_FILE).read_bytes())
    data[-3] ^= 0x01  # inside the last float: msgpack would read another number
    (path / bundle_lib.HEAD_FILE).write_bytes(data)
    with pytest.raises(bundle_lib.EncoderBundleError, match="head.msgpack fails its sha256"):
        bundle_lib.load_bundle(path)
    (path / bundle_lib.HEAD_FILE).unlink()
    with pytest.raises(bundle_lib.EncoderBundleError, match="head.msgpack is missing"):
        bundle_lib.load_bundle(path)
    (path / "backbone" / "encoder.msgpack").unlink()
    with pytest.raises(bundle_lib.EncoderBundleError, match="backbone/encoder.msgpack is missing"):
        bundle_lib.load_bundle(path)


def test_load_bundle__head_config_that_disagrees_with_params(tmp_path):
    backbone, head = _parts()
    path = bundle_lib.save_bundle(tmp_path / "b", DEBUG_BACKBONE, backbone, HEAD, head, 64)
    meta = json.loads((path / bundle_lib.BUNDLE_FILE).read_text())
    meta["head"]["features"] = 16
    meta["embed_dim"] = 64
    (path / bundle_lib.BUNDLE_FILE).write_text(json.dumps(meta))
    with pytest.raises(bundle_lib.EncoderBundleError, match="does not match"):
        bundle_lib.load_bundle(path)


def test_save_bundle__refuses_to_replace_a_foreign_directory(tmp_path):
    backbone, head = _parts()
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "keep.txt").write_text("x")
    with pytest.raises(bundle_lib.EncoderBundleError, match="refusing"):
        bundle_lib.save_bundle(tmp_path / "data", DEBUG_BACKBONE, backbone, HEAD, head, 64)
    assert (tmp_path / "data" / "keep.txt").exists()


def test_preprocess_frames__keeps_the_time_axis_of_clips():
    clips = jnp.zeros((3, 2, 32, 32, 3), jnp.uint8).at[:, 1].set(255)
    out = preprocess_frames(clips, 64)
    chex.assert_shape(out, (3, 2, 64, 64, 3))
    white = (1.0 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
    np.testing.assert_allclose(out[1, 1, 7, 9], white, rtol=1e-5)
    np.testing.assert_allclose(out[1, 0, 7, 9], -np.array(IMAGENET_MEAN) / IMAGENET_STD, rtol=1e-5)


def test_embed__two_frame_clips_see_motion_and_a_repeated_frame_is_the_still_frame():
    backbone, head = _parts()
    clip_encoder = bundle_lib.EncoderBundle(DEBUG_BACKBONE, backbone, HEAD, head, 64, clip_frames=2)
    still_encoder = bundle_lib.EncoderBundle(DEBUG_BACKBONE, backbone, HEAD, head, 64)
    frames = _frames(3, seed=4)
    repeated = np.stack([frames, frames], axis=1)
    # (o_t, o_t) is exactly what a still frame is: the backbone repeats it to fill the tubelet.
    np.testing.assert_allclose(
        np.asarray(clip_encoder.embed(repeated)), np.asarray(still_encoder.embed(frames)), atol=1e-5
    )
    moved = np.stack([np.roll(frames, 3, axis=2), frames], axis=1)
    assert not np.allclose(clip_encoder.embed(moved), clip_encoder.embed(repeated), atol=1e-4)


def test_embed__clip_bundle_rejects_still_frames_naming_the_clip_builders():
    backbone, head = _parts()
    encoder = bundle_lib.EncoderBundle(DEBUG_BACKBONE, backbone, HEAD, head, 64, clip_frames=2)
    with pytest.raises(ValueError, match=r"\[N, 2, H, W, 3\].*FrameHistory"):
        encoder.embed(_frames(2))
    with pytest.raises(ValueError, match="FrameHistory"):
        encoder.embed(np.zeros((2, 3, 64, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="clip_frames must be 1"):
        bundle_lib.EncoderBundle(DEBUG_BACKBONE, backbone, HEAD, head, 64, clip_frames=3)


def test_bundle__clip_frames_round_trip_and_old_bundles_read_as_still_frames(tmp_path):
    backbone, head = _parts()
    path = bundle_lib.save_bundle(
        tmp_path / "bundle", DEBUG_BACKBONE, backbone, HEAD, head, 64, clip_frames=2
    )
    assert bundle_lib.load_bundle(path).clip_frames == 2
    meta = json.loads((path / bundle_lib.BUNDLE_FILE).read_text())
    del meta["clip_frames"]  # as written before the field existed
    (path / bundle_lib.BUNDLE_FILE).write_text(json.dumps(meta))
    assert bundle_lib.load_bundle(path).clip_frames == 1
    meta["clip_frames"] = 4
    (path / bundle_lib.BUNDLE_FILE).write_text(json.dumps(meta))
    with pytest.raises(bundle_lib.EncoderBundleError, match="clip_frames"):
        bundle_lib.load_bundle(path)
