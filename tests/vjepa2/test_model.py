"""Unit tests of the Flax V-JEPA 2 encoder, predictor, RoPE and configs (no torch needed)."""

from __future__ import annotations

import math
import subprocess
import sys
from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax import vjepa2
from hanoiworld_jax.vjepa2 import model as vmodel

# head_dim 16 -> RoPE 4/4/4 channels + 4 unrotated; predictor head_dim 8 -> 2/2/2 + 2.
SMALL = vjepa2.VJEPA2Config(
    width=32,
    depth=2,
    heads=2,
    patch_size=8,
    pred_width=16,
    pred_depth=1,
    pred_heads=2,
    pred_num_mask_tokens=2,
)


@pytest.fixture(scope="module")
def encoder():
    module = vjepa2.VisionTransformer(SMALL)
    video = jnp.zeros((1, 1, 16, 16, 3))
    init = jax.jit(module.init)
    params = init(jax.random.key(0), video)["params"]
    return module, params, jax.jit(module.apply), init


@pytest.fixture(scope="module")
def predictor():
    module = vjepa2.Predictor(SMALL)
    tokens = jnp.zeros((1, 3, SMALL.width))
    ids = jnp.zeros((1, 3), jnp.int32)
    init = jax.jit(module.init, static_argnums=4)
    params = init(jax.random.key(1), tokens, ids, ids, (2, 2, 3))["params"]
    # Zero-initialised mask tokens would hide mask_index; make them distinct.
    params = dict(params, mask_tokens=jax.random.normal(jax.random.key(2), (2, SMALL.pred_width)))
    return module, params, jax.jit(module.apply, static_argnames=("grid",))


def _sharpen(params, factor: float = 10.0):
    """Scales every qkv kernel: at init (std 0.02) attention is nearly uniform, which hides
    position effects; trained weights attend sharply."""

    def scale(path, leaf):
        names = [getattr(k, "key", None) for k in path]
        return leaf * factor if "qkv" in names and names[-1] == "kernel" else leaf

    return jax.tree_util.tree_map_with_path(scale, params)


def _video(seed: int, shape: tuple[int, ...]) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


# ---------------------------------------------------------------------------------- configs


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        (dict(heads=5), "heads"),
        (dict(width=0), "width"),
        (dict(mlp_ratio=-1.0), "mlp_ratio"),
        (dict(pred_heads=7), "pred_heads"),
        (dict(layer_norm_eps=0.0), "layer_norm_eps"),
        (dict(qkv_bias=1), "qkv_bias"),
    ],
)
def test_config__invalid_field_raises_naming_it(changes, field):
    with pytest.raises(ValueError, match=field):
        vjepa2.VJEPA2Config(**changes)


def test_get_config__unknown_name_lists_known_names():
    with pytest.raises(ValueError, match="vitl.*vitg|tiny"):
        vjepa2.get_config("vit-huge")
    assert vjepa2.get_config(vjepa2.DEFAULT_CPU_CONFIG) is vjepa2.CONFIGS["tiny"]


def test_config__dict_round_trip_and_unknown_field():
    cfg = vjepa2.get_config("vitg")
    assert vjepa2.VJEPA2Config.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="use_rope"):
        vjepa2.VJEPA2Config.from_dict({**cfg.to_dict(), "use_rope": True})


def test_configs__release_shapes():
    vitl, vith, vitg = (vjepa2.get_config(n) for n in ("vitl", "vith", "vitg"))
    assert (vitl.width, vitl.depth, vitl.heads, vitl.mlp_hidden) == (1024, 24, 16, 4096)
    assert (vith.width, vith.depth, vith.heads, vith.head_dim) == (1280, 32, 16, 80)
    assert (vitg.width, vitg.depth, vitg.heads, vitg.mlp_hidden) == (1408, 40, 22, 6144)
    assert (vitl.rope_axis_dim, vith.rope_axis_dim, vitg.rope_axis_dim) == (20, 26, 20)
    # Counted by building the official ViT-L (reference doc section 1.6).
    assert vjepa2.count_params(vjepa2.param_shapes(vitl)) == 303_885_312


