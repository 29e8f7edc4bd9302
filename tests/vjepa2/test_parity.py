"""Flax V-JEPA 2 vs transformers' VJEPA2Model (and an independent NumPy reference).

Tiny random transformers models are saved in both layouts (transformers save_pretrained and the
official `.pt` layout, renamed and q/k/v-fused here, independently of the converter), converted,
and the Flax encoder/predictor must match within 1e-4 absolute in float32.

transformers decodes RoPE rows/columns with ``crop_size // patch_size`` from its config, not
from the input, so for non-square inputs (and for masked encoder input, which transformers does
not offer) we compare against `reference_encoder`, a float64 NumPy implementation of the official
formula written from /work/shared/reference/vjepa2.md.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest
import torch
import transformers

from hanoiworld_jax import vjepa2

torch.set_num_threads(1)

ATOL = 1e-4

# name -> (transformers kwargs). head_dims: A enc 24 (multiple of 6) / pred 16;
# B enc 20 (not a multiple of 6: 18 rotated + 2 left) / pred 12, MLP ratio 2.5;
# C enc 12, no qkv bias, 3x3 grid / pred 16 with one head.
PARITY_CONFIGS: dict[str, dict] = {
    "A": dict(
        hidden_size=48,
        num_attention_heads=2,
        num_hidden_layers=2,
        patch_size=4,
        crop_size=16,
        pred_hidden_size=32,
        pred_num_attention_heads=2,
        pred_num_hidden_layers=2,
        pred_num_mask_tokens=3,
    ),
    "B": dict(
        hidden_size=40,
        num_attention_heads=2,
        num_hidden_layers=2,
        patch_size=8,
        crop_size=32,
        mlp_ratio=2.5,
        pred_hidden_size=24,
        pred_num_attention_heads=2,
        pred_num_hidden_layers=1,
        pred_num_mask_tokens=2,
        pred_mlp_ratio=2.0,
    ),
    "C": dict(
        hidden_size=36,
        num_attention_heads=3,
        num_hidden_layers=1,
        patch_size=4,
        crop_size=12,
        qkv_bias=False,
        pred_hidden_size=16,
        pred_num_attention_heads=1,
        pred_num_hidden_layers=1,
        pred_num_mask_tokens=2,
    ),
}


def make_hf_model(kwargs: dict, seed: int) -> transformers.VJEPA2Model:
    """A tiny random VJEPA2Model with every parameter (norms, biases, mask tokens) randomised."""
    torch.manual_seed(seed)
    config = transformers.VJEPA2Config(frames_per_clip=4, tubelet_size=2, **kwargs)
    model = transformers.VJEPA2Model(config).eval()
    generator = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for name, param in model.named_parameters():
            noise = torch.randn(param.shape, generator=generator)
            if "norm" in name and name.endswith("weight"):
                param.copy_(1.0 + 0.1 * noise)
            elif "mask_tokens" in name:
                param.copy_(0.5 * noise)  # zero-initialised by default: make them matter
            else:
                param.copy_(0.1 * noise)
    return model


def hf_state_dict(model: transformers.VJEPA2Model) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def official_layout(hf: dict[str, np.ndarray]) -> tuple[dict, dict]:
    """Renames transformers keys to the official layout (test-side, independent of convert.py)."""
    encoder: dict[str, np.ndarray] = {}
    predictor: dict[str, np.ndarray] = {}
    for key, value in hf.items():
        parts = key.split(".")
        if key.startswith("encoder.embeddings.patch_embeddings.proj."):
            encoder[f"patch_embed.proj.{parts[-1]}"] = value
        elif key.startswith("encoder.layernorm."):
            encoder[f"norm.{parts[-1]}"] = value
        elif key.startswith("predictor.embeddings.predictor_embeddings."):
            predictor[f"predictor_embed.{parts[-1]}"] = value
        elif key == "predictor.embeddings.mask_tokens":
            for k in range(value.shape[0]):
                predictor[f"mask_tokens.{k}"] = value[k]
        elif key.startswith("predictor.layernorm."):
            predictor[f"predictor_norm.{parts[-1]}"] = value
        elif key.startswith("predictor.proj."):
            predictor[f"predictor_proj.{parts[-1]}"] = value
        elif parts[1] == "layer":
            block = ("blocks." if parts[0] == "encoder" else "predictor_blocks.") + parts[2]
            target = encoder if parts[0] == "encoder" else predictor
            rest = ".".join(parts[3:])
            if rest.startswith("attention.query."):
                leaf = parts[-1]
                prefix = f"{parts[0]}.layer.{parts[2]}.attention"
                target[f"{block}.attn.qkv.{leaf}"] = np.concatenate(
                    [hf[f"{prefix}.{w}.{leaf}"] for w in ("query", "key", "value")]
                )
            elif rest.startswith(("attention.key.", "attention.value.")):
                continue
            else:
                target[f"{block}.{rest.replace('attention.proj', 'attn.proj')}"] = value
        else:
            raise AssertionError(f"unmapped transformers key {key}")
    return encoder, predictor


def write_official_pt(path: Path, target: dict, predictor: dict, other: dict | None = None) -> None:
    """Writes the official checkpoint layout: DDP/wrapper prefixes and unused pos tables."""

    def wrap(sd: dict, extra: dict) -> dict:
        out = {
            f"module.backbone.{k}": torch.from_numpy(np.ascontiguousarray(v)) for k, v in sd.items()
        }
        out.update({f"module.backbone.{k}": torch.zeros(v) for k, v in extra.items()})
        return out

    width = target["norm.weight"].shape[0]
    pred_width = predictor["predictor_embed.weight"].shape[0]
    torch.save(
        {
            "encoder": wrap(other if other is not None else target, {"pos_embed": (1, 4, width)}),
            "target_encoder": wrap(target, {"pos_embed": (1, 4, width)}),
            "predictor": wrap(predictor, {"predictor_pos_embed": (1, 4, pred_width)}),
            "epoch": 3,
            "lr": 1e-4,
        },
        path,
    )


# -------------------------------------------------------------------------------------------
# Independent float64 NumPy reference of the official encoder.


def _np_layer_norm(x: np.ndarray, w: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * w + b


def _np_rotate(x: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """x [heads, N, s], pos [N]: frequencies tiled twice, adjacent-pair partners (the quirk)."""
    s = x.shape[-1]
    half = s // 2
    omega = 1.0 / 10000.0 ** (np.arange(half) / half)
    theta = pos[:, None] * omega
    theta = np.concatenate([theta, theta], axis=-1)  # channel e uses omega[e mod s/2]
    partner = np.empty_like(x)
    partner[..., 0::2] = -x[..., 1::2]
    partner[..., 1::2] = x[..., 0::2]
    return x * np.cos(theta) + partner * np.sin(theta)


def _np_rope(x: np.ndarray, ids: np.ndarray, grid_hw: tuple[int, int]) -> np.ndarray:
    gh, gw = grid_hw
    s = 2 * ((x.shape[-1] // 3) // 2)
    t, h, w = ids // (gh * gw), (ids % (gh * gw)) // gw, ids % gw
    parts = [_np_rotate(x[..., i * s : (i + 1) * s], p) for i, p in enumerate((t, h, w))]
    return np.concatenate(parts + [x[..., 3 * s :]], axis=-1)


def reference_encoder(
    sd: dict[str, np.ndarray],
    video: np.ndarray,
    heads: int,
    keep_ids: np.ndarray | None = None,
    eps: float = 1e-6,
) -> np.ndarray:
    """Official V-JEPA 2 encoder in float64 NumPy. video [T, H, W, C] (one sample)."""
    sd = {k: v.astype(np.float64) for k, v in sd.items()}
    weight = sd["patch_embed.proj.weight"]  # (D, C, kt, p, p)
    width, chans, kt, p, _ = weight.shape
    video = video.astype(np.float64)
    if video.shape[0] == 1:
        video = np.repeat(video, kt, axis=0)
    T, H, W, _ = video.shape
    gt, gh, gw = T // kt, H // p, W // p
    patches = video.reshape(gt, kt, gh, p, gw, p, chans).transpose(0, 2, 4, 6, 1, 3, 5)
    x = (
        patches.reshape(gt * gh * gw, -1) @ weight.reshape(width, -1).T
        + sd["patch_embed.proj.bias"]
    )
    ids = np.arange(x.shape[0]) if keep_ids is None else np.asarray(keep_ids)
    x = x[ids]
    hd = width // heads
    depth = len({k.split(".")[1] for k in sd if k.startswith("blocks.")})
    for i in range(depth):
        b = f"blocks.{i}."
        y = _np_layer_norm(x, sd[b + "norm1.weight"], sd[b + "norm1.bias"], eps)
        qkv = y @ sd[b + "attn.qkv.weight"].T + sd.get(b + "attn.qkv.bias", 0.0)
        q, k, v = (qkv[:, j * width : (j + 1) * width].reshape(-1, heads, hd) for j in range(3))
        q, k, v = (a.transpose(1, 0, 2) for a in (q, k, v))  # [heads, N, hd]
        q, k = _np_rope(q, ids, (gh, gw)), _np_rope(k, ids, (gh, gw))
        logits = q @ k.transpose(0, 2, 1) / np.sqrt(hd)
        attn = np.exp(logits - logits.max(-1, keepdims=True))
        attn /= attn.sum(-1, keepdims=True)
        out = (attn @ v).transpose(1, 0, 2).reshape(-1, width)
        x = x + out @ sd[b + "attn.proj.weight"].T + sd[b + "attn.proj.bias"]
        y = _np_layer_norm(x, sd[b + "norm2.weight"], sd[b + "norm2.bias"], eps)
        y = y @ sd[b + "mlp.fc1.weight"].T + sd[b + "mlp.fc1.bias"]
        y = 0.5 * y * (1.0 + _erf(y / np.sqrt(2.0)))
        x = x + y @ sd[b + "mlp.fc2.weight"].T + sd[b + "mlp.fc2.bias"]
    return _np_layer_norm(x, sd["norm.weight"], sd["norm.bias"], eps)


def _erf(x: np.ndarray) -> np.ndarray:
    return torch.special.erf(torch.from_numpy(x)).numpy()  # float64 erf


# -------------------------------------------------------------------------------------------
# Fixtures: one HF model per config, converted from both layouts.


@pytest.fixture(scope="module", params=sorted(PARITY_CONFIGS))
def converted(request, tmp_path_factory):
    name = request.param
    model = make_hf_model(PARITY_CONFIGS[name], seed=ord(name))
    root = tmp_path_factory.mktemp(f"parity_{name}")
    model.save_pretrained(root / "hf")
    hf = hf_state_dict(model)
    encoder_sd, predictor_sd = official_layout(hf)
    other = {k: v + 0.01 for k, v in encoder_sd.items()}  # the non-EMA "encoder" entry
    write_official_pt(root / "official.pt", encoder_sd, predictor_sd, other)
    # An official .pt carries no config: heads of non-release widths must be given.
    heads = dict(
        num_heads=model.config.num_attention_heads,
        pred_num_heads=model.config.pred_num_attention_heads,
    )
    bundles = {
        "hf": vjepa2.convert_checkpoint(root / "hf", root / "out_hf"),
        "official": vjepa2.convert_checkpoint(root / "official.pt", root / "out_official", **heads),
    }
    # One jitted apply per config, shared by both layouts' params: a compile per input shape
    # is far cheaper than eager op-by-op dispatch of new shapes.
    encoder, _, predictor, _ = vjepa2.load_with_predictor(root / "out_hf")
    return dict(
        name=name,
        model=model,
        root=root,
        encoder_sd=encoder_sd,
        configs=bundles,
        encode=jax.jit(encoder.apply),
        predict=jax.jit(predictor.apply, static_argnames=("grid", "mask_index")),
    )


def _video(rng: np.random.Generator, batch: int, frames: int, h: int, w: int) -> np.ndarray:
    return rng.standard_normal((batch, frames, h, w, 3)).astype(np.float32)


def _hf_tokens(model, video: np.ndarray, **kwargs):
    with torch.no_grad():
        pixel = torch.from_numpy(video).permute(0, 1, 4, 2, 3)  # (B, T, C, H, W)
        return model(pixel_values_videos=pixel, **kwargs)


@pytest.mark.parametrize("layout", ["hf", "official"])
@pytest.mark.parametrize("frames", [4, 1])
def test_encoder__matches_transformers(converted, layout, frames):
    model = converted["model"]
    crop = model.config.crop_size
    video = _video(np.random.default_rng(frames), 2, frames, crop, crop)
    expected = _hf_tokens(model, video, skip_predictor=True).last_hidden_state.numpy()
    _, params = vjepa2.load(converted["root"] / f"out_{layout}")
    got = np.asarray(converted["encode"]({"params": params}, video))
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=ATOL, rtol=0)


@pytest.mark.parametrize("layout", ["hf", "official"])
def test_predictor__matches_transformers_on_masked_input(converted, layout):
    model = converted["model"]
    crop, patch = model.config.crop_size, model.config.patch_size
    video = _video(np.random.default_rng(7), 2, 4, crop, crop)
    grid = (2, crop // patch, crop // patch)
    n = int(np.prod(grid))
    rng = np.random.default_rng(11)
    order = np.stack([rng.permutation(n) for _ in range(2)])
    n_context = n // 2
    context_ids, target_ids = order[:, :n_context], order[:, n_context:]
    out = _hf_tokens(
        model,
        video,
        context_mask=[torch.from_numpy(context_ids)],
        target_mask=[torch.from_numpy(target_ids)],
    )
    expected = out.predictor_output.last_hidden_state.numpy()

    _, params, _, pred_params = vjepa2.load_with_predictor(converted["root"] / f"out_{layout}")
    tokens = converted["encode"]({"params": params}, video)
    context = np.take_along_axis(np.asarray(tokens), context_ids[..., None], axis=1)
    # transformers' VJEPA2Model picks mask token 1 by default.
    got = converted["predict"](
        {"params": pred_params}, context, context_ids, target_ids, grid=grid, mask_index=1
    )
    assert got.shape == expected.shape == (2, n - n_context, model.config.hidden_size)
    np.testing.assert_allclose(np.asarray(got), expected, atol=ATOL, rtol=0)


def test_convert__official_layout_equals_hf_layout_and_selects_target_encoder(converted):
    root = converted["root"]
    _, from_hf = vjepa2.load(root / "out_hf")
    _, from_pt = vjepa2.load(root / "out_official")
    flat_hf = vjepa2.io.flatten_tree(from_hf)
    flat_pt = vjepa2.io.flatten_tree(from_pt)
    assert flat_hf.keys() == flat_pt.keys()
    for key in flat_hf:
        np.testing.assert_array_equal(flat_hf[key], flat_pt[key], err_msg=key)
    # checkpoint_key="encoder" picks the other (perturbed) entry.
    vjepa2.convert_checkpoint(
        root / "official.pt",
        root / "out_enc",
        checkpoint_key="encoder",
        num_heads=converted["model"].config.num_attention_heads,
        with_predictor=False,
    )
    _, from_encoder = vjepa2.load(root / "out_enc")
    np.testing.assert_allclose(
        vjepa2.io.flatten_tree(from_encoder)["norm/bias"], flat_pt["norm/bias"] + 0.01, atol=1e-6
    )


def test_encoder__matches_reference_formula_on_non_square_input(converted):
    # transformers would decode rows/cols with its config crop (square grid) and silently use
    # wrong positions here, so the official formula (NumPy reference) is the ground truth.
    model = converted["model"]
    patch = model.config.patch_size
    heads = model.config.num_attention_heads
    h, w = 2 * patch, 5 * patch
    video = _video(np.random.default_rng(3), 2, 2, h, w)
    _, params = vjepa2.load(converted["root"] / "out_official")
    got = np.asarray(converted["encode"]({"params": params}, video))
    assert got.shape == (2, 10, model.config.hidden_size)
    for b in range(2):
        expected = reference_encoder(converted["encoder_sd"], video[b], heads)
        np.testing.assert_allclose(got[b], expected, atol=ATOL, rtol=0)


def test_encoder__masked_input_keeps_true_positions(converted):
    model = converted["model"]
    patch = model.config.patch_size
    heads = model.config.num_attention_heads
    h, w = 3 * patch, 2 * patch
    video = _video(np.random.default_rng(5), 2, 4, h, w)
    n = 2 * 3 * 2
    rng = np.random.default_rng(9)
    keep = np.stack([np.sort(rng.choice(n, size=5, replace=False)) for _ in range(2)])
    keep[1] = keep[1][::-1]  # unsorted ids are fine too
    _, params = vjepa2.load(converted["root"] / "out_hf")
    got = np.asarray(converted["encode"]({"params": params}, video, keep_ids=keep))
    assert got.shape == (2, 5, model.config.hidden_size)
    for b in range(2):
        expected = reference_encoder(converted["encoder_sd"], video[b], heads, keep_ids=keep[b])
        np.testing.assert_allclose(got[b], expected, atol=ATOL, rtol=0)


def test_reference_encoder__matches_transformers_on_square_input(converted):
    # Validates the NumPy reference itself, so the two tests above compare against truth.
    model = converted["model"]
    crop = model.config.crop_size
    video = _video(np.random.default_rng(13), 1, 2, crop, crop)
    expected = _hf_tokens(model, video, skip_predictor=True).last_hidden_state.numpy()[0]
    got = reference_encoder(converted["encoder_sd"], video[0], model.config.num_attention_heads)
    np.testing.assert_allclose(got, expected, atol=ATOL, rtol=0)
