"""The head stage's losses: user L_encoder terms (extra, replacement, errors) and the "next"
objective's target."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.encoder.config import DEBUG_BACKBONE, HeadConfig, HeadTrainConfig
from hanoiworld_jax.encoder.embed import preprocess_frames
from hanoiworld_jax.encoder.masking import random_patch_mask
from hanoiworld_jax.encoder.steps import head_loss, make_head_step, scatter_tokens
from hanoiworld_jax.losses import LossTerm
from hanoiworld_jax.losses.jepa import EncoderLossInputs, EncoderLossScales, variance_loss
from hanoiworld_jax.nets.jepa_head import JEPAHead, init_teacher, teacher_tokens
from hanoiworld_jax.vjepa2.model import VisionTransformer

HEAD = HeadConfig(features=8, hidden=8, pool_grid=(2, 2))
GRID = (8, 8)
L2_SCALE = 0.3


def prediction_l2(x: EncoderLossInputs) -> jax.Array:
    """Per-frame mean squared prediction: [B]."""
    return jnp.mean(x.prediction**2, axis=(1, 2))


@functools.lru_cache(maxsize=1)
def _setup():
    key_tokens, key_mask, key_init = jax.random.split(jax.random.key(0), 3)
    tokens = jax.random.normal(key_tokens, (4, 64, 16))
    patch_mask = random_patch_mask(key_mask, 4, 64, 0.5)
    visible = jnp.take_along_axis(tokens, patch_mask.keep_ids[..., None], axis=1)
    params = jax.jit(JEPAHead(8, 8).init, static_argnums=3)(
        key_init, tokens, patch_mask.mask, GRID
    )["params"]
    return params, init_teacher(params), tokens, visible, patch_mask


def _grads(losses):
    params, teacher, tokens, visible, patch_mask = _setup()

    @jax.jit
    def run(params):
        return jax.grad(head_loss, has_aux=True)(
            params, teacher, tokens, visible, patch_mask, GRID, HEAD, EncoderLossScales(), losses
        )

    return run(params)


def test_head_loss__extra_term_is_logged_summed_with_its_scale_and_changes_the_gradient():
    grads, metrics = _grads(None)
    ext_grads, ext = _grads({"l2": LossTerm(prediction_l2, L2_SCALE)})
    params, _, tokens, visible, patch_mask = _setup()
    student_in = scatter_tokens(visible, patch_mask.keep_ids, 64)
    prediction = JEPAHead(8, 8).apply({"params": params}, student_in, patch_mask.mask, GRID)
    np.testing.assert_allclose(ext["loss/l2"], np.mean(np.asarray(prediction) ** 2), rtol=1e-5)
    for name in ("align", "var", "cov"):
        np.testing.assert_allclose(ext[f"loss/{name}"], metrics[f"loss/{name}"], rtol=1e-6)
    expected = metrics["loss/total"] + L2_SCALE * ext["loss/l2"]
    np.testing.assert_allclose(ext["loss/total"], expected, rtol=1e-6)
    diff = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), ext_grads, grads)
    assert max(jax.tree.leaves(diff["spatial_predictor"])) > 1e-6


def test_head_loss__replacing_a_builtin_takes_its_place():
    _, metrics = _grads(None)
    _, ext = _grads({"cov": LossTerm(lambda x: jnp.zeros(()), 1.0, replace=True)})
    assert float(ext["loss/cov"]) == 0.0
    expected = metrics["loss/total"] - 0.1 * metrics["loss/cov"]
    np.testing.assert_allclose(ext["loss/total"], expected, rtol=1e-6)


def test_head_loss__term_with_the_wrong_shape_fails_naming_it():
    with pytest.raises(ValueError, match=r"encoder-head loss 'tok' returned shape \[4, 64\]"):
        _grads({"tok": LossTerm(lambda x: jnp.mean(x.prediction, -1), 1.0)})


def test_make_head_step__runs_user_terms_and_logs_them():
    init, step = make_head_step(
        DEBUG_BACKBONE,
        HEAD,
        HeadTrainConfig(steps=2, batch_size=2),
        64,
        losses={"l2": LossTerm(prediction_l2, L2_SCALE)},
    )
    key_backbone, key_head = jax.random.split(jax.random.key(0))
    # Jitted: op-by-op initialisation of even a one-block ViT costs seconds on CPU.
    init_backbone = jax.jit(VisionTransformer(DEBUG_BACKBONE).init)
    backbone = init_backbone(key_backbone, jnp.zeros((1, 1, 64, 64, 3)))
    frames = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    state, metrics = jax.jit(step)(init(key_head), backbone["params"], frames, jax.random.key(1))
    assert int(state.step) == 1
    assert np.isfinite(float(metrics["loss/l2"])) and float(metrics["loss/l2"]) > 0.0
    assert {"loss/align", "loss/var", "loss/cov", "loss/total"} <= set(metrics)


@pytest.mark.parametrize(
    "losses, match",
    [
        ({"align": LossTerm(prediction_l2, 1.0)}, r"encoder-head loss 'align'.*replace=True"),
        ({"total": LossTerm(prediction_l2, 1.0)}, r"'total'.*loss/total"),
        ({"l2": prediction_l2}, r"'l2'.*must be a LossTerm\(fn, scale\)"),
        ({"l2": LossTerm(prediction_l2, 1.0, replace=True)}, r"'l2'.*no built-in"),
    ],
)
def test_make_head_step__bad_terms_are_errors_at_build_time(losses, match):
    with pytest.raises(ValueError, match=match):
        make_head_step(DEBUG_BACKBONE, HEAD, HeadTrainConfig(steps=2), 64, losses=losses)


def test_make_head_step__next_objective_targets_the_teachers_tokens_of_the_next_frame():
    train = HeadTrainConfig(steps=2, batch_size=2, objective="next")
    init, step = make_head_step(DEBUG_BACKBONE, HEAD, train, 64)
    key_backbone, key_head = jax.random.split(jax.random.key(0))
    backbone = VisionTransformer(DEBUG_BACKBONE)
    backbone_params = jax.jit(backbone.init)(key_backbone, jnp.zeros((1, 1, 64, 64, 3)))["params"]
    rng = np.random.default_rng(0)
    now, following = rng.integers(0, 256, (2, 2, 64, 64, 3), dtype=np.uint8)
    state = init(key_head)
    _, metrics = jax.jit(step)(state, backbone_params, (now, following), jax.random.key(1))

    @jax.jit
    def by_hand(params, teacher):
        def tokens(frames):
            return backbone.apply({"params": backbone_params}, preprocess_frames(frames, 64))

        # The student's prediction is the agent's embedding path on o_t: no mask token.
        prediction = HEAD.module().apply({"params": params}, tokens(now), GRID, method="embed")
        prediction = prediction.reshape(2, 64, -1)
        l1 = [
            jnp.mean(jnp.abs(prediction - teacher_tokens(teacher, tokens(x), HEAD.features)))
            for x in (following, now)
        ]
        return l1, variance_loss(prediction)

    (l1_next, l1_same), var = by_hand(state.params, state.teacher)
    np.testing.assert_allclose(metrics["loss/align"], l1_next, rtol=1e-5)
    assert abs(float(l1_next) - float(l1_same)) > 1e-3  # o_t's own tokens would not match
    np.testing.assert_allclose(metrics["loss/var"], var, rtol=1e-5)
    with pytest.raises(ValueError, match=r"'next' steps take a pair \(frames_t, frames_t\+1\)"):
        step(state, backbone_params, now, jax.random.key(1))
    _, masked_step = make_head_step(DEBUG_BACKBONE, HEAD, HeadTrainConfig(steps=2), 64)
    with pytest.raises(ValueError, match="'masked' steps take one array"):
        masked_step(state, backbone_params, (now, following), jax.random.key(1))