@pytest.mark.parametrize(
    ("head_dim", "s"), [(64, 20), (80, 26), (32, 10), (20, 6), (12, 4), (4, 0)]
)
def test_rope_axis_dim__official_formula(head_dim, s):
    assert vjepa2.rope_axis_dim(head_dim) == s


def test_grid_shape__values_and_errors():
    tiny = vjepa2.get_config("tiny")
    assert vjepa2.grid_shape(tiny, 1, 64, 64) == (1, 8, 8)
    assert vjepa2.grid_shape(tiny, 6, 64, 32) == (3, 8, 4)
    with pytest.raises(ValueError, match="T=3.*tubelet_size=2"):
        vjepa2.grid_shape(tiny, 3, 64, 64)
    with pytest.raises(ValueError, match="H=60.*patch_size=8"):
        vjepa2.grid_shape(tiny, 2, 60, 64)
    with pytest.raises(ValueError, match="W=4"):
        vjepa2.grid_shape(tiny, 2, 64, 4)


# ------------------------------------------------------------------------------------ RoPE


@partial(jax.jit, static_argnums=2)
def _rope(x, ids, grid):
    cos, sin = vmodel.rope_tables(ids, grid, head_dim=x.shape[-1])
    return vmodel.apply_rope(x, cos, sin)


def test_rope__hand_values_show_tiled_frequency_quirk():
    # head_dim 12 -> s = 4 per axis, omega = (1, 10000**-0.5 = 0.01), tiled: (1, .01, 1, .01).
    x = np.arange(1.0, 13.0, dtype=np.float32).reshape(1, 1, 1, 12)
    # Flat id 7 in grid (T', H', W') = (2, 2, 3): t = 1, h = 0, w = 1.
    out = np.asarray(_rope(x, np.array([[7]]), (2, 2, 3)))[0, 0, 0]
    expected = []
    for chunk, pos in enumerate((1.0, 0.0, 1.0)):  # time, height, width
        v = np.arange(1.0, 13.0)[4 * chunk : 4 * chunk + 4]
        angles = [pos * 1.0, pos * 0.01, pos * 1.0, pos * 0.01]
        for i in (0, 2):  # adjacent pairs; the pair's two channels use different angles
            a, b = v[i], v[i + 1]
            expected.append(a * math.cos(angles[i]) - b * math.sin(angles[i]))
            expected.append(b * math.cos(angles[i + 1]) + a * math.sin(angles[i + 1]))
    np.testing.assert_allclose(out[:12], expected, rtol=1e-6, atol=1e-6)


def test_rope__leaves_remainder_channels_unrotated():
    x = _video(0, (2, 5, 3, 20))  # head_dim 20 -> s = 6: 18 rotated, 2 left
    out = np.asarray(_rope(x, np.arange(5)[None] + 3, (1, 2, 4)))
    np.testing.assert_array_equal(out[..., 18:], x[..., 18:])
    assert not np.allclose(out[..., :18], x[..., :18])


def test_rope_positions__decode_flat_ids_with_actual_grid():
    t, h, w = vmodel.rope_positions(jnp.array([0, 5, 6, 13]), (3, 2, 3))
    np.testing.assert_array_equal(t, [0, 0, 1, 2])
    np.testing.assert_array_equal(h, [0, 1, 0, 0])
    np.testing.assert_array_equal(w, [0, 2, 0, 1])


# --------------------------------------------------------------------------------- encoder


@pytest.mark.parametrize(
    ("shape", "tokens"),
    [((1, 1, 16, 16, 3), 4), ((3, 4, 16, 16, 3), 8), ((2, 2, 16, 40, 3), 10)],
)
def test_encoder__output_shapes(encoder, shape, tokens):
    module, params, *_ = encoder
    out = jax.eval_shape(lambda v: module.apply({"params": params}, v), jnp.zeros(shape))
    assert out.shape == (shape[0], tokens, SMALL.width)
    assert out.dtype == jnp.float32


def test_encoder__tiny_config_embeds_64x64_frame():
    tiny = vjepa2.get_config("tiny")
    module = vjepa2.VisionTransformer(tiny)
    out = jax.eval_shape(
        lambda p, v: module.apply({"params": p}, v),
        vjepa2.param_shapes(tiny),
        jax.ShapeDtypeStruct((2, 1, 64, 64, 3), jnp.float32),
    )
    assert out.shape == (2, 64, 192)


