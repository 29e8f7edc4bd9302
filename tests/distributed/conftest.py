"""One local Ray cluster for the Ray tests, started on first use and always shut down.

Every test here is marked ``xdist_group("ray")`` (``pytestmark`` in each module), so with
``--dist loadgroup`` they all run in one pytest worker: one cluster of 2 CPUs, not one per
worker. A test that needs a cluster of its own (the two-node test) shuts the shared one down
first; the next test that asks for ``ray_local`` starts it again.
"""

from __future__ import annotations

import os

import pytest

# Ray reads its auth mode at import: the local test clusters use none (runtime.init_ray).
os.environ.setdefault("RAY_AUTH_MODE", "disabled")
# A plain import: without the extra these tests must fail, not skip (the README's test
# command installs it).
import ray


@pytest.fixture(scope="session")
def _ray_session():
    yield
    if ray.is_initialized():
        ray.shutdown()


@pytest.fixture
def ray_local(_ray_session):
    """A local 2-CPU cluster (``ray.init(num_cpus=2, include_dashboard=False)``)."""
    from hanoiworld_jax.distributed.runtime import init_ray

    if not ray.is_initialized():
        init_ray(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
