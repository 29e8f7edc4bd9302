"""Conversion checks and bundle save/load: every mismatch and bad file gives a clear error."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from hanoiworld_jax import vjepa2
from hanoiworld_jax.vjepa2 import convert, io

from .test_parity import PARITY_CONFIGS, hf_state_dict, make_hf_model, official_layout

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[2]
HEADS = dict(num_heads=2, pred_num_heads=2)  # config "A" of the parity tests


@pytest.fixture(scope="module")
def hf_model():
    return make_hf_model(PARITY_CONFIGS["A"], seed=21)


@pytest.fixture(scope="module")
def state_dicts(hf_model):
    return official_layout(hf_state_dict(hf_model))


@pytest.fixture(scope="module")
def official_pt(tmp_path_factory, state_dicts):
    path = tmp_path_factory.mktemp("pt") / "vjepa2.pt"
    encoder, predictor = state_dicts

    def wrap(sd):
        return {f"module.backbone.{k}": torch.from_numpy(v.copy()) for k, v in sd.items()}

    torch.save({"target_encoder": wrap(encoder), "predictor": wrap(predictor), "epoch": 1}, path)
    return path


def _convert(encoder, predictor=None, **kwargs):
    return convert.convert_state_dicts(encoder, predictor, **{**HEADS, **kwargs})


# ------------------------------------------------------------------------- key/shape checks


def test_convert_state_dicts__fills_every_param(state_dicts):
    config, params, pred_params = _convert(*state_dicts)
    assert (config.width, config.depth, config.heads, config.patch_size) == (48, 2, 2, 4)
    assert (config.pred_width, config.pred_depth, config.pred_num_mask_tokens) == (32, 2, 3)
    assert io.check_param_tree(params, vjepa2.param_shapes(config)) == []
    assert io.check_param_tree(pred_params, vjepa2.predictor_param_shapes(config)) == []


def test_convert_state_dicts__missing_key_is_named(state_dicts):
    encoder = dict(state_dicts[0])
    del encoder["blocks.1.mlp.fc2.bias"]
    with pytest.raises(vjepa2.ConversionError, match=r"unfilled: \['blocks_1/mlp/fc2/bias'\]"):
        _convert(encoder)


def test_convert_state_dicts__extra_keys_are_named(state_dicts):
    encoder = dict(state_dicts[0])
    encoder["blocks.0.attn.q_norm.weight"] = np.ones(24, np.float32)
    encoder["registers"] = np.zeros((1, 4, 48), np.float32)
    with pytest.raises(vjepa2.ConversionError, match="unconsumed") as err:
        _convert(encoder)
    assert "blocks.0.attn.q_norm.weight" in str(err.value) and "registers" in str(err.value)


def test_convert_state_dicts__wrong_shape_is_named(state_dicts):
    encoder = dict(state_dicts[0])
    encoder["blocks.0.attn.proj.weight"] = np.zeros((48, 40), np.float32)
    with pytest.raises(vjepa2.ConversionError, match=r"blocks\.0\.attn\.proj\.weight.*\(40, 48\)"):
        _convert(encoder)


def test_convert_state_dicts__missing_block_and_patch_embed_are_named(state_dicts):
    encoder = {k: v for k, v in state_dicts[0].items() if not k.startswith("blocks.0.")}
    with pytest.raises(vjepa2.ConversionError, match=r"blocks \[0\] are missing"):
        _convert(encoder)
    encoder = {k: v for k, v in state_dicts[0].items() if not k.startswith("patch_embed")}
    with pytest.raises(vjepa2.ConversionError, match="patch_embed.proj.weight"):
        _convert(encoder)


def test_convert_state_dicts__unknown_width_requires_num_heads(state_dicts):
    with pytest.raises(vjepa2.ConversionError, match="num_heads="):
        convert.convert_state_dicts(state_dicts[0])
    with pytest.raises(vjepa2.ConversionError, match="does not divide"):
        convert.convert_state_dicts(state_dicts[0], num_heads=5)


def test_hf_to_official__incomplete_qkv_is_reported(hf_model):
    hf = hf_state_dict(hf_model)
    del hf["encoder.layer.0.attention.value.weight"]
    encoder, predictor = convert.hf_to_official(hf)
    with pytest.raises(vjepa2.ConversionError) as err:
        _convert(encoder, predictor)
    assert "encoder.layer.0.attention.query.weight" in str(err.value)
    assert "blocks_0/attn/qkv/kernel" in str(err.value)


# ---------------------------------------------------------------------------------- files


def test_convert_checkpoint__official_pt_strips_wrappers(official_pt, tmp_path):
    config = vjepa2.convert_checkpoint(official_pt, tmp_path / "out", **HEADS)
    meta = json.loads((tmp_path / "out" / "config.json").read_text())
    assert meta["has_predictor"] and meta["metadata"]["layout"] == "official"
    assert vjepa2.load_config(tmp_path / "out") == config


def test_convert_checkpoint__truncated_pt_gives_conversion_error(official_pt, tmp_path):
    data = official_pt.read_bytes()
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(vjepa2.ConversionError, match=r"truncated.*"):
        vjepa2.convert_checkpoint(bad, tmp_path / "out", **HEADS)
    assert not (tmp_path / "out").exists()


def test_convert_checkpoint__truncated_safetensors_gives_conversion_error(hf_model, tmp_path):
    hf_model.save_pretrained(tmp_path / "hf")
    file = tmp_path / "hf" / "model.safetensors"
    file.write_bytes(file.read_bytes()[:-100])
    with pytest.raises(vjepa2.ConversionError, match=r"model\.safetensors.*truncated"):
        vjepa2.convert_checkpoint(tmp_path / "hf", tmp_path / "out")


def test_convert_checkpoint__not_a_checkpoint(tmp_path):
    text = tmp_path / "notes.pt"
    text.write_text("hello, not a checkpoint")
    with pytest.raises(vjepa2.ConversionError, match="notes.pt"):
        vjepa2.convert_checkpoint(text, tmp_path / "out")
    listed = tmp_path / "list.pt"
    torch.save([torch.zeros(2)], listed)
    with pytest.raises(vjepa2.ConversionError, match="not a checkpoint dict"):
        vjepa2.convert_checkpoint(listed, tmp_path / "out")
    other = tmp_path / "other.pt"
    torch.save({"model": {"fc.weight": torch.zeros(2, 2)}}, other)
    with pytest.raises(vjepa2.ConversionError, match="not a V-JEPA 2 checkpoint"):
        vjepa2.convert_checkpoint(other, tmp_path / "out")
    with pytest.raises(vjepa2.ConversionError, match="does not exist"):
        vjepa2.convert_checkpoint(tmp_path / "missing.pt", tmp_path / "out")
    with pytest.raises(vjepa2.ConversionError, match="without model.safetensors"):
        vjepa2.convert_checkpoint(tmp_path, tmp_path / "out")


def test_convert_checkpoint__missing_checkpoint_key_lists_entries(official_pt, tmp_path):
    with pytest.raises(vjepa2.ConversionError, match=r"no top-level 'ema_encoder'.*predictor"):
        vjepa2.convert_checkpoint(official_pt, tmp_path / "out", checkpoint_key="ema_encoder")


def test_convert_checkpoint__single_safetensors_file_needs_heads(hf_model, tmp_path):
    hf_model.save_pretrained(tmp_path / "hf")
    single = tmp_path / "weights.safetensors"
    single.write_bytes((tmp_path / "hf" / "model.safetensors").read_bytes())
    with pytest.raises(vjepa2.ConversionError, match="num_heads"):
        vjepa2.convert_checkpoint(single, tmp_path / "out")
    vjepa2.convert_checkpoint(single, tmp_path / "out", **HEADS)
    vjepa2.convert_checkpoint(tmp_path / "hf", tmp_path / "out_dir")  # heads from config.json
    _, a = vjepa2.load(tmp_path / "out")
    _, b = vjepa2.load(tmp_path / "out_dir")
    flat_a, flat_b = io.flatten_tree(a), io.flatten_tree(b)
    assert flat_a.keys() == flat_b.keys()
    for key in flat_a:
        np.testing.assert_array_equal(flat_a[key], flat_b[key], err_msg=key)


def test_convert_main__prints_summary_and_reports_errors(official_pt, tmp_path, capsys):
    out = tmp_path / "out"
    # Width 48 is not a release width: the CLI body takes num_heads; the predictor's heads are
    # needed too, so convert the encoder-only case through convert_main.
    encoder_only = tmp_path / "enc.pt"
    obj = torch.load(official_pt, weights_only=True)
    torch.save({"target_encoder": obj["target_encoder"]}, encoder_only)
    assert vjepa2.convert_main(encoder_only, out, num_heads=2) == 0
    printed = capsys.readouterr().out
    assert "width=48 depth=2 heads=2" in printed and "predictor: no" in printed
    assert "encoder params:" in printed
    assert vjepa2.convert_main(tmp_path / "nope.pt", out) == 2
    assert "error:" in capsys.readouterr().err


# ---------------------------------------------------------------------------------- bundles


@pytest.fixture(scope="module")
def bundle(tmp_path_factory, state_dicts):
    config, params, pred_params = _convert(*state_dicts)
    path = tmp_path_factory.mktemp("bundle") / "b"
    vjepa2.save(path, config, params, pred_params)
    return path, config, params, pred_params


def test_save_load__round_trip_is_exact(bundle):
    path, config, params, pred_params = bundle
    module, loaded = vjepa2.load(path)
    assert module.config == config
    for key, value in io.flatten_tree(params).items():
        np.testing.assert_array_equal(io.flatten_tree(loaded)[key], value, err_msg=key)
    *_, predictor, loaded_pred = vjepa2.load_with_predictor(path)
    assert predictor.config == config
    for key, value in io.flatten_tree(pred_params).items():
        np.testing.assert_array_equal(io.flatten_tree(loaded_pred)[key], value, err_msg=key)


def test_save__replaces_bundle_refuses_other_dirs_and_checks_shapes(bundle, tmp_path):
    _, config, params, _ = bundle
    target = tmp_path / "b"
    vjepa2.save(target, config, params)
    vjepa2.save(target, config, params)  # replacing a bundle is fine
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]  # no temp dirs left behind
    with pytest.raises(vjepa2.BundleError, match="load_with_predictor|no predictor"):
        vjepa2.load_with_predictor(target)
    other = tmp_path / "mine"
    other.mkdir()
    (other / "precious.txt").write_text("keep")
    with pytest.raises(vjepa2.BundleError, match="refusing"):
        vjepa2.save(other, config, params)
    with pytest.raises(ValueError, match="norm/scale"):
        vjepa2.save(tmp_path / "c", config.replace(width=64), params)


def test_load__bad_bundles_give_clear_errors(bundle, tmp_path):
    path, config, params, _ = bundle
    with pytest.raises(vjepa2.BundleError, match="does not exist"):
        vjepa2.load(tmp_path / "absent")
    (tmp_path / "file.pt").write_bytes(b"x")
    with pytest.raises(vjepa2.BundleError, match="convert it first"):
        vjepa2.load(tmp_path / "file.pt")
    with pytest.raises(vjepa2.BundleError, match="no config.json"):
        vjepa2.load(tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text("{not json")
    with pytest.raises(vjepa2.BundleError, match="not valid JSON"):
        vjepa2.load(bad)
    (bad / "config.json").write_text(json.dumps({"format": "orbax"}))
    with pytest.raises(vjepa2.BundleError, match="format='orbax'"):
        vjepa2.load(bad)

    truncated = tmp_path / "truncated"
    vjepa2.save(truncated, config, params)
    data = (truncated / "encoder.msgpack").read_bytes()
    (truncated / "encoder.msgpack").write_bytes(data[: len(data) // 3])
    with pytest.raises(vjepa2.BundleError, match="truncated or corrupt"):
        vjepa2.load(truncated)

    flipped = tmp_path / "flipped"
    vjepa2.save(flipped, config, params)
    data = bytearray((flipped / "encoder.msgpack").read_bytes())
    data[-3] ^= 0x01  # inside the last float: msgpack alone would read another number
    (flipped / "encoder.msgpack").write_bytes(data)
    with pytest.raises(vjepa2.BundleError, match="encoder.msgpack fails its sha256 checksum"):
        vjepa2.load(flipped)

    mismatched = tmp_path / "mismatched"
    vjepa2.save(mismatched, config, params)
    meta = json.loads((mismatched / "config.json").read_text())
    meta["config"]["depth"] = 3
    (mismatched / "config.json").write_text(json.dumps(meta))
    with pytest.raises(vjepa2.BundleError, match="blocks_2"):
        vjepa2.load(mismatched)


# ----------------------------------------------------------------------------------- script


def test_make_random_checkpoint_script__writes_convertible_official_pt(tmp_path):
    spec = importlib.util.spec_from_file_location(
        "make_random_vitl_checkpoint", REPO / "experiments" / "make_random_vitl_checkpoint.py"
    )
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    small = vjepa2.VJEPA2Config(
        width=32, depth=2, heads=2, patch_size=8, pred_width=16, pred_depth=1, pred_heads=2
    )
    src = script.write_random_checkpoint(small, tmp_path / "random.pt", seed=0)
    config = vjepa2.convert_checkpoint(src, tmp_path / "out", num_heads=2, pred_num_heads=2)
    assert config == small
    meta = json.loads((tmp_path / "out" / "config.json").read_text())
    assert meta["metadata"]["dropped_keys"]  # the script writes the unused pos_embed too
