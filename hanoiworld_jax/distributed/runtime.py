"""Starting or joining a Ray cluster, and what every actor of this project needs (host).

Facts this module is built on (Ray 2.6x):

- Ray sets no CPU affinity and XLA ignores ``OMP_NUM_THREADS``: an actor that imports JAX
  starts a dozen threads unless told otherwise. :func:`worker_env` passes ``JAX_PLATFORMS=cpu``
  and single-threaded XLA flags through ``runtime_env``, and :func:`pin_current_process` pins an
  actor to as many cores as it declared.
- Actors default to one CPU for scheduling; every actor here states ``num_cpus``.
- Ray >= 2.60 turns token authentication on by default; a local cluster started here opts out
  (``RAY_AUTH_MODE=disabled``) unless the user set the variable. Joining an existing cluster
  (``address``) uses whatever that cluster uses.
- The offscreen SDL driver (:mod:`hanoiworld_jax.envs.render`) is what makes highway-env's
  frames real inside actors; ``SDL_VIDEODRIVER=dummy`` would make them black, so it is never
  passed.
"""

from __future__ import annotations

import logging
import os
from typing import Any

log = logging.getLogger(__name__)

XLA_SINGLE_THREAD_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
"""XLA:CPU flags for an actor that owns one core."""


def require_ray() -> Any:
    """The ``ray`` module, or an ImportError that says how to install it."""
    try:
        import ray
    except ImportError as err:  # pragma: no cover - the extra is installed in CI
        raise ImportError(
            "the Ray backend needs the optional extra: pip install -e '.[ray]' "
            f"(import failed: {err})"
        ) from err
    return ray


def worker_env(num_cpus: int = 1) -> dict[str, str]:
    """Environment variables for the project's actors and tasks (``runtime_env``)."""
    env = {"JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu") or "cpu"}
    if num_cpus <= 1 and "XLA_FLAGS" not in os.environ:
        env["XLA_FLAGS"] = XLA_SINGLE_THREAD_FLAGS
    elif "XLA_FLAGS" in os.environ:
        env["XLA_FLAGS"] = os.environ["XLA_FLAGS"]
    return env


def init_ray(
    address: str | None = None,
    *,
    num_cpus: int | None = None,
    include_dashboard: bool = False,
    **kwargs: Any,
) -> bool:
    """Connects to the cluster at ``address`` or starts a local one, once per process.

    Call it before this process first imports ``ray``: Ray reads ``RAY_AUTH_MODE`` at import,
    so a local cluster's opt-out of token authentication only takes effect then.

    Args:
        address: a cluster's address (``ray start --head`` prints it; ``"auto"`` finds a local
            one); None starts a new local cluster with ``num_cpus``, even where another one
            is already running on this machine.
        num_cpus: CPUs of a local cluster (default: all of this machine's).
        include_dashboard: start the dashboard (off: it costs memory and a port).
        kwargs: passed to ``ray.init``.

    Returns:
        True if this call started or joined a cluster, False if Ray was already initialised
        (the caller then must not shut it down).

    Raises:
        ValueError: ``address`` is given together with ``num_cpus`` (a cluster's CPUs are its
            own).
    """
    if address is not None and num_cpus is not None:
        raise ValueError("--ray-address joins a cluster with its own CPUs: drop num_cpus")
    if address is None:
        # A local cluster of our own: no token to distribute (see the module docstring).
        os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    ray = require_ray()
    if ray.is_initialized():
        return False
    ray.init(
        # "local" always starts a cluster of this process's own: with None, ray.init joins any
        # cluster already running on the machine (another job's, with its own auth token).
        address="local" if address is None else address,
        num_cpus=num_cpus,
        include_dashboard=include_dashboard,
        runtime_env={"env_vars": worker_env()},
        log_to_driver=kwargs.pop("log_to_driver", True),
        **kwargs,
    )
    log.info("Ray: %s", ray.cluster_resources())
    return True


def pin_current_process(num_cpus: int, slot: int) -> list[int]:
    """Pins this process to ``num_cpus`` of the cores it may use, chosen by ``slot``.

    Actor ``slot`` of a group takes cores ``slot * num_cpus, ...`` (modulo the cores
    available), so two single-core actors on a 2-core machine do not share a core with each
    other (they still share with the learner, which Ray does not pin).

    Returns:
        The cores pinned to (empty where the platform has no ``sched_setaffinity``).
    """
    if not hasattr(os, "sched_setaffinity"):  # pragma: no cover - macOS
        return []
    cores = sorted(os.sched_getaffinity(0))
    want = max(1, min(int(num_cpus), len(cores)))
    chosen = [cores[(slot * want + k) % len(cores)] for k in range(want)]
    os.sched_setaffinity(0, set(chosen))
    return chosen


def actor_errors() -> tuple[type[BaseException], ...]:
    """The exceptions that mean "this actor is gone or restarting" (``RayActorError`` and its
    subclasses ``ActorDiedError``, ``ActorUnavailableError``)."""
    ray = require_ray()
    return (ray.exceptions.RayActorError,)
