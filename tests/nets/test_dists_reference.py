"""The distrax distributions give the numbers of the hand-written ones they replaced.

``data/dists_reference.npz`` was written by ``data/make_dists_reference.py`` at commit 4c343e5,
before distrax. On the same seeded batch and keys the current code must give the same samples
(exactly: one uniform per categorical, so the same key draws the same classes) and the same
log-probabilities, entropies, KL terms and gradients (to float32 rounding).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.agents.config import ActionSpec
from hanoiworld_jax.losses import world_model as wm_losses
from hanoiworld_jax.nets import dists

DATA = Path(__file__).with_name("data")
ATOL = RTOL = 1e-6
# Through the RSSM's scans and their gradients float32 rounding adds up: the old code itself,
# compiled under the tests' XLA flags (conftest.py) instead of the defaults the reference was
# written with, differs from it by up to 4e-6 (gradients of size ~4).
RSSM_ATOL = RSSM_RTOL = 1e-5


def _load_maker():
    spec = importlib.util.spec_from_file_location(
        "make_dists_reference", DATA / "make_dists_reference.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


maker = _load_maker()


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(DATA / "dists_reference.npz") as data:
        return {name: data[name] for name in data.files}


def _assert_close(
    new: dict,
    reference: dict,
    exact: tuple[str, ...] = (),
    atol: float = ATOL,
    rtol: float = RTOL,
) -> None:
    for name, value in new.items():
        value = np.asarray(value)
        assert value.shape == reference[name].shape, name
        assert value.dtype == reference[name].dtype, name
        if name in exact:
            np.testing.assert_array_equal(value, reference[name], err_msg=name)
        else:
            np.testing.assert_allclose(value, reference[name], atol=atol, rtol=rtol, err_msg=name)


def _latents(reference):
    x = maker.inputs()
    post_logits, prior_logits = jnp.asarray(x["post_logits"]), jnp.asarray(x["prior_logits"])
    uniform = jnp.asarray(reference["latent_uniform"])
    return x, post_logits, prior_logits, uniform


def test_dists_reference__latent_samples_are_bit_identical(reference):
    _, post_logits, _, uniform = _latents(reference)
    key = maker.keys()["latent"]
    np.testing.assert_array_equal(jax.random.uniform(key, uniform.shape), uniform)
    post = dists.unimix_log_probs(post_logits, maker.UNIMIX)
    index = dists.Categorical(logits=post, dtype=jnp.int32).sample_from_uniform(uniform)
    np.testing.assert_array_equal(index, reference["latent_index"])
    # distrax's sample(seed=...) draws the same uniforms: the same classes from the same key.
    from_key = dists.Categorical(logits=post, dtype=jnp.int32).sample(seed=key)
    np.testing.assert_array_equal(from_key, reference["latent_index_from_key"])
    onehot = dists.OneHotCategorical(logits=post).sample(seed=key)
    np.testing.assert_array_equal(onehot, jax.nn.one_hot(reference["latent_index_from_key"], 32))


def test_dists_reference__latent_straight_through_values_and_gradients(reference):
    x, post_logits, _, uniform = _latents(reference)
    weights = jnp.asarray(x["latent_weights"])

    def sample(post_logits):
        log_probs = dists.unimix_log_probs(post_logits, maker.UNIMIX)
        return dists.StraightThroughOneHotCategorical(logits=log_probs).sample_from_uniform(uniform)

    onehot = sample(post_logits)
    # Forward: exactly the one-hot of the reference classes (the old onehot + p - p was within
    # one rounding of it; distrax's onehot + (p - p) is exact).
    np.testing.assert_array_equal(onehot, jax.nn.one_hot(reference["latent_index"], 32))
    _assert_close({"latent_straight_through": onehot}, reference)
    grad = jax.grad(lambda logits: jnp.sum(sample(logits) * weights))(post_logits)
    _assert_close({"latent_straight_through_grad": grad}, reference)


def test_dists_reference__straight_through_sample_from_key_equals_from_uniform(reference):
    """distrax's straight_through_wrapper (sample(seed)) and sample_from_uniform agree."""
    x, post_logits, _, _ = _latents(reference)
    key = maker.keys()["latent"]
    weights = jnp.asarray(x["latent_weights"])

    def objective(post_logits, from_key: bool):
        log_probs = dists.unimix_log_probs(post_logits, maker.UNIMIX)
        dist = dists.StraightThroughOneHotCategorical(logits=log_probs)
        if from_key:
            onehot = dist.sample(seed=key)
        else:
            onehot = dist.sample_from_uniform(jax.random.uniform(key, post_logits.shape[:-1]))
        return jnp.sum(onehot * weights), onehot

    (_, from_key), grad_key = jax.value_and_grad(objective, has_aux=True)(post_logits, True)
    (_, from_uniform), grad_uniform = jax.value_and_grad(objective, has_aux=True)(
        post_logits, False
    )
    np.testing.assert_array_equal(from_key, from_uniform)
    np.testing.assert_allclose(grad_key, grad_uniform, atol=ATOL, rtol=RTOL)