def test_encoder__single_frame_equals_duplicated_frame(encoder):
    _, params, apply, _ = encoder
    frame = _video(0, (2, 1, 16, 16, 3))
    single = apply({"params": params}, frame)
    doubled = apply({"params": params}, np.repeat(frame, 2, axis=1))
    np.testing.assert_allclose(single, doubled, atol=1e-6)


def test_encoder__keep_all_ids_equals_no_keep_ids(encoder):
    _, params, apply, _ = encoder
    video = _video(1, (2, 4, 16, 16, 3))
    full = apply({"params": params}, video)
    ids = np.tile(np.arange(8, dtype=np.int32), (2, 1))
    np.testing.assert_allclose(apply({"params": params}, video, ids), full, atol=1e-6)


def test_encoder__permuted_keep_ids_keep_true_positions(encoder):
    # If positions followed the slot instead of the id, permuting would change the values.
    _, params, apply, _ = encoder
    video = _video(2, (2, 4, 16, 16, 3))
    full = np.asarray(apply({"params": params}, video))
    rng = np.random.default_rng(0)
    perm = np.stack([rng.permutation(8) for _ in range(2)]).astype(np.int32)
    out = np.asarray(apply({"params": params}, video, perm))
    np.testing.assert_allclose(out, np.take_along_axis(full, perm[..., None], axis=1), atol=1e-5)


def test_encoder__kept_tokens_use_their_grid_offsets(encoder):
    # Patches A, B kept at ids (0, 1) (side by side) vs (0, 3) (diagonal): same content, so
    # only the true positions (relative RoPE offsets) can make the outputs differ. A slot-based
    # position would give identical outputs.
    _, params, apply, _ = encoder
    a, b = _video(3, (1, 2, 8, 8, 3)), _video(4, (1, 2, 8, 8, 3))
    side = np.zeros((1, 2, 16, 16, 3), np.float32)
    side[:, :, :8, :8], side[:, :, :8, 8:] = a, b
    diag = np.zeros((1, 2, 16, 16, 3), np.float32)
    diag[:, :, :8, :8], diag[:, :, 8:, 8:] = a, b
    params = _sharpen(params)
    out_side = np.asarray(apply({"params": params}, side, np.array([[0, 1]], np.int32)))
    out_diag = np.asarray(apply({"params": params}, diag, np.array([[0, 3]], np.int32)))
    assert np.abs(out_side - out_diag).max() > 1e-3


def test_encoder__depends_on_every_token(encoder):
    _, params, apply, _ = encoder
    video = _video(4, (1, 2, 16, 16, 3))
    changed = video.copy()
    changed[:, :, 8:, 8:] += 1.0  # only the last patch
    a = np.asarray(apply({"params": params}, video))
    b = np.asarray(apply({"params": params}, changed))
    assert (np.abs(a - b).max(-1) > 1e-4).all()  # attention mixes it into every token


@pytest.mark.parametrize(
    ("shape", "keep", "match"),
    [
        ((1, 16, 16, 3), None, "time axis"),
        ((1, 3, 16, 16, 3), None, "T=3"),
        ((1, 2, 12, 16, 3), None, "H=12"),
        ((1, 2, 16, 16, 1), None, "channels"),
        ((1, 2, 16, 16, 3), np.zeros((2, 3), np.int32), "keep_ids"),
        ((1, 2, 16, 16, 3), np.zeros((1, 3), np.float32), "integer"),
    ],
)
def test_encoder__rejects_bad_input(encoder, shape, keep, match):
    module, params, *_ = encoder
    with pytest.raises(ValueError, match=match):
        module.apply({"params": params}, np.zeros(shape, np.float32), keep)


def test_encoder__init_is_deterministic_per_key(encoder):
    *_, init = encoder
    video = jnp.zeros((1, 1, 16, 16, 3))
    a, b, c = (init(jax.random.key(k), video)["params"] for k in (5, 5, 6))
    chex.assert_trees_all_equal(a, b)
    assert not np.allclose(
        a["blocks_0"]["attn"]["qkv"]["kernel"], c["blocks_0"]["attn"]["qkv"]["kernel"]
    )
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(
        vjepa2.param_shapes(SMALL)
    )


