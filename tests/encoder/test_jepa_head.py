"""Bottleneck, spatial predictor, EMA teacher and pooling (hanoiworld_jax.nets.jepa_head)."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.encoder.config import HeadConfig
from hanoiworld_jax.encoder.masking import random_patch_mask
from hanoiworld_jax.encoder.steps import head_loss, scatter_tokens
from hanoiworld_jax.nets import jepa_head

GRID = (4, 4)
WIDTH = 12


HEAD = jepa_head.JEPAHead(features=8, hidden=8)
# Jitted once for the module: op-by-op Flax calls compile every primitive and cost seconds.
_APPLY = jax.jit(HEAD.apply, static_argnums=3)
_EMBED = jax.jit(lambda p, t: HEAD.apply(p, t, GRID, method=jepa_head.JEPAHead.embed))


@functools.lru_cache(maxsize=1)
def _init_cached():
    tokens = jax.random.normal(jax.random.key(0), (2, 16, WIDTH))
    mask = jnp.zeros((2, 16), bool)
    params = jax.jit(HEAD.init, static_argnums=3)(jax.random.key(1), tokens, mask, GRID)["params"]
    return params, tokens


def _init():
    params, tokens = _init_cached()
    return HEAD, params, tokens


@pytest.mark.parametrize("batch", [1, 3])
def test_spatial_predictor__keeps_grid_and_sets_channels(batch):
    module = jepa_head.SpatialPredictor(features=128, hidden=128)
    grid = jnp.ones((batch, 8, 8, 128))
    params = jax.jit(module.init)(jax.random.key(0), grid)
    out = jax.jit(module.apply)(params, grid)
    chex.assert_shape(out, (batch, 8, 8, 128))
    kernels = {name: p["kernel"].shape for name, p in params["params"].items()}
    assert kernels == {
        "conv1": (3, 3, 128, 128),
        "conv2": (3, 3, 128, 128),
        "conv3": (1, 1, 128, 128),
    }


def test_spatial_predictor__residual_adds_the_input_grid():
    plain = jepa_head.SpatialPredictor(features=6, hidden=4)
    residual = jepa_head.SpatialPredictor(features=6, hidden=4, residual=True)
    grid = jax.random.normal(jax.random.key(0), (2, 4, 4, 6))
    params = jax.jit(plain.init)(jax.random.key(1), grid)  # same parameter tree for both
    np.testing.assert_allclose(
        jax.jit(residual.apply)(params, grid), grid + jax.jit(plain.apply)(params, grid), atol=1e-6
    )
    assert HeadConfig(features=6, hidden=4, residual=True).module().residual


def test_bottleneck__is_per_token_linear():
    module = jepa_head.Bottleneck(features=5)
    tokens = jax.random.normal(jax.random.key(0), (2, 7, WIDTH))
    params = jax.jit(module.init)(jax.random.key(1), tokens)
    out = jax.jit(module.apply)(params, tokens)
    chex.assert_shape(out, (2, 7, 5))
    p = params["params"]["Dense_0"]
    np.testing.assert_allclose(out, tokens @ p["kernel"] + p["bias"], rtol=1e-5, atol=1e-6)


def test_jepa_head__output_ignores_tokens_at_masked_positions():
    _, params, tokens = _init()
    mask = jnp.zeros((2, 16), bool).at[:, [0, 5, 6]].set(True)
    out = _APPLY({"params": params}, tokens, mask, GRID)
    chex.assert_shape(out, (2, 16, 8))
    scrambled = tokens.at[:, [0, 5, 6]].set(1e3)
    np.testing.assert_array_equal(out, _APPLY({"params": params}, scrambled, mask, GRID))
    # ...while a visible token does matter.
    changed = _APPLY({"params": params}, tokens.at[:, 1].set(1e3), mask, GRID)
    assert not np.allclose(out, changed)


def test_jepa_head__mask_token_fills_masked_cells():
    _, params, tokens = _init()
    params = dict(params, mask_token=jnp.arange(8.0))
    mask = jnp.ones((2, 16), bool)
    out = _APPLY({"params": params}, tokens, mask, GRID)
    # Everything masked: every sample sees the same constant grid, so the outputs agree (to
    # float rounding: XLA may take another vector path for another batch row; on an AMD EPYC
    # host one element of 128 differed by 3e-8 at 0.0079, beyond rtol 1e-6 alone).
    np.testing.assert_allclose(out[0], out[1], rtol=1e-6, atol=1e-6)


def test_jepa_head__embed_equals_unmasked_student():
    _, params, tokens = _init()
    full = _EMBED({"params": params}, tokens)
    student = _APPLY({"params": params}, tokens, jnp.zeros((2, 16), bool), GRID)
    chex.assert_shape(full, (2, 4, 4, 8))
    np.testing.assert_allclose(full.reshape(2, 16, 8), student, rtol=1e-6)


def test_ema_update__hand_math():
    teacher = {"w": jnp.array([1.0, 2.0])}
    student = {"w": jnp.array([0.0, 4.0])}
    once = jepa_head.ema_update(teacher, student, 0.996)
    np.testing.assert_allclose(once["w"], [0.996, 0.996 * 2 + 0.004 * 4], rtol=1e-6)
    twice = jepa_head.ema_update(once, student, 0.996)
    np.testing.assert_allclose(twice["w"][0], 0.996**2, rtol=1e-6)


def test_init_teacher__copies_student_bottleneck():
    _, params, _ = _init()
    teacher = jepa_head.init_teacher(params)
    assert set(teacher) == {"bottleneck"}
    chex.assert_trees_all_equal(teacher["bottleneck"], params["bottleneck"])


def test_head_loss__no_gradient_reaches_teacher():
    head_cfg = HeadConfig(features=8, hidden=8, pool_grid=(2, 2))
    _, params, tokens = _init()
    teacher = jax.tree.map(lambda x: x + 0.1, jepa_head.init_teacher(params))
    patch_mask = random_patch_mask(jax.random.key(3), 2, 16, 0.5)
    visible = jnp.take_along_axis(tokens, patch_mask.keep_ids[..., None], axis=1)
    grads = jax.jit(
        jax.grad(
            lambda s, t: head_loss(s, t, tokens, visible, patch_mask, GRID, head_cfg)[0],
            argnums=(0, 1),
        )
    )(params, teacher)
    student_grads, teacher_grads = grads
    for leaf in jax.tree.leaves(teacher_grads):
        np.testing.assert_array_equal(leaf, 0.0)
    assert all(float(jnp.abs(g).sum()) > 0 for g in jax.tree.leaves(student_grads["bottleneck"]))


def test_scatter_tokens__places_visible_rows():
    visible = jnp.array([[[1.0], [2.0]]])
    out = scatter_tokens(visible, jnp.array([[1, 3]]), 4)
    np.testing.assert_array_equal(out[0, :, 0], [0.0, 1.0, 0.0, 2.0])


def test_pool_embedding__grid_average_hand_value():
    grid = jnp.arange(16.0).reshape(1, 4, 4, 1)  # rows [0..3], [4..7], ...
    out = jepa_head.pool_embedding(grid, "grid", (2, 2))
    # top-left 2x2 cell: (0 + 1 + 4 + 5) / 4 = 2.5; top-right 4.5; bottom 10.5, 12.5.
    np.testing.assert_allclose(out, [[2.5, 4.5, 10.5, 12.5]])
    np.testing.assert_allclose(jepa_head.pool_embedding(grid, "mean", (2, 2)), [[7.5]])


def test_pool_embedding__default_shape_is_2048():
    out = jepa_head.pool_embedding(jnp.zeros((3, 8, 8, 128)), "grid", (4, 4))
    chex.assert_shape(out, (3, 2048))


def test_pool_embedding__rejects_indivisible_grid():
    with pytest.raises(ValueError, match="pool_grid"):
        jepa_head.pool_embedding(jnp.zeros((1, 8, 8, 4)), "grid", (3, 3))