def test_dists_reference__latent_log_probs_entropy_and_kl(reference):
    _, post_logits, prior_logits, _ = _latents(reference)

    def latent(logits):
        return dists.unimix_log_probs(logits, maker.UNIMIX)

    post, prior = latent(post_logits), latent(prior_logits)

    def kl_objective(post_logits, prior_logits):
        return jnp.sum(wm_losses.kl_divergence(latent(post_logits), latent(prior_logits)))

    kl_grad_post, kl_grad_prior = jax.grad(kl_objective, argnums=(0, 1))(post_logits, prior_logits)
    entropy_grad = jax.grad(lambda logits: jnp.sum(dists.categorical_entropy(latent(logits))))(
        post_logits
    )
    _assert_close(
        {
            "latent_post_log_probs": post,
            "latent_prior_log_probs": prior,
            "latent_entropy": dists.categorical_entropy(post),
            "latent_entropy_grad": entropy_grad,
            "latent_kl": dists.categorical_kl(post, prior),
            "latent_kl_loss": wm_losses.kl_divergence(post, prior),
            "latent_dyn_loss": wm_losses.dynamics_loss(post, prior, 1.0),
            "latent_rep_loss": wm_losses.representation_loss(post, prior, 1.0),
            "latent_kl_grad_post": kl_grad_post,
            "latent_kl_grad_prior": kl_grad_prior,
        },
        reference,
    )
    # The distribution's own log_prob of a one-hot sample is the log-probability of its class.
    onehot = jax.nn.one_hot(reference["latent_index"], 32)
    expected = np.take_along_axis(
        reference["latent_post_log_probs"], reference["latent_index"][..., None], -1
    )[..., 0]
    np.testing.assert_allclose(
        dists.OneHotCategorical(logits=post).log_prob(onehot), expected, atol=ATOL, rtol=RTOL
    )


@pytest.mark.parametrize(
    ("tag", "raw_name", "spec"),
    [
        ("actor", "actor_raw", ActionSpec(discrete=True, size=maker.ACTIONS)),
        ("normal", "normal_raw", ActionSpec(discrete=False, size=maker.NORMAL_DIMS)),
    ],
)
def test_dists_reference__policy_samples_log_probs_entropies_and_gradients(
    reference, tag, raw_name, spec
):
    new = maker.policy_reference(maker.inputs()[raw_name], maker.keys()[tag], spec, tag)
    exact = tuple(f"{tag}_{name}" for name in ("vector", "sample", "mode_vector", "mode_sample"))
    _assert_close(new, reference, exact=exact)


def test_dists_reference__rssm_observe_imagine_and_gradients(reference):
    new = maker.rssm_reference(maker.inputs(), maker.keys())
    assert set(new) == {name for name in reference if name.startswith("rssm_")}
    for name in ("rssm_post_stoch", "rssm_imagined_stoch"):
        # The same classes everywhere: the one-hots agree up to the old forward's rounding.
        np.testing.assert_array_equal(
            np.argmax(new[name], -1), np.argmax(reference[name], -1), err_msg=name
        )
    _assert_close(new, reference, exact=("rssm_imagined_actions",), atol=RSSM_ATOL, rtol=RSSM_RTOL)