def test_encoder__jit_does_not_retrace_for_new_params(encoder):
    module, params, *_ = encoder

    @jax.jit
    @chex.assert_max_traces(n=1)
    def encode(p, v):
        return module.apply({"params": p}, v)

    video = _video(5, (1, 2, 16, 16, 3))
    encode(params, video)
    encode(jax.tree_util.tree_map(lambda x: x * 1.01, params), video)


# ------------------------------------------------------------------------------- predictor


def _context_target(seed: int, n: int = 12, n_context: int = 7):
    rng = np.random.default_rng(seed)
    order = np.stack([rng.permutation(n) for _ in range(2)]).astype(np.int32)
    tokens = rng.standard_normal((2, n_context, SMALL.width)).astype(np.float32)
    return tokens, order[:, :n_context], order[:, n_context:]


def test_predictor__output_shape_and_target_order(predictor):
    _, params, apply = predictor
    tokens, ctx, tgt = _context_target(0)
    out = np.asarray(apply({"params": params}, tokens, ctx, tgt, grid=(2, 2, 3)))
    assert out.shape == (2, 5, SMALL.width)
    perm = np.array([3, 0, 4, 1, 2])
    out_perm = apply({"params": params}, tokens, ctx, tgt[:, perm], grid=(2, 2, 3))
    np.testing.assert_allclose(out_perm, out[:, perm], atol=1e-5)


def test_predictor__invariant_to_context_order(predictor):
    _, params, apply = predictor
    tokens, ctx, tgt = _context_target(1)
    out = apply({"params": params}, tokens, ctx, tgt, grid=(2, 2, 3))
    perm = np.array([6, 2, 0, 5, 1, 4, 3])
    shuffled = apply({"params": params}, tokens[:, perm], ctx[:, perm], tgt, grid=(2, 2, 3))
    np.testing.assert_allclose(shuffled, out, atol=1e-5)


def test_predictor__mask_index_selects_token_modulo_bank(predictor):
    _, params, apply = predictor
    tokens, ctx, tgt = _context_target(2)
    outs = [
        np.asarray(apply({"params": params}, tokens, ctx, tgt, grid=(2, 2, 3), mask_index=i))
        for i in (0, 1, 2)
    ]
    assert np.abs(outs[0] - outs[1]).max() > 1e-3
    np.testing.assert_allclose(outs[2], outs[0], atol=1e-6)


def test_predictor__grid_changes_positions(predictor):
    _, params, apply = predictor
    params = _sharpen(params)
    tokens, ctx, tgt = _context_target(3)
    a = np.asarray(apply({"params": params}, tokens, ctx, tgt, grid=(2, 2, 3)))
    b = np.asarray(apply({"params": params}, tokens, ctx, tgt, grid=(1, 3, 4)))
    assert np.abs(a - b).max() > 1e-4


@pytest.mark.parametrize(
    ("tokens_shape", "ctx_shape", "tgt_shape", "grid", "match"),
    [
        ((2, 7, 31), (2, 7), (2, 5), (2, 2, 3), "width=32"),
        ((2, 7, 32), (2, 6), (2, 5), (2, 2, 3), "must match"),
        ((2, 7, 32), (2, 7), (1, 5), (2, 2, 3), "target_ids"),
        ((2, 7, 32), (2, 7), (2, 5), (2, 6), "grid"),
    ],
)
def test_predictor__rejects_inconsistent_input(
    predictor, tokens_shape, ctx_shape, tgt_shape, grid, match
):
    module, params, _ = predictor
    with pytest.raises(ValueError, match=match):
        module.apply(
            {"params": params},
            np.zeros(tokens_shape, np.float32),
            np.zeros(ctx_shape, np.int32),
            np.zeros(tgt_shape, np.int32),
            grid,
        )


# -------------------------------------------------------------------------------- boundary


def test_vjepa2_import__does_not_import_torch_transformers_safetensors():
    code = (
        "import sys\n"
        "import hanoiworld_jax.vjepa2, hanoiworld_jax.vjepa2.model, hanoiworld_jax.vjepa2.io\n"
        "import hanoiworld_jax.vjepa2.convert\n"
        "bad = [m for m in ('torch', 'transformers', 'safetensors') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "", f"imported: {result.stdout.strip()}"
