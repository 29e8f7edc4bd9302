"""Save and load converted V-JEPA 2 parameters (host code: file I/O, no torch).

A bundle is a directory::

    OUT/
      config.json         {"format": "hanoiworld-vjepa2", "version": 1, "config": {...},
                           "has_predictor": bool, "param_count": int,
                           "sha256": {"encoder.msgpack": hex, ...}, ...}
      encoder.msgpack     flax.serialization msgpack of the VisionTransformer params
      predictor.msgpack   (optional) the Predictor params

It is written into a temporary sibling directory and renamed into place, so a crash never
leaves a half-written OUT; an existing bundle at OUT is replaced, anything else is refused.
``config.json`` holds a sha256 of each parameter file, checked at load, so a file damaged
later (a cut copy, a lost block, a flipped bit that msgpack would read as another number) is a
:class:`BundleError` naming it; bundles written before the checksums load unchecked.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from hanoiworld_jax.atomic import atomic_directory
from hanoiworld_jax.vjepa2.configs import VJEPA2Config
from hanoiworld_jax.vjepa2.model import (
    Predictor,
    VisionTransformer,
    count_params,
    param_shapes,
    predictor_param_shapes,
)

__all__ = [
    "BUNDLE_FORMAT",
    "BUNDLE_VERSION",
    "BundleError",
    "check_param_tree",
    "flatten_tree",
    "is_bundle",
    "load",
    "load_config",
    "load_with_predictor",
    "save",
]

BUNDLE_FORMAT = "hanoiworld-vjepa2"
BUNDLE_VERSION = 1
CONFIG_FILE = "config.json"
ENCODER_FILE = "encoder.msgpack"
PREDICTOR_FILE = "predictor.msgpack"


class BundleError(ValueError):
    """A V-JEPA 2 bundle directory is missing, malformed, truncated or inconsistent."""


def flatten_tree(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flattens a nested dict into {"a/b/c": leaf}."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten_tree(value, name + "/"))
        else:
            flat[name] = value
    return flat


def check_param_tree(params: Mapping[str, Any], expected: Mapping[str, Any]) -> list[str]:
    """Compares a parameter tree with the expected shape tree.

    Args:
        params: nested dict of arrays.
        expected: nested dict with `.shape` leaves (e.g. from `model.param_shapes`).

    Returns:
        Human-readable problems (missing, unexpected, wrong-shape leaves); empty if they match.
    """
    got = flatten_tree(params)
    want = flatten_tree(expected)
    problems = []
    missing = sorted(set(want) - set(got))
    extra = sorted(set(got) - set(want))
    if missing:
        problems.append(f"missing params: {missing}")
    if extra:
        problems.append(f"unexpected params: {extra}")
    for name in sorted(set(got) & set(want)):
        got_shape = tuple(np.shape(got[name]))
        if got_shape != tuple(want[name].shape):
            problems.append(f"{name}: shape {got_shape}, expected {tuple(want[name].shape)}")
    return problems


def is_bundle(path: str | Path) -> bool:
    """Whether `path` is a directory holding a bundle's config.json of our format."""
    config_file = Path(path) / CONFIG_FILE
    try:
        meta = json.loads(config_file.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == BUNDLE_FORMAT


def _to_numpy(tree: Any) -> Any:
    return jax.tree_util.tree_map(lambda x: np.asarray(x, dtype=np.float32), tree)


def save(
    path: str | Path,
    config: VJEPA2Config,
    params: Mapping[str, Any],
    predictor_params: Mapping[str, Any] | None = None,
    *,
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Writes a bundle atomically (temporary directory + rename).

    Args:
        path: the bundle directory to create or replace.
        config: the architecture of `params`.
        params: `VisionTransformer(config)` params (the "params" collection, not the variables
            dict), stored as float32.
        predictor_params: optional `Predictor(config)` params.
        metadata: optional JSON-serialisable extras (e.g. the conversion source).

    Returns:
        The bundle path.

    Raises:
        ValueError: if the params do not match the config's shapes.
        BundleError: if `path` exists and is not a bundle (refusing to replace it).
    """
    path = Path(path)
    problems = check_param_tree(params, param_shapes(config))
    if problems:
        raise ValueError("encoder params do not match the config: " + "; ".join(problems))
    if predictor_params is not None:
        problems = check_param_tree(predictor_params, predictor_param_shapes(config))
        if problems:
            raise ValueError("predictor params do not match the config: " + "; ".join(problems))
    if path.exists() and not is_bundle(path):
        raise BundleError(
            f"{path} exists and is not a V-JEPA 2 bundle; refusing to replace it. "
            "Choose a new output path or remove it first."
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": BUNDLE_FORMAT,
        "version": BUNDLE_VERSION,
        "config": config.to_dict(),
        "has_predictor": predictor_params is not None,
        "param_count": count_params(params),
        "predictor_param_count": (
            count_params(predictor_params) if predictor_params is not None else None
        ),
        "metadata": dict(metadata or {}),
    }
    files = {ENCODER_FILE: serialization.msgpack_serialize(_to_numpy(params))}
    if predictor_params is not None:
        files[PREDICTOR_FILE] = serialization.msgpack_serialize(_to_numpy(predictor_params))
    meta["sha256"] = {name: hashlib.sha256(data).hexdigest() for name, data in files.items()}
    with atomic_directory(path) as tmp:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return path


def _read_meta(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise BundleError(
            f"no V-JEPA 2 bundle at {path}: the path does not exist. Create one with "
            "`hanoiworld convert-vjepa2 SRC OUT` or hanoiworld_jax.vjepa2.save"
        )
    if not path.is_dir():
        raise BundleError(
            f"{path} is a file, not a V-JEPA 2 bundle directory; if it is a torch or "
            "safetensors checkpoint, convert it first with `hanoiworld convert-vjepa2`"
        )
    config_file = path / CONFIG_FILE
    try:
        meta = json.loads(config_file.read_text())
    except FileNotFoundError:
        raise BundleError(
            f"{path} has no {CONFIG_FILE}; it is not a V-JEPA 2 bundle (was it written by "
            "hanoiworld_jax.vjepa2.save?)"
        ) from None
    except ValueError as err:
        raise BundleError(
            f"{config_file} is not valid JSON ({err}); re-create the bundle"
        ) from None
    if not isinstance(meta, dict) or meta.get("format") != BUNDLE_FORMAT:
        raise BundleError(
            f"{config_file} is not a {BUNDLE_FORMAT} config (format="
            f"{meta.get('format') if isinstance(meta, dict) else None!r}); "
            "point at a bundle written by hanoiworld_jax.vjepa2.save"
        )
    if meta.get("version") != BUNDLE_VERSION:
        raise BundleError(
            f"{config_file} has bundle version {meta.get('version')!r}; this code reads "
            f"version {BUNDLE_VERSION}"
        )
    return meta


def load_config(path: str | Path) -> VJEPA2Config:
    """Reads only the config of a bundle.

    Raises:
        BundleError: if `path` is not a readable bundle.
    """
    return _config_of(Path(path), _read_meta(Path(path)))


def _config_of(path: Path, meta: Mapping[str, Any]) -> VJEPA2Config:
    try:
        return VJEPA2Config.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as err:
        raise BundleError(f"{Path(path) / CONFIG_FILE} holds an invalid config: {err}") from None


def read_param_file(
    file: Path,
    expected: Mapping[str, Any],
    sums: Any = None,
    *,
    error: type[ValueError] = BundleError,
    against: str = "its config.json",
) -> dict[str, Any]:
    """Reads a msgpack parameter file, checked: present, readable, its sha256 (when ``sums``
    holds one under the file's name), a parameter tree of the ``expected`` shapes.

    Shared by converted V-JEPA 2 directories and encoder bundles.

    Args:
        file: the ``.msgpack`` file.
        expected: ``{name: shape}`` tree the parameters must match.
        sums: the directory's ``{file name: sha256}`` record (None: written before checksums).
        error: the exception class raised (its message names the file and the fix).
        against: what the shapes come from, for the mismatch message.

    Returns:
        The parameter tree as host arrays.
    """
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        raise error(f"bundle file {file} is missing; re-create the bundle") from None
    except OSError as err:
        raise error(f"bundle file {file} cannot be read ({err.strerror})") from None
    want = sums.get(file.name) if isinstance(sums, dict) else None
    if want is not None and hashlib.sha256(data).hexdigest() != want:
        raise error(
            f"{file} fails its sha256 checksum ({len(data)} bytes: truncated or corrupt); "
            "re-create the bundle"
        )
    try:
        params = serialization.msgpack_restore(data)
    except Exception as err:  # msgpack raises several unrelated types on corrupt data
        raise error(
            f"{file} is truncated or corrupt ({type(err).__name__}: {err}); re-create the bundle"
        ) from None
    if not isinstance(params, dict):
        raise error(f"{file} does not hold a parameter tree; re-create the bundle")
    problems = check_param_tree(params, expected)
    if problems:
        raise error(f"{file} does not match {against}: " + "; ".join(problems))
    return params


def _read_params(
    file: Path, expected: Mapping[str, Any], meta: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    params = read_param_file(file, expected, (meta or {}).get("sha256"))
    return jax.tree_util.tree_map(jnp.asarray, params)


def load(path: str | Path) -> tuple[VisionTransformer, dict[str, Any]]:
    """Loads a bundle's encoder.

    Args:
        path: a directory written by `save` (e.g. by `hanoiworld convert-vjepa2`).

    Returns:
        (module, params) such that ``module.apply({"params": params}, video)`` maps
        video [B, T, H, W, 3] float32 (normalised, channels last) to tokens [B, N, width].

    Raises:
        BundleError: if the bundle is missing, not ours, truncated, or its params do not match
            its config.
    """
    path = Path(path)
    meta = _read_meta(path)
    config = _config_of(path, meta)
    params = _read_params(path / ENCODER_FILE, param_shapes(config), meta)
    return VisionTransformer(config), params


def load_with_predictor(
    path: str | Path,
) -> tuple[VisionTransformer, dict[str, Any], Predictor, dict[str, Any]]:
    """Loads a bundle's encoder and predictor.

    Returns:
        (encoder, encoder_params, predictor, predictor_params).

    Raises:
        BundleError: as `load`, or if the bundle was saved without a predictor.
    """
    path = Path(path)
    meta = _read_meta(path)
    if not meta.get("has_predictor"):
        raise BundleError(
            f"{path} holds no predictor; convert with the predictor (a source that has one, "
            "with_predictor=True) or use load()"
        )
    encoder, params = load(path)
    pred_params = _read_params(path / PREDICTOR_FILE, predictor_param_shapes(encoder.config), meta)
    return encoder, params, Predictor(encoder.config), pred_params
