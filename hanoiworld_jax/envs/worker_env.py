"""An env in a spawned worker process, stepped from this one as a local env is.

Used where episodes must step beside other work in this process: the evaluation during
training with ``--async-eval`` (``training.curves``), and the local evaluation with
``workers > 1`` (``evaluation.run_evaluation``: one such env per worker thread). highway-env
steps and renders in pure Python, so only another process runs it in parallel; the policy stays
in this process (a jitted agent releases the GIL while it runs).
"""

from __future__ import annotations

from typing import Any


class WorkerEnv:
    """An env in a spawned worker process, as ``evaluation.run_episode`` steps it (``reset``,
    ``step``, ``action_space``). ``close`` keeps it for the next evaluation; :meth:`shutdown`
    ends the worker.

    Args:
        env_fn: builds the env in the worker (picklable, as the collector's ``env_fn``).
        timeout_s: a reset or step the worker does not answer in this time fails the
            evaluation (as the collector's workers).
    """

    _ASK = object()  # the action space not yet asked for (a worker env may have none)

    def __init__(self, env_fn: Any, timeout_s: float | None = 120.0) -> None:
        import multiprocessing as mp

        from hanoiworld_jax.envs.collector import _SubprocessWorker

        self._worker = _SubprocessWorker(env_fn, mp.get_context("spawn"), timeout_s)
        self._action_space: Any = self._ASK

    @property
    def action_space(self) -> Any:
        """The worker env's action space (asked once; ``run_episode`` counts discrete actions
        by it, as it does on a local env)."""
        if self._action_space is self._ASK:
            self._worker.send("action_space", None)
            self._action_space = self._worker.receive()
        return self._action_space

    def reset(self, *, seed: int | None = None) -> Any:
        self._worker.send("reset", seed)
        return self._worker.receive()

    def step(self, action: Any) -> Any:
        self._worker.send("step", action)
        return self._worker.receive()

    def close(self) -> None:
        """Kept open: the next evaluation reuses the env (each episode is reset by its seed)."""

    def shutdown(self) -> None:
        self._worker.close()


__all__ = ["WorkerEnv"]
