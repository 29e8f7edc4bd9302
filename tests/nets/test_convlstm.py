"""ConvLSTM dynamics and the conv policy: shapes, resets, the action reaching the outputs."""

from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.nets import convlstm


def test_dynamics__shapes_and_state_update():
    dyn = convlstm.ConvLSTMDynamics(channels=6, kernel=3, num_codes=9, head_units=8)
    state = convlstm.zero_state(2, (8, 8), 6)
    codes = jax.random.normal(jax.random.PRNGKey(0), (2, 8, 8, 4))
    action = jax.nn.one_hot(jnp.asarray([0, 3]), 5)
    params = dyn.init(jax.random.PRNGKey(1), state, codes, action)
    new_state, out = dyn.apply(params, state, codes, action)
    chex.assert_shape(out["code_logits"], (2, 8, 8, 9))
    chex.assert_shape(out["reward"], (2,))
    chex.assert_shape(out["term_logit"], (2,))
    assert len(new_state) == 2
    for c, h in new_state:
        chex.assert_shape((c, h), [(2, 8, 8, 6)] * 2)
        assert float(jnp.abs(h).sum()) > 0.0
    # The action reaches the next-code logits.
    _, other = dyn.apply(params, state, codes, jax.nn.one_hot(jnp.asarray([1, 1]), 5))
    assert not np.allclose(out["code_logits"], other["code_logits"])


def test_reset_state__zeroes_only_first_rows():
    state = tuple((jnp.ones((3, 2, 2, 4)), 2 * jnp.ones((3, 2, 2, 4))) for _ in range(2))
    reset = convlstm.reset_state(state, jnp.asarray([False, True, False]))
    for c, h in reset:
        np.testing.assert_array_equal(c[1], 0.0)
        np.testing.assert_array_equal(h[0], 2.0)


def test_policy__near_uniform_start_and_shapes():
    pol = convlstm.ConvPolicy(channels=8, kernel=3, stride=2, units=16, actions=5)
    codes, hidden = jnp.ones((4, 8, 8, 3)), jnp.ones((4, 8, 8, 6))
    params = pol.init(jax.random.PRNGKey(0), codes, hidden)
    logits, value = pol.apply(params, codes, hidden)
    chex.assert_shape(logits, (4, 5))
    chex.assert_shape(value, (4,))
    probs = jax.nn.softmax(logits)
    np.testing.assert_allclose(probs, 0.2, atol=0.01)
    np.testing.assert_array_equal(value, 0.0)


@pytest.mark.parametrize("kernel,stride,size", [(3, 1, 8), (5, 1, 8), (3, 2, 8), (4, 2, 9)])
def test_patch_conv__equals_flax_conv_same(kernel, stride, size):
    x = jax.random.normal(jax.random.PRNGKey(0), (2, size, size, 3))
    conv = nn.Conv(4, (kernel, kernel), (stride, stride), padding="SAME")
    params = conv.init(jax.random.PRNGKey(1), x)
    patch = convlstm.PatchConv(4, kernel, stride)
    np.testing.assert_allclose(patch.apply(params, x), conv.apply(params, x), atol=1e-5)
    # Same parameter tree: checkpoints and initialisers are interchangeable.
    chex.assert_trees_all_equal_shapes(patch.init(jax.random.PRNGKey(1), x), params)
