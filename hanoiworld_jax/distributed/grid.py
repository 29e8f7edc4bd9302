"""The paper grid on a Ray cluster: each encoder job and each (agent, task, seed) a Ray task (host).

:func:`run_grid_ray` is :func:`hanoiworld_jax.grid.run_grid` with a Ray cluster in place of the
local process pool: the same cells in the same submission order, the same skip/resume
behaviour (``is_done``; ``train_config`` resumes from checkpoints), the same status lines and
``grid_status.json``. The workers are the grid module's own ``_run_one``/``_encoder_for``, so a
cell trains exactly as it does locally. What Ray adds:

- each task declares its resources (``num_cpus``, ``num_gpus``), so the cluster, not ``jobs``,
  decides how many runs go at a time;
- a HanoiWorld run takes its encoder job's ObjectRef as an argument: Ray starts it when that
  encoder is ready, and it holds no CPU while it waits;
- a run whose worker process or node dies is retried (``max_retries``, default
  :data:`MAX_RETRIES`); the retry resumes from the run's last checkpoint. A run that raises
  (a stand-in; ``_run_one`` never does), or dies more often than that, becomes a failure record
  like ``_run_one``'s, and the grid goes on.

On a multi-node cluster every worker writes into ``out`` and reads the encoder bundles that
another node may have trained (cached under that worker's working directory,
``runs/encoders/``): both must be on a file system that every node mounts at the same path.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hanoiworld_jax.distributed.runtime import init_ray, require_ray, worker_env
from hanoiworld_jax.grid import (
    AGENTS,
    VARIANTS,
    Budget,
    RunSpec,
    _encoder_for,
    _run_one,
    encoder_jobs,
    plan_grid,
    print_record,
    write_status,
)

log = logging.getLogger(__name__)

MAX_RETRIES = 1
"""Retries of a task whose worker or node died (Ray's default is 3). One covers a lost node; a
run that kills its worker twice (out of memory, a crash in native code) is more likely to do so
again, and each try costs up to a whole run."""


def run_grid_ray(
    budget: Budget,
    out: Path,
    *,
    agents: Sequence[str] = AGENTS,
    address: str | None = None,
    cpus_per_run: int = 1,
    gpus_per_run: float | None = None,
    max_retries: int = MAX_RETRIES,
    run_fn: Callable[..., dict[str, Any]] = _run_one,
    encoder_fn: Callable[..., dict[str, str]] = _encoder_for,
) -> list[dict[str, Any]]:
    """Runs every unfinished (agent, task, seed) of the grid as Ray tasks.

    Joins the cluster at ``address``, or starts a local one with all of this machine's CPUs, or
    uses the one this process already initialised (then ``address`` is not used). A cluster
    this call started or joined is shut down (left) when it returns or raises; one initialised
    before is left alone. Status lines are printed as runs finish; the returned records (and
    ``<out>/grid_status.json``) are in submission order, as the process backend gives them.

    Args:
        budget: the grid's tasks, seeds and schedule.
        out: the grid directory. On a multi-node cluster, a path on a shared file system that
            every node (and this driver, which writes the status and failure files) mounts at
            the same place: each run's worker writes its run directory there.
        agents: which of :data:`hanoiworld_jax.grid.AGENTS` to run.
        address: a cluster's address (``ray start --head`` prints it; ``"auto"``: the one on
            this machine); None starts a local cluster.
        cpus_per_run: CPUs each task declares (with 1, its XLA also runs single-threaded).
        gpus_per_run: GPUs each task declares; None: 1 if the cluster has GPUs, else 0.
        max_retries: retries of a task whose worker or node died (not of one that raised).
        run_fn, encoder_fn: the workers (stand-ins in tests), module-level functions that a Ray
            worker can import; ``run_fn(spec, budget, out, encoder)`` returns a status record,
            ``encoder_fn(task, budget, head_objective, variants)`` the ``{variant: path}`` of the
            task's encoder bundles.

    Returns:
        One record per run submitted (``agent``, ``task``, ``seed``, ``ok``, ``wall_s``, and
        ``error`` when not ok).

    Raises:
        ValueError: an unknown agent, or ``cpus_per_run`` not positive (before any Ray work).
    """
    if cpus_per_run <= 0:
        raise ValueError(f"cpus_per_run must be positive, got {cpus_per_run}")
    out = Path(out)
    _, todo = plan_grid(budget, out, agents)
    out.mkdir(parents=True, exist_ok=True)
    # init_ray before the first `import ray`: a local cluster's auth mode is read at import.
    started = init_ray(address)
    ray = require_ray()
    try:
        if gpus_per_run is None:
            gpus_per_run = 1 if ray.cluster_resources().get("GPU", 0) > 0 else 0
        env = worker_env(cpus_per_run)
        if gpus_per_run > 0 and "JAX_PLATFORMS" not in os.environ:
            env["JAX_PLATFORMS"] = ""  # worker_env pins JAX to the CPU; let it find the GPU
        options = {
            "num_cpus": cpus_per_run,
            "num_gpus": gpus_per_run,
            "max_retries": max_retries,
            "runtime_env": {"env_vars": env},
        }
        records = _run_tasks(
            ray,
            todo,
            budget,
            out,
            ray.remote(run_fn).options(**options),
            ray.remote(encoder_fn).options(**options),
        )
    finally:
        if started:
            ray.shutdown()
    write_status(out, records)
    return records


def _needs_encoder(spec: RunSpec) -> bool:
    return VARIANTS[spec.agent].encoder is not None


def _encoder_job(spec: RunSpec) -> tuple[str, str]:
    """The (task, head objective) encoder job of a cell (:func:`grid.encoder_jobs`)."""
    return (spec.task, VARIANTS[spec.agent].head_objective)


def _run_tasks(
    ray: Any, todo: list[RunSpec], budget: Budget, out: Path, run_task: Any, encoder_task: Any
) -> list[dict[str, Any]]:
    """Submits the encoder jobs and the runs, then collects the runs as they finish."""
    encoders = {
        key: encoder_task.remote(key[0], budget, key[1], variants)
        for key, variants in encoder_jobs(todo).items()
    }
    # The process backend's order: the other agents' runs, then those with a frozen encoder.
    plan = [s for s in todo if not _needs_encoder(s)] + [s for s in todo if _needs_encoder(s)]
    submitted = time.perf_counter()
    refs = {}
    for index, spec in enumerate(plan):
        # The run gets its encoder job's {variant: path} (Ray resolves the reference) and
        # picks its own bundle (_run_one, grid.pick_bundle).
        encoder = encoders[_encoder_job(spec)] if _needs_encoder(spec) else None
        refs[run_task.remote(spec, budget, str(out), encoder)] = index
    records: list[dict[str, Any]] = [{} for _ in plan]
    encoder_errors: dict[str, str | None] = {}
    pending = list(refs)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                index = refs[ref]
                spec = plan[index]
                try:
                    record = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    encoder_error = None
                    if _needs_encoder(spec):
                        encoder_error = _encoder_error(
                            ray, _encoder_job(spec), encoders, encoder_errors
                        )
                    wall_s = time.perf_counter() - submitted
                    record = _failure(ray, spec, out, exc, encoder_error, wall_s)
                records[index] = record
                print_record(record)
    except BaseException:
        # Interrupted (Ctrl-C): stop what is still queued or running on a cluster that may
        # outlive this call; the runs resume from their checkpoints next time.
        for ref in pending:
            with contextlib.suppress(Exception):  # a cluster already gone has nothing to stop
                ray.cancel(ref)
        raise
    return records


def _encoder_error(
    ray: Any, task: Any, encoders: dict[Any, Any], cache: dict[Any, str | None]
) -> str | None:
    """The error text of encoder job ``task`` ((task, head objective)) if it failed, else
    None (cached per job)."""
    if task not in cache:
        try:
            ray.get(encoders[task])  # done: a run that waited on it has finished
            cache[task] = None
        except ray.exceptions.RayError as exc:
            cache[task] = _describe(ray, exc)
    return cache[task]


def _failure(
    ray: Any,
    spec: RunSpec,
    out: Path,
    exc: BaseException,
    encoder_error: str | None,
    wall_s: float,
) -> dict[str, Any]:
    """The record of a run that raised, died or never started, like ``_run_one``'s failures.

    ``wall_s`` is the time from submission to the failure as the driver saw it (0 for a run
    whose encoder failed: it never ran). The full error (the remote traceback) goes to the
    run's ``error.txt``, where ``_run_one`` puts its own.
    """
    if encoder_error is not None:
        error, wall_s = f"encoder job of {spec.task} failed: {encoder_error}", 0.0
    else:
        error = _describe(ray, exc)
    run_dir = spec.run_dir(out)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "error.txt").write_text(f"{error}\n\n{exc}\n")
    except OSError as err:  # the record still says what failed
        log.warning("cannot write %s: %s", run_dir / "error.txt", err)
    return {**dataclasses.asdict(spec), "ok": False, "error": error, "wall_s": wall_s}


def _describe(ray: Any, exc: BaseException) -> str:
    """``Type: message`` of the exception a task raised (as ``_run_one`` reports its own), or
    of Ray's error when the task did not raise (its worker or node died)."""
    if isinstance(exc, ray.exceptions.RayTaskError) and exc.cause is not None:
        return f"{type(exc.cause).__name__}: {exc.cause}"
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"
