"""The registries' extension point on hand values: order, replacement scales, resolution."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.losses import actor_critic as ac
from hanoiworld_jax.losses import extend, jepa
from hanoiworld_jax.losses import world_model as wm
from hanoiworld_jax.nets import dists


def _const(value):
    return lambda *args: jnp.full((1, 2), value)


def test_extend_registry__replacement_keeps_its_place_extras_follow_with_their_scales():
    losses = {"a": _const(1.0), "b": _const(2.0)}
    scales = {"a": 1.0, "b": 0.5}
    terms = extend.resolve_loss_terms(
        {"c": extend.LossTerm(abs, 3.0), "a": extend.LossTerm(abs, 2.0, True)},
        registry="test",
        argument="terms",
        builtin=["a", "b"],
    )
    fns, weights = extend.extend_registry(
        losses, scales, terms, lambda name, term: _const(10.0 if name == "a" else 4.0)
    )
    assert list(fns) == ["a", "b", "c"]
    assert weights == {"a": 2.0, "b": 0.5, "c": 3.0}  # the replacement's scale replaces a's
    assert float(fns["a"]()[0, 0]) == 10.0
    assert scales == {"a": 1.0, "b": 0.5}  # inputs untouched


def test_world_model_loss__extended_registry_hand_values():
    bins = dists.symlog_bins(5, limit=2.0)
    registry = wm.make_world_model_losses(bins=bins, free_bits=1.0)
    log_probs = jnp.log(jnp.full((1, 2, 1, 2), 0.5))
    outputs = {
        "decoded": jnp.zeros((1, 2, 1)),
        "reward_logits": jnp.zeros((1, 2, 5)),
        "cont_logit": jnp.zeros((1, 2)),
        "post_log_probs": log_probs,
        "prior_log_probs": log_probs,
        "prior_reward_logits": jnp.zeros((1, 2, 5)),
        "prior_cont_logit": jnp.zeros((1, 2)),
    }
    targets = {"obs": jnp.zeros((1, 2, 1)), "reward": jnp.zeros((1, 2)), "cont": jnp.ones((1, 2))}
    base_total, base = wm.world_model_loss(registry, wm.WorldModelLossScales(), outputs, targets)
    terms = (
        ("extra", extend.LossTerm(lambda x: None, 0.25)),
        ("decoder", extend.LossTerm(lambda x: None, 3.0, replace=True)),
    )
    values = {"extra": jnp.array([[2.0, 6.0]]), "decoder": jnp.array([[1.0, 1.0]])}
    fns, weights = extend.extend_registry(
        registry, wm.WorldModelLossScales(), terms, lambda name, term: lambda o, t: values[name]
    )
    total, metrics = wm.world_model_loss(fns, weights, outputs, targets)
    assert float(metrics["loss/extra"]) == pytest.approx(4.0)
    assert float(metrics["loss/decoder"]) == pytest.approx(1.0)
    # The built-in decoder term was 0 here (zero prediction of a zero target).
    assert float(base["loss/decoder"]) == pytest.approx(0.0)
    expected = np.asarray(base_total) + 3.0 * 1.0 + 0.25 * np.array([[2.0, 6.0]])
    np.testing.assert_allclose(total, expected, rtol=1e-6)
    np.testing.assert_allclose(metrics["loss/model"], expected.mean(), rtol=1e-6)


def test_world_model_loss__mapping_scales_must_match_the_registry():
    registry = wm.make_world_model_losses(bins=dists.symlog_bins(5), free_bits=1.0)
    with pytest.raises(ValueError, match="add a scale for every registered loss"):
        wm.world_model_loss(registry, {"decoder": 1.0}, {}, {})


def test_actor_critic_loss__mapping_scales_weight_extra_terms():
    losses = {"actor": lambda x: jnp.full((2, 3), 1.0), "aux": lambda x: jnp.full((2, 3), 4.0)}
    total, metrics = ac.actor_critic_loss(losses, {"actor": 1.0, "aux": 0.5}, {})
    assert float(total) == pytest.approx(3.0)
    assert float(metrics["loss/aux"]) == pytest.approx(4.0)


def test_encoder_loss__extended_registry_hand_values():
    prediction = jnp.array([[[1.0, 2.0], [3.0, 6.0], [5.0, 10.0]]])
    mask = jnp.array([[True, False, False]])
    target = jnp.zeros_like(prediction)
    base, base_metrics = jepa.encoder_loss(prediction, target, mask)
    registry = dict(jepa.ENCODER_LOSSES, extra=lambda p, t, m: jnp.float32(2.0))
    weights = {"align": 1.0, "var": 1.0, "cov": 0.1, "extra": 0.5}
    total, metrics = jepa.encoder_loss(prediction, target, mask, weights, registry)
    assert float(total) == pytest.approx(float(base) + 1.0)
    assert float(metrics["loss/extra"]) == 2.0
    assert float(metrics["loss/total"]) == pytest.approx(float(total))
    with pytest.raises(ValueError, match="every registered loss needs a scale"):
        jepa.encoder_loss(prediction, target, mask, jepa.EncoderLossScales(), registry)


def test_resolve_loss_terms__none_and_empty_are_no_terms():
    for terms in (None, {}, ()):
        assert extend.resolve_loss_terms(terms, registry="r", argument="a", builtin=["x"]) == ()


def test_resolve_loss_terms__duplicate_pairs_are_an_error():
    term = extend.LossTerm(abs, 1.0)
    with pytest.raises(ValueError, match="given twice"):
        extend.resolve_loss_terms(
            (("a", term), ("a", term)), registry="r", argument="a", builtin=[]
        )


def test_check_term_output__names_the_term_and_the_wanted_shape():
    with pytest.raises(ValueError, match=r"r loss 'x' returned shape \[3\]; it must return \[\]"):
        extend.check_term_output("r", "x", jnp.zeros(3), [()])
