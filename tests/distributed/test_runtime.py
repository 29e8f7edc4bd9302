"""init_ray without an address starts a cluster of its own (no Ray cluster needed here)."""

from __future__ import annotations

import types

import pytest

from hanoiworld_jax.distributed import runtime

pytestmark = pytest.mark.xdist_group("ray")


def _fake_ray(calls: list[dict]) -> types.SimpleNamespace:
    return types.SimpleNamespace(
        is_initialized=lambda: False,
        init=lambda **kwargs: calls.append(kwargs),
        cluster_resources=lambda: {},
    )


def test_init_ray__without_address_never_joins_a_running_cluster(monkeypatch):
    # ray.init(address=None) joins a cluster already running on the machine (seen in CI: the
    # benchmark joined the Ray tests' cluster and failed on its auth token); "local" does not.
    calls: list[dict] = []
    monkeypatch.setattr(runtime, "require_ray", lambda: _fake_ray(calls))
    assert runtime.init_ray(num_cpus=2) is True
    assert calls[0]["address"] == "local" and calls[0]["num_cpus"] == 2
    runtime.init_ray("10.0.0.1:6379")
    assert calls[1]["address"] == "10.0.0.1:6379"
