"""Device code never imports host-only libraries (gymnasium, highway-env, pygame, torch)."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

import hanoiworld_jax

DEVICE_PACKAGES = ("nets", "losses", "agents", "vjepa2")
# Host modules inside device packages: conversion reads torch checkpoints (lazily, but still host).
HOST_MODULES = {"hanoiworld_jax.vjepa2.convert", "hanoiworld_jax.vjepa2.io"}
FORBIDDEN = (
    "gymnasium",
    "highway_env",
    "pygame",
    "torch",
    "transformers",
    "safetensors",
    # distrax brings TFP's JAX substrate; TensorFlow itself must stay out.
    "tensorflow",
)


def device_modules() -> list[str]:
    root = Path(hanoiworld_jax.__file__).parent
    names = ["hanoiworld_jax.types"]
    for package in DEVICE_PACKAGES:
        names.append(f"hanoiworld_jax.{package}")
        for info in pkgutil.iter_modules([str(root / package)]):
            name = f"hanoiworld_jax.{package}.{info.name}"
            if name not in HOST_MODULES:
                names.append(name)
    return names


def test_device_modules__import_no_host_libraries():
    modules = device_modules()
    assert len(modules) > 4
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        f"print(','.join(m for m in {FORBIDDEN!r} if m in sys.modules))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "", f"device code imported: {result.stdout.strip()}"


def test_core_package__never_imports_ray():
    """Ray is the optional extra: only hanoiworld_jax.distributed may import it, so every other
    module (the CLI, the train loop, evaluation, the grid) imports without it."""
    root = Path(hanoiworld_jax.__file__).parent
    modules = [
        info.name
        for info in pkgutil.walk_packages([str(root)], prefix="hanoiworld_jax.")
        if not info.name.startswith("hanoiworld_jax.distributed")
    ]
    assert "hanoiworld_jax.training.loop" in modules and "hanoiworld_jax.grid" in modules
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        "print('ray' in sys.modules)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "False", "a core module imported ray"
