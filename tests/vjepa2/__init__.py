"""Tests for hanoiworld_jax.vjepa2."""
