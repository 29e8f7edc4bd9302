"""DreamerV3's CNN encoder and transposed-CNN decoder: shapes and structure at depth 4."""

from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.nets.conv import ConvDecoder, ConvEncoder, UpConv, encoder_embed_dim

DEPTH = 4
FEAT = 12


@pytest.fixture(scope="module")
def encoder():
    module = ConvEncoder(DEPTH)
    return module, module.init(jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3)))


@pytest.fixture(scope="module")
def decoder():
    module = ConvDecoder(DEPTH)
    return module, module.init(jax.random.PRNGKey(1), jnp.zeros((1, FEAT)))


@pytest.mark.parametrize("lead", [(1,), (1, 1), (2, 3)])
def test_conv_encoder__shapes_for_any_leading_axes(encoder, lead):
    module, params = encoder
    frames = jax.random.uniform(jax.random.PRNGKey(2), lead + (64, 64, 3), minval=-0.5, maxval=0.5)
    embed = module.apply(params, frames)
    # 64 -> 32 -> 16 -> 8 -> 4 spatially, 4 -> 8 -> 16 -> 32 channels: 4 * 4 * 32 = 512.
    assert encoder_embed_dim(DEPTH) == 4 * 4 * 8 * DEPTH == 512
    chex.assert_shape(embed, lead + (512,))
    assert embed.dtype == jnp.float32
    assert np.all(np.isfinite(embed))


def test_conv_encoder__channels_double_per_stride_2_stage(encoder):
    _, params = encoder
    p = params["params"]
    channels_in = 3
    for i in range(4):
        chex.assert_shape(p[f"conv{i}"]["kernel"], (4, 4, channels_in, DEPTH * 2**i))
        assert "bias" not in p[f"conv{i}"]  # the layer norm's bias replaces it
        chex.assert_shape(p[f"norm{i}"]["scale"], (DEPTH * 2**i,))
        channels_in = DEPTH * 2**i


def test_conv_encoder__leading_axes_are_independent_rows(encoder):
    module, params = encoder
    frames = jax.random.uniform(jax.random.PRNGKey(3), (2, 3, 64, 64, 3))
    batched = module.apply(params, frames)
    single = module.apply(params, frames[1, 2])
    np.testing.assert_allclose(batched[1, 2], single, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("lead", [(1,), (1, 1), (2, 3)])
def test_conv_decoder__outputs_64x64x3_for_any_leading_axes(decoder, lead):
    module, params = decoder
    feat = jax.random.normal(jax.random.PRNGKey(4), lead + (FEAT,))
    image = module.apply(params, feat)
    chex.assert_shape(image, lead + (64, 64, 3))
    assert image.dtype == jnp.float32
    assert np.all(np.isfinite(image))


def test_conv_decoder__mirrors_the_encoder(decoder):
    _, params = decoder
    p = params["params"]
    chex.assert_shape(p["proj"]["kernel"], (FEAT, 4 * 4 * 8 * DEPTH))
    # ConvTranspose kernels are [k, k, in, out]: 32 -> 16 -> 8 -> 4 -> 3 channels.
    chex.assert_shape(p["deconv3"]["kernel"], (4, 4, 8 * DEPTH, 4 * DEPTH))
    chex.assert_shape(p["deconv2"]["kernel"], (4, 4, 4 * DEPTH, 2 * DEPTH))
    chex.assert_shape(p["deconv1"]["kernel"], (4, 4, 2 * DEPTH, DEPTH))
    chex.assert_shape(p["deconv0"]["kernel"], (4, 4, DEPTH, 3))
    chex.assert_shape(p["deconv0"]["bias"], (3,))
    assert "norm0" not in p  # the output layer has no norm and no activation


def test_conv_decoder__rejects_sizes_not_divisible_by_the_stages():
    module = ConvDecoder(DEPTH, out_shape=(60, 64, 3))
    with pytest.raises(ValueError, match="divisible"):
        module.init(jax.random.PRNGKey(0), jnp.zeros((1, FEAT)))


@pytest.mark.parametrize("shape", [(1, 4, 4, 3), (2, 5, 6, 2)])
def test_up_conv__equals_flax_conv_transpose_with_the_same_kernel(shape):
    x = jax.random.normal(jax.random.PRNGKey(5), shape)
    reference = nn.ConvTranspose(4, (4, 4), strides=(2, 2), padding="SAME")
    params = reference.init(jax.random.PRNGKey(6), x)
    params = jax.tree.map(  # a non-zero bias too
        lambda p: p + jax.random.normal(jax.random.PRNGKey(7), p.shape), params
    )
    ours = UpConv(4)
    chex.assert_trees_all_equal_shapes(ours.init(jax.random.PRNGKey(8), x), params)
    expected = reference.apply(params, x)
    chex.assert_shape(expected, (shape[0], 2 * shape[1], 2 * shape[2], 4))
    np.testing.assert_allclose(ours.apply(params, x), expected, rtol=1e-5, atol=1e-5)
