"""Encoder-stage configs: validation names the field, derived parts, presets."""

from __future__ import annotations

import dataclasses

import pytest

from hanoiworld_jax.encoder import config as config_lib


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"mask_ratio": 1.0}, "mask_ratio"),
        ({"holdout_fraction": 0.0}, "holdout_fraction"),
        ({"batch_size": 0}, "batch_size"),
        ({"pooling": "max"}, "pooling"),
        ({"backbone_masks": ("wide",)}, "backbone_masks"),
        ({"frames": 10}, "frames"),
        ({"ema_tau": 1.0}, "ema_tau"),
        ({"clip_frames": 3}, "clip_frames"),
        ({"probe_random_encoders": 0}, "probe_random_encoders"),
        ({"backbone_masks": ("short", "future")}, "backbone_clip_frames"),
        ({"backbone_clip_frames": 0}, "backbone_clip_frames"),
    ],
)
def test_pretrain_config__rejects_bad_field_naming_it(changes, field):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(config_lib.PretrainConfig(), **changes)


def test_pretrain_config__unknown_backbone_lists_choices():
    with pytest.raises(ValueError, match="tiny"):
        config_lib.PretrainConfig(backbone="vit-huge-typo")


def test_pretrain_config__derived_parts_follow_fields():
    cfg = config_lib.PretrainConfig(mask_ratio=0.6, ema_tau=0.99, features=64, head_steps=30)
    assert cfg.head_train.mask_ratio == 0.6
    assert cfg.head_train.ema_tau == 0.99
    assert cfg.head_train.steps == 30
    assert cfg.head.features == 64 and cfg.head.hidden == 64
    assert cfg.backbone_train.mask_specs == (config_lib.SHORT_RANGE, config_lib.LONG_RANGE)


def test_head_config__embed_dim():
    assert config_lib.PretrainConfig().head.embed_dim() == 4 * 4 * 128
    assert config_lib.HeadConfig(pooling="mean").embed_dim() == 128
    head = config_lib.HeadConfig(pool_grid=(2, 4), features=16)
    assert config_lib.HeadConfig.from_dict(head.to_dict()) == head


def test_head_config__from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="colour"):
        config_lib.HeadConfig.from_dict({"colour": 1})


def test_presets__debug_is_small_and_default_is_the_paper_head():
    debug = config_lib.PRESETS["debug"]
    assert debug.backbone == "debug" and debug.backbone_steps <= 10 and debug.head_steps <= 10
    default = config_lib.PRESETS["default"]
    assert default.task == "highway-fast"
    assert (default.features, default.ema_tau) == (128, 0.996)
    assert default.head_train.loss_scales == config_lib.EncoderLossScales(1.0, 1.0, 0.1)
    assert default.head_objective == default.head_train.objective == "masked"  # the paper's


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (
            lambda: config_lib.PretrainConfig(head_objective="future"),
            "PretrainConfig.head_objective",
        ),
        (lambda: config_lib.HeadTrainConfig(objective="Next"), "HeadTrainConfig.objective"),
    ],
)
def test_head_objective__bad_value_names_the_field_and_the_choices(make, field):
    with pytest.raises(ValueError, match=rf"{field} must be one of \('masked', 'next'\)"):
        make()


def test_head_objective__next_reaches_the_head_stage():
    cfg = config_lib.PretrainConfig(head_objective="next")
    assert cfg.head_train.objective == "next"
    assert cfg.to_dict()["head_objective"] == "next"  # config.json records it
