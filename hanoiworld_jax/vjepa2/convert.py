"""Convert V-JEPA 2 checkpoints (official `.pt` or transformers) into Flax bundles (host code).

torch, safetensors and transformers come from the `convert` extra and are imported lazily
inside the reading functions only; the mapping itself works on ``dict[str, np.ndarray]``.

Pipeline: read the source into state dicts -> rename transformers keys to the official layout
(fusing q/k/v) -> strip the ``module.``/``backbone.`` wrappers and drop unused absolute
position tables -> infer the config from tensor shapes -> map every tensor onto the Flax tree
(transposing kernels) -> check that every source tensor was consumed and every Flax parameter
filled with the right shape -> save the bundle (`hanoiworld_jax.vjepa2.io.save`).

Attention heads cannot be read from shapes. They come, in order of precedence, from the
`num_heads` / `pred_num_heads` arguments, a transformers ``config.json``, the release table
(encoder width 1024 -> 16, 1280 -> 16, 1408 -> 22; predictor width 384 -> 12), else the
conversion fails asking for the argument.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hanoiworld_jax.vjepa2.configs import CONFIGS, VJEPA2Config
from hanoiworld_jax.vjepa2.io import flatten_tree, save
from hanoiworld_jax.vjepa2.model import param_shapes, predictor_param_shapes

__all__ = [
    "ConversionError",
    "KNOWN_HEADS_BY_WIDTH",
    "KNOWN_PRED_HEADS_BY_WIDTH",
    "convert_checkpoint",
    "convert_main",
    "convert_state_dicts",
    "hf_to_official",
    "read_checkpoint",
]

KNOWN_HEADS_BY_WIDTH: dict[int, int] = {1024: 16, 1280: 16, 1408: 22}
"""Encoder heads of the V-JEPA 2 releases, by width (ViT-L, ViT-H, ViT-g)."""
KNOWN_PRED_HEADS_BY_WIDTH: dict[int, int] = {384: 12}
"""Predictor heads of the V-JEPA 2 releases, by predictor width."""

_DROPPED_KEYS = ("pos_embed", "predictor_pos_embed")  # unused sin-cos tables (RoPE models)
_WRAPPER_PREFIXES = ("module.", "backbone.")
_OFFICIAL_TOP_KEYS = ("encoder", "target_encoder", "predictor", "ema_encoder")
_NORMS = {"norm1", "norm2", "norm", "predictor_norm"}
_CONVERT_HINT = "install the converter's dependencies with: pip install 'hanoiworld-jax[convert]'"


class ConversionError(ValueError):
    """A checkpoint cannot be converted; the message names the file or keys at fault."""


StateDict = dict[str, np.ndarray]


@dataclass
class Checkpoint:
    """State dicts read from a source, in the official key layout (wrappers stripped).

    Attributes:
        encoder: encoder tensors, e.g. ``blocks.0.attn.qkv.weight``.
        predictor: predictor tensors (``predictor_embed.weight``, ...) or None if absent.
        hf_config: the transformers config.json dict when the source had one.
        layout: "official" or "transformers".
        dropped: keys deliberately dropped (unused position tables).
    """

    encoder: StateDict
    predictor: StateDict | None
    hf_config: dict[str, Any] | None
    layout: str
    dropped: list[str]


# ---------------------------------------------------------------------------------------------
# Reading files (lazy torch / safetensors)


def _require(module: str) -> Any:
    try:
        return __import__(module, fromlist=["_"])
    except ImportError:
        raise ConversionError(f"reading this checkpoint needs {module}; {_CONVERT_HINT}") from None


def _torch_to_numpy(obj: Any, where: str) -> Any:
    torch = _require("torch")
    if isinstance(obj, torch.Tensor):
        if obj.is_floating_point():
            # bf16/fp16 checkpoints: numpy has no bfloat16, and we store float32 anyway.
            return obj.detach().to(torch.float32).cpu().numpy()
        return obj.detach().cpu().numpy()
    if isinstance(obj, Mapping):
        return {str(k): _torch_to_numpy(v, f"{where}.{k}") for k, v in obj.items()}
    return obj


def _read_torch(path: Path) -> Any:
    torch = _require("torch")
    try:
        # weights_only: never unpickle arbitrary objects from a downloaded file.
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise ConversionError(
            f"could not read {path} as a torch checkpoint ({type(err).__name__}: {first[:200]}). "
            "The file may be truncated (re-download it) or not a .pt checkpoint at all."
        ) from None
    return _torch_to_numpy(obj, "")


def _read_safetensors(path: Path) -> StateDict:
    st_numpy = _require("safetensors.numpy")
    try:
        return dict(st_numpy.load_file(str(path)))
    except Exception as err:
        numpy_err = err
    # numpy cannot hold bfloat16 tensors; retry through torch when it is installed.
    try:
        st_torch = __import__("safetensors.torch", fromlist=["_"])
        return _torch_to_numpy(dict(st_torch.load_file(str(path))), "")
    except Exception:
        pass
    raise ConversionError(
        f"could not read {path} as safetensors ({type(numpy_err).__name__}: "
        f"{str(numpy_err)[:200]}). The file may be truncated (re-download it) or not a "
        "safetensors file."
    ) from None


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConversionError(f"could not read {path} as JSON: {err}") from None
    if not isinstance(data, dict):
        raise ConversionError(f"{path} does not hold a JSON object")
    return data


def _strip_wrappers(key: str) -> str:
    changed = True
    while changed:
        changed = False
        for prefix in _WRAPPER_PREFIXES:
            if key.startswith(prefix):
                key = key[len(prefix) :]
                changed = True
    return key


def _official(sd: Mapping[str, Any], where: str, dropped: list[str]) -> StateDict:
    out: StateDict = {}
    for key, value in sd.items():
        if not isinstance(value, np.ndarray):
            raise ConversionError(
                f"{where}: entry {key!r} is a {type(value).__name__}, not a tensor; "
                "this is not a V-JEPA 2 state dict"
            )
        name = _strip_wrappers(key)
        if name in _DROPPED_KEYS:
            dropped.append(key)
            continue
        if name in out:
            raise ConversionError(f"{where}: keys collide after stripping wrappers: {name!r}")
        out[name] = value
    return out


def _looks_hf(keys: Any) -> bool:
    return any(k.startswith(("encoder.embeddings.", "encoder.layer.")) for k in keys)


def _from_hf(sd: StateDict, hf_config: dict[str, Any] | None, dropped: list[str]) -> Checkpoint:
    encoder, predictor = hf_to_official(sd)
    return Checkpoint(
        encoder=_official(encoder, "encoder", dropped),
        predictor=_official(predictor, "predictor", dropped) if predictor else None,
        hf_config=hf_config,
        layout="transformers",
        dropped=dropped,
    )


def read_checkpoint(src: str | Path, checkpoint_key: str = "target_encoder") -> Checkpoint:
    """Reads a V-JEPA 2 checkpoint into official-layout numpy state dicts.

    Args:
        src: an official `.pt` (top-level ``encoder``/``target_encoder``/``predictor``, or a
            bare encoder state dict), a transformers VJEPA2Model directory (config.json +
            model.safetensors, a sharded model.safetensors.index.json, or pytorch_model.bin), or a
            single transformers `.safetensors` file (a config.json next to it is used if present).
        checkpoint_key: which top-level entry of an official `.pt` holds the encoder.

    Returns:
        A `Checkpoint`.

    Raises:
        ConversionError: for a missing, unreadable, truncated or non-V-JEPA 2 source.
    """
    path = Path(src)
    dropped: list[str] = []
    if not path.exists():
        raise ConversionError(f"checkpoint {path} does not exist")
    if path.is_dir():
        config_file = path / "config.json"
        hf_config = _read_json(config_file) if config_file.exists() else None
        index = path / "model.safetensors.index.json"
        if (path / "model.safetensors").exists():
            sd = _read_safetensors(path / "model.safetensors")
        elif index.exists():
            shards = sorted(set(_read_json(index).get("weight_map", {}).values()))
            if not shards:
                raise ConversionError(f"{index} lists no weight files")
            sd = {}
            for shard in shards:
                sd.update(_read_safetensors(path / shard))
        elif (path / "pytorch_model.bin").exists():
            sd = _read_torch(path / "pytorch_model.bin")
        else:
            raise ConversionError(
                f"{path} is a directory without model.safetensors, "
                "model.safetensors.index.json or pytorch_model.bin; point SRC at a transformers "
                "VJEPA2Model directory (save_pretrained) or at a checkpoint file"
            )
        if not isinstance(sd, dict) or not _looks_hf(sd):
            raise ConversionError(
                f"{path} does not hold a transformers VJEPA2Model state dict (no "
                "'encoder.embeddings.*' / 'encoder.layer.*' tensors)"
            )
        return _from_hf(sd, hf_config, dropped)

    if path.suffix == ".safetensors":
        sd = _read_safetensors(path)
        sibling = path.parent / "config.json"
        hf_config = _read_json(sibling) if sibling.exists() else None
        if hf_config is not None and hf_config.get("model_type") != "vjepa2":
            hf_config = None  # an unrelated config.json next to the file
        if _looks_hf(sd):
            return _from_hf(sd, hf_config, dropped)
        if any(_strip_wrappers(k).startswith("patch_embed.") for k in sd):
            return Checkpoint(_official(sd, str(path), dropped), None, None, "official", dropped)
        raise ConversionError(
            f"{path} does not look like a V-JEPA 2 checkpoint: no 'encoder.layer.*' "
            f"(transformers) or 'patch_embed.*' (official) tensors; first keys: {sorted(sd)[:5]}"
        )

    obj = _read_torch(path)
    if not isinstance(obj, dict):
        raise ConversionError(
            f"{path} holds a {type(obj).__name__}, not a checkpoint dict; expected an official "
            "V-JEPA 2 .pt with 'encoder'/'target_encoder'/'predictor' entries"
        )
    if any(k in obj for k in _OFFICIAL_TOP_KEYS):
        if checkpoint_key not in obj:
            raise ConversionError(
                f"{path} has no top-level {checkpoint_key!r}; it has {sorted(obj)}. "
                "Pass checkpoint_key (CLI: --checkpoint-key) naming the encoder to convert"
            )
        encoder = obj[checkpoint_key]
        predictor = obj.get("predictor")
        if not isinstance(encoder, dict):
            raise ConversionError(f"{path}[{checkpoint_key!r}] is not a state dict")
        if predictor is not None and not isinstance(predictor, dict):
            raise ConversionError(f"{path}['predictor'] is not a state dict")
        return Checkpoint(
            encoder=_official(encoder, f"{path}[{checkpoint_key!r}]", dropped),
            predictor=(
                _official(predictor, f"{path}['predictor']", dropped) if predictor else None
            ),
            hf_config=None,
            layout="official",
            dropped=dropped,
        )
    if _looks_hf(obj):
        return _from_hf(obj, None, dropped)
    if any(_strip_wrappers(str(k)).startswith("patch_embed.") for k in obj):
        return Checkpoint(_official(obj, str(path), dropped), None, None, "official", dropped)
    raise ConversionError(
        f"{path} is a torch file but not a V-JEPA 2 checkpoint: top-level keys {sorted(obj)[:8]}; "
        "expected 'encoder'/'target_encoder'/'predictor' (official) or 'encoder.layer.*' "
        "(transformers)"
    )


# ---------------------------------------------------------------------------------------------
# transformers -> official key layout

_HF_LAYER = re.compile(r"^(encoder|predictor)\.layer\.(\d+)\.(.+)$")
_HF_QKV = re.compile(r"^attention\.(query|key|value)\.(weight|bias)$")


def hf_to_official(sd: Mapping[str, np.ndarray]) -> tuple[StateDict, StateDict]:
    """Renames a transformers VJEPA2Model state dict to the official layout.

    q/k/v Linear layers are fused into ``attn.qkv`` (rows [q; k; v]); the stacked
    ``mask_tokens`` (K, 1, 1, P) become ``mask_tokens.{k}`` (1, 1, P). Keys that fit no rule
    are passed through unchanged so the later completeness check names them.

    Args:
        sd: transformers tensors, e.g. ``encoder.layer.0.attention.query.weight``.

    Returns:
        (encoder, predictor) official-layout state dicts (predictor may be empty).
    """
    encoder: StateDict = {}
    predictor: StateDict = {}
    qkv: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    qkv_source: dict[tuple[str, str], dict[str, str]] = {}
    for key, value in sd.items():
        name = key.replace(".attention.attention.", ".attention.")  # older converter nesting
        match = _HF_LAYER.match(name)
        if match:
            part, index, rest = match.groups()
            block = f"blocks.{index}" if part == "encoder" else f"predictor_blocks.{index}"
            target = encoder if part == "encoder" else predictor
            qkv_match = _HF_QKV.match(rest)
            if qkv_match:
                which, leaf = qkv_match.groups()
                qkv.setdefault((block, leaf), {})[which] = value
                qkv_source.setdefault((block, leaf), {})[which] = key
                continue
            rest = rest.replace("attention.proj.", "attn.proj.")
            target[f"{block}.{rest}"] = value
        elif name.startswith("encoder.embeddings.patch_embeddings.proj."):
            encoder["patch_embed.proj." + name.rsplit(".", 1)[1]] = value
        elif name.startswith("encoder.layernorm."):
            encoder["norm." + name.rsplit(".", 1)[1]] = value
        elif name.startswith("predictor.embeddings.predictor_embeddings."):
            predictor["predictor_embed." + name.rsplit(".", 1)[1]] = value
        elif name == "predictor.embeddings.mask_tokens" and value.ndim >= 1:
            for k in range(value.shape[0]):
                predictor[f"mask_tokens.{k}"] = value[k]
        elif name.startswith("predictor.layernorm."):
            predictor["predictor_norm." + name.rsplit(".", 1)[1]] = value
        elif name.startswith("predictor.proj."):
            predictor["predictor_proj." + name.rsplit(".", 1)[1]] = value
        elif name.startswith("predictor."):
            predictor[key] = value
        else:
            encoder[key] = value
    for (block, leaf), parts in qkv.items():
        target = predictor if block.startswith("predictor_") else encoder
        if set(parts) == {"query", "key", "value"}:
            target[f"{block}.attn.qkv.{leaf}"] = np.concatenate(
                [parts["query"], parts["key"], parts["value"]], axis=0
            )
        else:  # incomplete triple: keep the raw keys so they are reported
            for which, value in parts.items():
                target[qkv_source[(block, leaf)][which]] = value
    return encoder, predictor


# ---------------------------------------------------------------------------------------------
# official layout -> Flax tree

_BLOCK = re.compile(r"^(blocks|predictor_blocks)\.(\d+)\.")


def _count_blocks(sd: Mapping[str, np.ndarray], prefix: str) -> int:
    indices = {int(m.group(2)) for k in sd if (m := _BLOCK.match(k)) and m.group(1) == prefix}
    if not indices:
        return 0
    missing = sorted(set(range(max(indices) + 1)) - indices)
    if missing:
        raise ConversionError(
            f"{prefix}: blocks {missing} are missing (found {len(indices)} of "
            f"{max(indices) + 1}); the checkpoint is incomplete"
        )
    return max(indices) + 1


def _pick_heads(
    width: int, explicit: int | None, from_config: Any, table: dict[int, int], what: str, arg: str
) -> int:
    if explicit is not None:
        heads = explicit
    elif from_config is not None:
        heads = int(from_config)
    elif width in table:
        heads = table[width]
    else:
        raise ConversionError(
            f"cannot infer the {what} attention heads for width {width}: shapes do not fix it, "
            f"there is no config.json, and it is not a release width ({sorted(table)}). "
            f"Pass {arg}=..."
        )
    if heads < 1 or width % heads:
        raise ConversionError(f"{arg}={heads} does not divide the {what} width {width}")
    return heads


def _shape(sd: Mapping[str, np.ndarray], key: str) -> tuple[int, ...] | None:
    return tuple(sd[key].shape) if key in sd else None


def infer_config(
    encoder: Mapping[str, np.ndarray],
    predictor: Mapping[str, np.ndarray] | None = None,
    hf_config: Mapping[str, Any] | None = None,
    *,
    num_heads: int | None = None,
    pred_num_heads: int | None = None,
) -> VJEPA2Config:
    """Infers a `VJEPA2Config` from official-layout tensor shapes.

    Args:
        encoder: official encoder state dict.
        predictor: official predictor state dict, or None.
        hf_config: a transformers config.json dict (for heads and layer_norm_eps), or None.
        num_heads: encoder heads, overriding config.json and the release table.
        pred_num_heads: predictor heads, likewise.

    Returns:
        The config.

    Raises:
        ConversionError: if the patch embedding is missing, blocks are missing, or the heads
            cannot be determined.
    """
    hf = dict(hf_config or {})
    patch = _shape(encoder, "patch_embed.proj.weight")
    if patch is None or len(patch) != 5:
        raise ConversionError(
            "no 5-D 'patch_embed.proj.weight' (Conv3d D x C x tubelet x p x p): this is not a "
            f"V-JEPA 2 video encoder state dict; first keys: {sorted(encoder)[:5]}"
        )
    width, in_chans, tubelet, patch_h, patch_w = patch
    if patch_h != patch_w:
        raise ConversionError(f"non-square patches {patch_h}x{patch_w} are not supported")
    depth = _count_blocks(encoder, "blocks")
    if depth == 0:
        raise ConversionError("the encoder state dict has no 'blocks.*' tensors")
    fc1 = _shape(encoder, "blocks.0.mlp.fc1.weight")
    fields: dict[str, Any] = dict(
        width=width,
        depth=depth,
        heads=_pick_heads(
            width,
            num_heads,
            hf.get("num_attention_heads"),
            KNOWN_HEADS_BY_WIDTH,
            "encoder",
            "num_heads",
        ),
        mlp_ratio=(fc1[0] / width) if fc1 else 4.0,  # a missing fc1 is reported later
        patch_size=patch_h,
        tubelet_size=tubelet,
        in_chans=in_chans,
        layer_norm_eps=float(hf.get("layer_norm_eps", 1e-6)),
        qkv_bias="blocks.0.attn.qkv.bias" in encoder,
    )
    if predictor:
        embed = _shape(predictor, "predictor_embed.weight")
        if embed is None or len(embed) != 2:
            raise ConversionError(
                "the predictor state dict has no 2-D 'predictor_embed.weight'; first keys: "
                f"{sorted(predictor)[:5]}"
            )
        pred_width = embed[0]
        pred_fc1 = _shape(predictor, "predictor_blocks.0.mlp.fc1.weight")
        num_mask = len([k for k in predictor if re.fullmatch(r"mask_tokens\.\d+", k)])
        pred_depth = _count_blocks(predictor, "predictor_blocks")
        if pred_depth == 0:
            raise ConversionError("the predictor state dict has no 'predictor_blocks.*' tensors")
        fields.update(
            pred_width=pred_width,
            pred_depth=pred_depth,
            pred_heads=_pick_heads(
                pred_width,
                pred_num_heads,
                hf.get("pred_num_attention_heads"),
                KNOWN_PRED_HEADS_BY_WIDTH,
                "predictor",
                "pred_num_heads",
            ),
            pred_mlp_ratio=(pred_fc1[0] / pred_width) if pred_fc1 else 4.0,
            pred_num_mask_tokens=max(num_mask, 1),  # zero found is reported as missing later
        )
    elif hf:
        for field, hf_key in (
            ("pred_width", "pred_hidden_size"),
            ("pred_depth", "pred_num_hidden_layers"),
            ("pred_heads", "pred_num_attention_heads"),
            ("pred_mlp_ratio", "pred_mlp_ratio"),
            ("pred_num_mask_tokens", "pred_num_mask_tokens"),
        ):
            if hf_key in hf:
                fields[field] = hf[hf_key]
    try:
        return VJEPA2Config(**fields)
    except ValueError as err:
        raise ConversionError(f"the inferred config is invalid: {err}") from None


def _flax_name(key: str, value: np.ndarray) -> tuple[str, np.ndarray] | None:
    """Maps one official key to (flax path, array in Flax layout), or None if unknown."""
    *modules, leaf = key.split(".")
    if leaf not in ("weight", "bias") or not modules:
        return None
    path: list[str] = []
    i = 0
    while i < len(modules):
        name = modules[i]
        if name in ("blocks", "predictor_blocks") and i + 1 < len(modules):
            path.append(f"{name}_{modules[i + 1]}")
            i += 2
        else:
            path.append(name)
            i += 1
    if leaf == "bias":
        return "/".join(path + ["bias"]), value
    if path[-1] in _NORMS:
        return "/".join(path + ["scale"]), value
    if value.ndim == 2:  # torch Linear (out, in) -> Flax Dense (in, out)
        return "/".join(path + ["kernel"]), value.T
    if value.ndim == 5:  # torch Conv3d (O, C, kt, kh, kw) -> Flax Conv (kt, kh, kw, C, O)
        return "/".join(path + ["kernel"]), value.transpose(2, 3, 4, 1, 0)
    return "/".join(path + ["kernel"]), value


def _unflatten(flat: Mapping[str, np.ndarray]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for name, value in flat.items():
        node = tree
        *parents, leaf = name.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def _map_tree(
    sd: Mapping[str, np.ndarray], expected: Mapping[str, Any], what: str
) -> dict[str, Any]:
    """Maps an official state dict onto the expected Flax tree, checking completeness."""
    want = flatten_tree(expected)
    flat: dict[str, np.ndarray] = {}
    source_of: dict[str, str] = {}
    unexpected: list[str] = []
    wrong: list[str] = []
    mask_keys = sorted(
        (k for k in sd if re.fullmatch(r"mask_tokens\.\d+", k)), key=lambda k: int(k[12:])
    )
    for key, value in sd.items():
        if key in mask_keys:
            continue
        mapped = _flax_name(key, value)
        if mapped is None or mapped[0] not in want:
            unexpected.append(key)
            continue
        name, array = mapped
        flat[name] = array
        source_of[name] = key
    if mask_keys:
        if "mask_tokens" not in want:
            unexpected.extend(mask_keys)
        else:
            flat["mask_tokens"] = np.stack([sd[k].reshape(-1) for k in mask_keys])
            source_of["mask_tokens"] = f"mask_tokens.0..{len(mask_keys) - 1}"
    for name, array in flat.items():
        if tuple(array.shape) != tuple(want[name].shape):
            wrong.append(
                f"{source_of[name]} -> {name}: shape {tuple(array.shape)} in Flax layout, "
                f"expected {tuple(want[name].shape)}"
            )
    missing = sorted(set(want) - set(flat))
    problems = []
    if unexpected:
        problems.append(f"unconsumed source tensors: {sorted(unexpected)}")
    if missing:
        problems.append(f"Flax params left unfilled: {missing}")
    if wrong:
        problems.append("wrong shapes: " + "; ".join(wrong))
    if problems:
        raise ConversionError(f"{what}: " + " | ".join(problems))
    return _unflatten({k: np.asarray(v, np.float32) for k, v in flat.items()})


def convert_state_dicts(
    encoder: Mapping[str, np.ndarray],
    predictor: Mapping[str, np.ndarray] | None = None,
    hf_config: Mapping[str, Any] | None = None,
    *,
    num_heads: int | None = None,
    pred_num_heads: int | None = None,
) -> tuple[VJEPA2Config, dict[str, Any], dict[str, Any] | None]:
    """Converts official-layout numpy state dicts to a config and Flax params (no I/O).

    Args:
        encoder: official encoder tensors (wrappers already stripped, see `read_checkpoint`).
        predictor: official predictor tensors or None.
        hf_config: transformers config.json dict, if any.
        num_heads: encoder heads override.
        pred_num_heads: predictor heads override.

    Returns:
        (config, encoder_params, predictor_params or None), params as float32 numpy trees.

    Raises:
        ConversionError: naming every unconsumed source tensor, unfilled Flax parameter and
            shape mismatch.
    """
    config = infer_config(
        encoder, predictor, hf_config, num_heads=num_heads, pred_num_heads=pred_num_heads
    )
    params = _map_tree(encoder, param_shapes(config), "encoder")
    pred_params = None
    if predictor:
        pred_params = _map_tree(predictor, predictor_param_shapes(config), "predictor")
    return config, params, pred_params


def convert_checkpoint(
    src: str | Path,
    out: str | Path,
    *,
    checkpoint_key: str = "target_encoder",
    with_predictor: bool = True,
    num_heads: int | None = None,
    pred_num_heads: int | None = None,
) -> VJEPA2Config:
    """Converts a V-JEPA 2 checkpoint into a bundle loadable by `hanoiworld_jax.vjepa2.load`.

    Args:
        src: official `.pt`, transformers VJEPA2Model directory, or `.safetensors` file (see
            `read_checkpoint`).
        out: bundle directory to write (atomically; an existing bundle is replaced).
        checkpoint_key: top-level entry of an official `.pt` holding the encoder; the EMA
            ``target_encoder`` is what the V-JEPA 2 evaluations use.
        with_predictor: also convert the predictor when the source has one.
        num_heads: encoder heads when neither config.json nor the release table gives them.
        pred_num_heads: predictor heads likewise.

    Returns:
        The inferred config.

    Raises:
        ConversionError: for unreadable sources or any key/shape mismatch (named).
    """
    checkpoint = read_checkpoint(src, checkpoint_key)
    predictor = checkpoint.predictor if with_predictor else None
    config, params, pred_params = convert_state_dicts(
        checkpoint.encoder,
        predictor,
        checkpoint.hf_config,
        num_heads=num_heads,
        pred_num_heads=pred_num_heads,
    )
    save(
        out,
        config,
        params,
        pred_params,
        metadata={
            "source": str(src),
            "layout": checkpoint.layout,
            "checkpoint_key": checkpoint_key if checkpoint.layout == "official" else None,
            "dropped_keys": checkpoint.dropped,
        },
    )
    return config


def _named(config: VJEPA2Config) -> str | None:
    encoder_fields = ("width", "depth", "heads", "mlp_ratio", "patch_size", "tubelet_size")
    for name, named in CONFIGS.items():
        if all(getattr(config, f) == getattr(named, f) for f in encoder_fields):
            return name
    return None


def convert_main(
    src: str | Path,
    out: str | Path,
    checkpoint_key: str = "target_encoder",
    num_heads: int | None = None,
    pred_num_heads: int | None = None,
) -> int:
    """CLI body of ``hanoiworld convert-vjepa2 SRC OUT``: convert and print a summary.

    Arguments as in `convert_checkpoint` (the predictor is converted when present).

    Returns:
        0 on success; 2 after printing ``error: ...`` to stderr on a ConversionError (so the
        user sees one clear line, not a traceback).
    """
    try:
        config = convert_checkpoint(
            src,
            out,
            checkpoint_key=checkpoint_key,
            num_heads=num_heads,
            pred_num_heads=pred_num_heads,
        )
    except ConversionError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    meta = json.loads((Path(out) / "config.json").read_text())
    named = _named(config)
    print(f"converted {src} -> {out} ({meta['metadata']['layout']} layout)")
    print(
        f"  encoder: width={config.width} depth={config.depth} heads={config.heads} "
        f"mlp_ratio={config.mlp_ratio:.4g} patch={config.patch_size} "
        f"tubelet={config.tubelet_size}" + (f" (= {named!r})" if named else "")
    )
    print(f"  encoder params: {meta['param_count']:,}")
    if meta["has_predictor"]:
        print(
            f"  predictor: yes, {meta['predictor_param_count']:,} params (width "
            f"{config.pred_width}, depth {config.pred_depth}, heads {config.pred_heads}, "
            f"{config.pred_num_mask_tokens} mask tokens)"
        )
    else:
        print("  predictor: no")
    if meta["metadata"]["dropped_keys"]:
        print(f"  dropped unused tensors: {meta['metadata']['dropped_keys']}")
    return 0
