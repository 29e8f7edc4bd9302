"""VQ-VAE pieces: quantisation (hand values, straight-through), EMA codebook, shapes."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from hanoiworld_jax.nets import vqvae

EMBEDDING = jnp.asarray([[0.0, 0.0], [1.0, 1.0], [3.0, 0.0]])
LATENTS = jnp.asarray([[0.1, 0.2], [2.9, 0.1], [0.9, 1.2], [0.2, -0.1]])


def test_quantize__nearest_codes_commitment_and_straight_through():
    quantized, indices, commitment = vqvae.quantize(EMBEDDING, LATENTS)
    np.testing.assert_array_equal(indices, [0, 2, 1, 0])
    np.testing.assert_allclose(quantized, EMBEDDING[jnp.asarray([0, 2, 1, 0])], atol=1e-6)
    # mean over 4 latents x 2 dims of (z - e)^2
    sq = [0.01 + 0.04, 0.01 + 0.01, 0.01 + 0.04, 0.04 + 0.01]
    np.testing.assert_allclose(commitment, sum(sq) / 8, rtol=1e-5)
    weights = jnp.arange(8.0).reshape(4, 2)
    grad = jax.grad(lambda z: jnp.sum(vqvae.quantize(EMBEDDING, z)[0] * weights))(LATENTS)
    np.testing.assert_allclose(grad, weights)  # the estimator passes gradients straight through
    grad_e = jax.grad(lambda e: jnp.sum(vqvae.quantize(e, LATENTS)[0]))(EMBEDDING)
    np.testing.assert_array_equal(grad_e, 0.0)  # the codebook learns by EMA only


def test_ema_update__hand_values():
    codebook = vqvae.Codebook(EMBEDDING, jnp.ones(3), EMBEDDING)
    indices = jnp.asarray([0, 2, 1, 0])
    new = vqvae.ema_update(codebook, LATENTS, indices, decay=0.5, eps=0.0)
    np.testing.assert_allclose(new.cluster_size, [0.5 + 1.0, 0.5 + 0.5, 0.5 + 0.5])
    sums = np.asarray([[0.3, 0.1], [0.9, 1.2], [2.9, 0.1]])
    np.testing.assert_allclose(new.embed_sum, 0.5 * np.asarray(EMBEDDING) + 0.5 * sums, rtol=1e-6)
    # eps = 0: no smoothing, e_k = m_k / n_k
    np.testing.assert_allclose(
        new.embedding, new.embed_sum / np.asarray(new.cluster_size)[:, None], rtol=1e-6
    )
    # Unused code (decay towards 0 count) keeps a finite vector thanks to the smoothing.
    unused = vqvae.ema_update(codebook, LATENTS, jnp.zeros(4, jnp.int32), decay=0.5)
    assert np.all(np.isfinite(unused.embedding))


def test_ema_update__moves_codes_to_their_cluster_means():
    key = jax.random.PRNGKey(0)
    centres = jnp.asarray([[-2.0, 0.0], [2.0, 0.0]])
    points = centres[jnp.arange(200) % 2] + 0.1 * jax.random.normal(key, (200, 2))
    codebook = vqvae.Codebook(jnp.asarray([[-1.0, 0.5], [1.0, -0.5]]), jnp.ones(2), jnp.zeros(2))
    codebook = codebook.replace(embed_sum=codebook.embedding)
    for _ in range(200):
        _, idx, _ = vqvae.quantize(codebook.embedding, points)
        codebook = vqvae.ema_update(codebook, points, idx, decay=0.9)
    np.testing.assert_allclose(codebook.embedding, centres, atol=0.05)


def test_perplexity__one_code_and_uniform():
    np.testing.assert_allclose(vqvae.perplexity(jnp.zeros(8, jnp.int32), 4), 1.0, rtol=1e-5)
    np.testing.assert_allclose(vqvae.perplexity(jnp.arange(8) % 4, 4), 4.0, rtol=1e-5)


def test_encoder_decoder__shapes_with_leading_axes():
    frames = jnp.zeros((2, 3, 64, 64, 3))
    enc = vqvae.VQEncoder(depth=4, code_dim=5)
    params = enc.init(jax.random.PRNGKey(0), frames)
    latents = enc.apply(params, frames)
    chex.assert_shape(latents, (2, 3, 8, 8, 5))
    dec = vqvae.VQDecoder(depth=4)
    dparams = dec.init(jax.random.PRNGKey(1), latents)
    chex.assert_shape(dec.apply(dparams, latents), (2, 3, 64, 64, 3))
    codebook = vqvae.init_codebook(jax.random.PRNGKey(2), 7, 5)
    chex.assert_shape(codebook.embedding, (7, 5))
    chex.assert_shape(vqvae.nearest_code(codebook.embedding, latents), (2, 3, 8, 8))
