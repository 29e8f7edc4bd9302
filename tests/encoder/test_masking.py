"""Random patch masks and V-JEPA multi-block masks."""

from __future__ import annotations

import chex
import jax
import numpy as np
import pytest

from hanoiworld_jax.encoder import masking

# Jitted (shapes and specs static): one compile per shape instead of one per primitive.
random_patch_mask = jax.jit(masking.random_patch_mask, static_argnums=(1, 2, 3))
multiblock_mask = jax.jit(masking.multiblock_mask, static_argnums=(1, 2, 3))


def test_random_patch_mask__shapes_ratio_and_consistency():
    out = random_patch_mask(jax.random.key(0), 5, 64, 0.75)
    chex.assert_shape(out.keep_ids, (5, 16))
    chex.assert_shape(out.mask, (5, 64))
    mask = np.asarray(out.mask)
    keep = np.asarray(out.keep_ids)
    np.testing.assert_array_equal(mask.sum(axis=1), 48)
    for row in range(5):
        assert np.all(np.diff(keep[row]) > 0)  # sorted, unique
        np.testing.assert_array_equal(np.flatnonzero(~mask[row]), keep[row])
    assert len({tuple(r) for r in keep}) > 1  # samples get different masks


def test_random_patch_mask__same_key_same_mask():
    a = random_patch_mask(jax.random.key(7), 2, 16, 0.5)
    b = random_patch_mask(jax.random.key(7), 2, 16, 0.5)
    c = random_patch_mask(jax.random.key(8), 2, 16, 0.5)
    np.testing.assert_array_equal(a.mask, b.mask)
    assert not np.array_equal(a.mask, c.mask)


def test_random_patch_mask__batch_of_one():
    out = random_patch_mask(jax.random.key(0), 1, 64, 0.5)
    chex.assert_shape(out.keep_ids, (1, 32))


@pytest.mark.parametrize("ratio", [0.0, 1.0, 0.001, 0.999])
def test_num_masked_tokens__rejects_empty_or_full(ratio):
    with pytest.raises(ValueError, match="mask"):
        masking.num_masked_tokens(64, ratio)


def test_multiblock_target_count__hand_values_on_8x8():
    # short: area 0.15 * 64 = 9.6 -> 3x3 block, a = 9/64; 1 - (55/64)^8 = 0.7026 -> 45 tokens.
    assert masking.multiblock_target_count(masking.SHORT_RANGE, (1, 8, 8)) == 45
    # long: area 44.8 -> 7x7 block, a = 49/64; 1 - (15/64)^2 = 0.9451 -> 60 tokens.
    assert masking.multiblock_target_count(masking.LONG_RANGE, (1, 8, 8)) == 60
    assert masking.multiblock_target_count(masking.LONG_RANGE, (2, 8, 8)) == 120


@pytest.mark.parametrize("spec", [masking.SHORT_RANGE, masking.LONG_RANGE])
def test_multiblock_mask__disjoint_cover_with_fixed_counts(spec):
    grid = (1, 8, 8)
    out = multiblock_mask(jax.random.key(0), 4, grid, spec)
    count = masking.multiblock_target_count(spec, grid)
    chex.assert_shape(out.target_ids, (4, count))
    chex.assert_shape(out.context_ids, (4, 64 - count))
    for row in range(4):
        ids = np.concatenate([out.context_ids[row], out.target_ids[row]])
        np.testing.assert_array_equal(np.sort(ids), np.arange(64))
        assert np.all(np.diff(np.asarray(out.target_ids[row])) > 0)


def test_multiblock_mask__single_block_is_a_rectangle_tube():
    # One 4x4 block (area 0.25 of 8x8, aspect 1): the count equals the block, so the targets
    # are exactly one contiguous rectangle, repeated at both time steps.
    spec = masking.MultiBlockSpec(num_blocks=1, spatial_scale=(0.25, 0.25), aspect_ratio=(1, 1))
    out = multiblock_mask(jax.random.key(3), 3, (2, 8, 8), spec)
    chex.assert_shape(out.target_ids, (3, 32))
    for row in np.asarray(out.target_ids):
        t, rest = np.divmod(row, 64)
        r, c = np.divmod(rest, 8)
        for frame in (0, 1):
            rr, cc = r[t == frame], c[t == frame]
            assert len(rr) == 16
            assert rr.max() - rr.min() == 3 and cc.max() - cc.min() == 3
        np.testing.assert_array_equal(rest[t == 0], rest[t == 1])


def test_multiblock_spec__validates_fields():
    with pytest.raises(ValueError, match="spatial_scale"):
        masking.MultiBlockSpec(spatial_scale=(0.5, 1.2))
    with pytest.raises(ValueError, match="num_blocks"):
        masking.MultiBlockSpec(num_blocks=0)


def test_future_mask__context_is_the_earlier_tubelets_and_target_the_last():
    block = masking.future_mask(3, (2, 2, 3))
    np.testing.assert_array_equal(block.context_ids, np.tile(np.arange(6), (3, 1)))
    np.testing.assert_array_equal(block.target_ids, np.tile(np.arange(6, 12), (3, 1)))
    same = masking.sample_mask(jax.random.key(0), 3, (2, 2, 3), masking.FUTURE)
    np.testing.assert_array_equal(same.target_ids, block.target_ids)
    with pytest.raises(ValueError, match="two tubelets"):
        masking.future_mask(1, (1, 4, 4))
