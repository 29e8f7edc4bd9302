"""The paper's experiment: agents x tasks x seeds under one budget, and its tables (host).

``python experiments/paper_grid.py --budget cpu`` runs every (agent, task, seed) through
:func:`hanoiworld_jax.training.train`: the same tasks, frames, actions, reward, env-step
budget, evaluation seeds and protocol for every agent. Then :func:`write_report` writes

- ``results.md``: the paper's two tables (collision rate; average episode reward, paper
  reward) as mean ± std over all evaluation episodes of all seeds, each cell also giving the
  per-seed means (the spread across seeds); then mean speed and success; rows for the
  scripted floors (``docs/floors``) and the paper's published numbers (marked so);
- ``results.json``: the same numbers, per seed too;
- ``learning_curves.png``: training-episode return against env steps, one panel per task, one
  line per agent (mean over seeds of binned returns, band = min..max over seeds).

Runs are resumable: a finished run (``eval/summary.json`` and ``timings.json``:
:func:`hanoiworld_jax.archive.run_finished`) is skipped, an interrupted one continues from its
checkpoint. A failing run is reported and the others go on.

Two backends run the same cells with the same records: ``process`` (default) is a spawn process
pool on this machine, ``jobs`` at a time; ``ray`` makes each run a Ray task on a local or joined
cluster (:mod:`hanoiworld_jax.distributed.grid`, the optional extra; this module never imports
Ray itself, so the single-machine path works without it).

Budgets (:data:`BUDGETS`): ``cpu`` (fast tasks, quick sizes, a reduced budget equal for all
agents) finishes in a few hours on 2 cores; ``quick`` is the quick preset's whole schedule on
the fast tasks (the learning issue's table: 3 seeds, 50 held-out episodes each); ``paper`` is
the paper's (full tasks, 100k env steps for the baselines and 5000 for HanoiWorld, 100
evaluation episodes), for a GPU;
``smoke`` proves the pipeline in a minute.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

AGENTS = ("hanoiworld", "dreamerv3", "vqvae")
"""The paper's three agents (the default rows)."""


@dataclasses.dataclass(frozen=True)
class Variant:
    """What one row of a grid trains: an agent, what it observes and (HanoiWorld) its frozen
    encoder."""

    agent: str
    """``TrainConfig.agent``."""
    obs: str = "frames"
    """``TrainConfig.obs``: frames, or the kinematics control's state features."""
    encoder: str | None = None
    """HanoiWorld's encoder bundle of the task's encoder stage: "trained" (``bundle/``),
    "random" (random backbone and head) or "random_head" (the trained backbone, a random head;
    :mod:`hanoiworld_jax.encoder.ablation`); None for agents without one."""
    head_objective: str = "masked"
    """``TrainConfig.encoder_head_objective``: the encoder stage's head objective."""
    what: str = ""
    """One line for the report."""


VARIANTS: dict[str, Variant] = {
    "hanoiworld": Variant("hanoiworld", encoder="trained", what="the trained encoder bundle"),
    "dreamerv3": Variant("dreamerv3", what="DreamerV3 on pixels"),
    "vqvae": Variant("vqvae", what="VQ-VAE + ConvLSTM + PPO"),
    "hanoiworld-random": Variant(
        "hanoiworld",
        encoder="random",
        what="a randomly initialised frozen encoder (backbone and head) of the same architecture",
    ),  # fmt: skip
    "hanoiworld-random-head": Variant(
        "hanoiworld", encoder="random_head", what="the trained backbone with a random head"
    ),
    "hanoiworld-next": Variant(
        "hanoiworld",
        encoder="trained",
        head_objective="next",
        what="the predictive head (o_t -> the teacher's tokens of o_t+1; not the paper's)",
    ),  # fmt: skip
    "kinematics": Variant(
        "dreamerv3",
        obs="kinematics",
        what="the state-observation control (Kinematics features, no frames)",
    ),  # fmt: skip
}
"""Every row a grid can train, by name (``--agents``): the paper's agents and the encoder
ablation's variants."""

ABLATION = (
    "hanoiworld",
    "hanoiworld-random",
    "hanoiworld-random-head",
    "hanoiworld-next",
    "dreamerv3",
    "kinematics",
)
"""The agent-level encoder ablation (issue 14): does the same RSSM + actor-critic learn better
on the trained encoder's embedding than on a random encoder's, on pixels or on the state?"""


def encoder_jobs(specs: Sequence[RunSpec]) -> dict[tuple[str, str], tuple[str, ...]]:
    """The encoder stages the HanoiWorld cells need: (task, head objective) -> the bundle
    variants of that stage they read. One job per stage, so that a stage is never trained twice
    at once (its ablation bundles derive from its run directory)."""
    jobs: dict[tuple[str, str], set[str]] = {}
    for spec in specs:
        variant = VARIANTS[spec.agent]
        if variant.encoder is not None:
            jobs.setdefault((spec.task, variant.head_objective), set()).add(variant.encoder)
    return {key: tuple(sorted(v)) for key, v in sorted(jobs.items())}


def pick_bundle(spec: RunSpec, encoder: dict[str, str] | str | None) -> str | None:
    """A cell's bundle path from its encoder job's result ({variant: path}), or None."""
    variant = VARIANTS[spec.agent]
    if variant.encoder is None or encoder is None:
        return None
    return encoder if isinstance(encoder, str) else encoder[variant.encoder]


PAPER_TASKS = {"highway": "highway-v0", "merge": "merge-v0", "roundabout": "roundabout-v0"}
"""Our task name -> the paper's column."""

_HIGHWAY, _MERGE, _ROUNDABOUT = "highway", "merge", "roundabout"
PUBLISHED = {
    # The paper's tab:collision_rate and tab:avg_reward (100 episodes, mean ± std). Its agents
    # saw different observations, actions and rewards from ours and from each other.
    "collision_rate": {
        "dreamerv3": {_HIGHWAY: (0.550, 0.497), _MERGE: (0.030, 0.171), _ROUNDABOUT: (0.5, 0.5)},
        "vqvae": {_HIGHWAY: (1.000, 0.000), _MERGE: (0.290, 0.454), _ROUNDABOUT: (0.570, 0.495)},
        "hanoiworld": {_HIGHWAY: (0.2, 0.4), _MERGE: (0.970, 0.170), _ROUNDABOUT: (0.340, 0.473)},
    },
    "reward_paper": {
        "dreamerv3": {
            _HIGHWAY: (51.065, 52.7),
            _MERGE: (41.973, 2.896),
            _ROUNDABOUT: (9.423, 6.171),
        },
        "vqvae": {_HIGHWAY: (3.121, 12.047), _MERGE: (30.114, 11.664), _ROUNDABOUT: (3.826, 4.643)},
        "hanoiworld": {
            _HIGHWAY: (13.163, 23.277),
            _MERGE: (13.48, 5.703),
            _ROUNDABOUT: (9.818, 6.252),
        },
    },
}
"""Published (not reproduced) numbers, by metric, agent and base task."""


@dataclasses.dataclass(frozen=True)
class Budget:
    """One grid: which tasks and seeds, and the schedule every agent gets."""

    tasks: tuple[str, ...]
    preset: str
    """Run preset (sizes and defaults): debug, quick, long, long-x4 or paper."""
    env_steps: dict[str, int]
    """Env steps per agent (``"*"`` for all)."""
    eval_episodes: int
    """Evaluation episodes per run (seed); the tables pool them over seeds."""
    seeds: tuple[int, ...] = (0, 1, 2)
    warmup_steps: int | None = None
    train_ratio: float | None = None

    def steps_for(self, agent: str) -> int:
        return self.env_steps.get(agent, self.env_steps["*"])


BUDGETS: dict[str, Budget] = {
    "smoke": Budget(
        tasks=("highway-fast",),
        preset="debug",
        env_steps={"*": 40},
        eval_episodes=1,
        seeds=(0, 1),
        warmup_steps=20,
    ),
    # Equal for all agents; sized so that 3 agents x 3 tasks x 3 seeds finish in a few hours on
    # the 2-core CPU (two runs at a time).
    "cpu": Budget(
        tasks=("highway-fast", "merge-fast", "roundabout-fast"),
        preset="quick",
        env_steps={"*": 1500},
        eval_episodes=34,
        warmup_steps=300,
        train_ratio=32.0,
    ),
    # The learning issue's table: the quick preset's own schedule (4000 env steps, train ratio
    # 128, evaluation during training) and its 50 held-out episodes per seed, 3 seeds. About
    # 15-25 min per HanoiWorld run with two side by side on 2 cores.
    "quick": Budget(
        tasks=("highway-fast", "merge-fast", "roundabout-fast"),
        preset="quick",
        env_steps={"*": 4000},
        eval_episodes=50,
    ),
    # The long preset's own schedule (8000 env steps, train ratio 256, 3750 updates), 3 seeds,
    # 50 held-out episodes each.
    "long": Budget(
        tasks=("highway-fast", "merge-fast", "roundabout-fast"),
        preset="long",
        env_steps={"*": 8000},
        eval_episodes=50,
    ),
    # The paper's budgets (its section on training): 100k env steps for DreamerV3 and VQ-VAE,
    # 5000 for HanoiWorld; 100 evaluation episodes. Meant for a GPU.
    "paper": Budget(
        tasks=("highway", "merge", "roundabout"),
        preset="paper",
        env_steps={"*": 100_000, "hanoiworld": 5000},
        eval_episodes=100,
    ),
}


def subset(
    budget: Budget, tasks: Sequence[str] | None = None, seeds: Sequence[int] | None = None
) -> Budget:
    """The budget restricted to some of its tasks and seeds (the same schedule for each run).

    A grid run on a subset writes the same run directories as the whole budget would, so the
    rest can be added later to the same ``--out`` and the report grows with it.

    Raises:
        ValueError: a task or seed the budget does not have, or an empty selection.
    """
    if tasks is not None:
        unknown = [t for t in tasks if t not in budget.tasks]
        if unknown or not tasks:
            raise ValueError(
                f"tasks {list(unknown) or 'none'} not in this budget; choose from {budget.tasks}"
            )
        budget = dataclasses.replace(budget, tasks=tuple(tasks))
    if seeds is not None:
        if not seeds or any(s < 0 for s in seeds):
            raise ValueError(f"seeds must be non-negative integers, got {list(seeds)}")
        budget = dataclasses.replace(budget, seeds=tuple(seeds))
    return budget


@dataclasses.dataclass(frozen=True)
class RunSpec:
    agent: str
    task: str
    seed: int

    def run_dir(self, out: Path) -> Path:
        return Path(out) / "runs" / f"{self.agent}_{self.task}_seed{self.seed}"


def train_config(spec: RunSpec, budget: Budget, out: Path, encoder: Path | None = None):
    """The TrainConfig of one grid cell (resuming it if it has checkpoints)."""
    from hanoiworld_jax.training import TrainConfig

    run_dir = spec.run_dir(out)
    variant = VARIANTS[spec.agent]
    return TrainConfig(
        agent=variant.agent,  # type: ignore[arg-type]
        obs=variant.obs,  # type: ignore[arg-type]
        encoder_head_objective=variant.head_objective,  # type: ignore[arg-type]
        task=spec.task,
        preset=budget.preset,  # type: ignore[arg-type]
        seed=spec.seed,
        encoder=encoder,
        run_dir=run_dir,
        resume=(run_dir / "checkpoints").exists(),
        env_steps=budget.steps_for(spec.agent),
        warmup_steps=budget.warmup_steps,
        train_ratio=budget.train_ratio,
        eval_episodes=budget.eval_episodes,
        progress=False,
    )


def is_done(spec: RunSpec, out: Path) -> bool:
    from hanoiworld_jax.archive import run_finished

    return run_finished(spec.run_dir(out))


def _run_one(
    spec: RunSpec, budget: Budget, out: str, encoder: dict[str, str] | str | None
) -> dict[str, Any]:
    """Worker: one training run; returns a status record (never raises). ``encoder``: the
    cell's encoder job's ``{variant: path}`` (or the bundle path itself)."""
    encoder = pick_bundle(spec, encoder)
    from hanoiworld_jax.runlock import RunLock, RunLockedError
    from hanoiworld_jax.training import train

    run_dir = spec.run_dir(Path(out))
    if run_dir.exists() and not (run_dir / "checkpoints").exists():
        # Died before its first checkpoint: start it afresh, unless a live process (another
        # grid on the same --out) is training it right now.
        try:
            with RunLock(run_dir):
                shutil.rmtree(run_dir)
        except RunLockedError as exc:
            return {**dataclasses.asdict(spec), "ok": False, "error": str(exc), "wall_s": 0.0}
    run_dir.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(run_dir / "grid.log")
    logging.getLogger().addHandler(handler)
    logging.getLogger().setLevel(logging.INFO)
    logging.getLogger("absl").setLevel(logging.WARNING)  # orbax's per-save INFO lines
    start = time.perf_counter()
    try:
        cfg = train_config(spec, budget, Path(out), Path(encoder) if encoder else None)
        train(cfg)
        status = {"ok": True}
    except Exception as exc:  # a failing run is reported; the grid goes on
        (run_dir / "error.txt").write_text(traceback.format_exc())
        status = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
    finally:
        logging.getLogger().removeHandler(handler)
    return {**dataclasses.asdict(spec), **status, "wall_s": time.perf_counter() - start}


def _encoder_for(
    task: str,
    budget: Budget,
    head_objective: str = "masked",
    variants: Sequence[str] = ("trained",),
) -> dict[str, str]:
    """Worker: a task's HanoiWorld encoder stage (trained once, seed 0, cached) and the bundles
    the cells read: ``{"trained": path}``, with the ablation bundles derived from the stage's
    run directory when ``variants`` asks for them (:mod:`hanoiworld_jax.encoder.ablation`)."""
    from hanoiworld_jax.training import TrainConfig, resolve_encoder

    cfg = TrainConfig(
        agent="hanoiworld", task=task, preset=budget.preset, seed=0, progress=False,  # type: ignore[arg-type]
        encoder_head_objective=head_objective,  # type: ignore[arg-type]
    )  # fmt: skip
    # Absolute: the bundle is cached under this worker's working directory, which need not be
    # the one of the worker that trains the runs (another node of a Ray cluster).
    trained = resolve_encoder(cfg).resolve()
    bundles = {"trained": str(trained)}
    wanted = [v for v in variants if v != "trained"]
    if wanted:
        from hanoiworld_jax.encoder.ablation import write_ablation_bundles

        paths = {v: trained.parent / f"bundle_{v}" for v in wanted}
        if not all((path / "bundle.json").exists() for path in paths.values()):
            paths = write_ablation_bundles(trained.parent)
        bundles.update({v: str(Path(paths[v]).resolve()) for v in wanted})
    return bundles


BACKENDS = ("process", "ray")
"""Where :func:`run_grid` runs the cells: a local process pool, or tasks on a Ray cluster."""

_AGENT_ORDER = {"dreamerv3": 0, "vqvae": 1, "hanoiworld": 2}
"""Submission order: longest runs (DreamerV3) first, HanoiWorld (waits for its encoder) last."""


def plan_grid(
    budget: Budget, out: Path, agents: Sequence[str] = AGENTS
) -> tuple[list[RunSpec], list[RunSpec]]:
    """Every cell of the grid, and the unfinished ones in submission order (both backends).

    Raises:
        ValueError: an agent not in :data:`AGENTS`.
    """
    for agent in agents:
        if agent not in VARIANTS:
            raise ValueError(f"unknown agent {agent!r}; choose from {tuple(VARIANTS)}")
    specs = [
        RunSpec(agent, task, seed)
        for agent in sorted(agents, key=lambda a: _AGENT_ORDER[VARIANTS[a].agent])
        for task in budget.tasks
        for seed in budget.seeds
    ]
    todo = [s for s in specs if not is_done(s, out)]
    log.info("%d of %d runs to do", len(todo), len(specs))
    return specs, todo


def print_record(record: dict[str, Any]) -> None:
    """The one status line of a finished (or failed) run."""
    state = "done" if record["ok"] else f"FAILED ({record['error']})"
    print(
        f"{record['agent']:10s} {record['task']:16s} seed {record['seed']}: {state} "
        f"in {record['wall_s']:.0f} s",
        flush=True,
    )


def write_status(out: Path, records: list[dict[str, Any]]) -> None:
    """``<out>/grid_status.json``: this invocation's records, in submission order."""
    (Path(out) / "grid_status.json").write_text(json.dumps(records, indent=1))


def run_grid(
    budget: Budget,
    out: Path,
    *,
    agents: Sequence[str] = AGENTS,
    jobs: int = 2,
    run_fn: Callable[..., dict[str, Any]] = _run_one,
    encoder_fn: Callable[..., dict[str, str]] = _encoder_for,
    backend: str = "process",
    ray_address: str | None = None,
    cpus_per_run: int = 1,
    after_run: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Runs every unfinished (agent, task, seed) of the grid, ``jobs`` at a time.

    HanoiWorld's frozen encoder is trained once per task (seed 0, cached under
    ``runs/encoders/``) and shared by its seeds: the seeds vary the agent, not the encoder.
    Longest runs (DreamerV3) are started first. Returns the status records (also written to
    ``<out>/grid_status.json``).

    Args:
        budget: the grid's tasks, seeds and schedule.
        out: the grid directory (``runs/<agent>_<task>_seed<s>/``, ``grid_status.json``).
        agents: which of :data:`AGENTS` to run.
        jobs: runs at a time (process backend; Ray runs as many as the cluster's resources
            allow).
        run_fn, encoder_fn: the workers (stand-ins in tests); module-level, so that a spawned
            process or a Ray worker can unpickle them.
        backend: ``"process"`` (a spawn process pool here) or ``"ray"``
            (:func:`hanoiworld_jax.distributed.grid.run_grid_ray`).
        ray_address: the cluster to join (backend ``"ray"``; None starts a local one).
        cpus_per_run: CPUs each Ray task declares (backend ``"ray"``).
        after_run: called with each run's status record as it is collected (process
            backend; e.g. :func:`hanoiworld_jax.archive.archive_run` of a finished run).

    Raises:
        ValueError: an unknown agent or backend, or a Ray option with the process backend.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose from {BACKENDS}")
    if backend == "ray":
        if after_run is not None:
            raise ValueError("after_run needs the process backend (Ray returns at the end)")
        # Imported here: only the Ray backend may load Ray (the optional extra).
        from hanoiworld_jax.distributed.grid import run_grid_ray

        return run_grid_ray(
            budget,
            out,
            agents=agents,
            address=ray_address,
            cpus_per_run=cpus_per_run,
            run_fn=run_fn,
            encoder_fn=encoder_fn,
        )
    if ray_address is not None:
        raise ValueError("ray_address joins a Ray cluster: it needs backend='ray'")
    if cpus_per_run != 1:
        raise ValueError("cpus_per_run is a Ray task's CPUs: it needs backend='ray' (use jobs)")
    out = Path(out)
    specs, todo = plan_grid(budget, out, agents)
    out.mkdir(parents=True, exist_ok=True)
    records: list[dict[str, Any]] = []
    context = get_context("spawn")  # fresh interpreters: JAX state is not fork-safe
    with ProcessPoolExecutor(jobs, mp_context=context) as pool:
        jobs_needed = encoder_jobs(todo)
        enc_futures = {
            key: pool.submit(encoder_fn, key[0], budget, key[1], variants)
            for key, variants in jobs_needed.items()
        }
        has_encoder = [s for s in todo if VARIANTS[s.agent].encoder is not None]
        futures = [
            pool.submit(run_fn, s, budget, str(out), None) for s in todo if s not in has_encoder
        ]
        encoders = {key: future.result() for key, future in enc_futures.items()}
        futures += [
            pool.submit(
                run_fn,
                s,
                budget,
                str(out),
                pick_bundle(s, encoders[s.task, VARIANTS[s.agent].head_objective]),
            )  # fmt: skip
            for s in has_encoder
        ]
        for future in futures:
            record = future.result()
            records.append(record)
            print_record(record)
            if after_run is not None:
                after_run(record)
    write_status(out, records)
    return records


# --------------------------------------------------------------------------------------------
# Aggregation


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a torn last line
    return rows


def _stats(values: Sequence[float]) -> dict[str, float]:
    array = np.asarray(values, np.float64)
    return {"mean": float(array.mean()), "std": float(array.std()), "n": int(array.size)}


METRICS = {
    "collision_rate": lambda e: float(e["crashed"]),
    "reward_paper": lambda e: float(e["reward_paper"]),
    "mean_speed": lambda e: float(e["mean_speed"]),
    "success_rate": lambda e: float(e["success"]),
}
"""Per-episode values the tables report."""


SELECTED = " (selected)"
"""Suffix of an agent's row of its selected checkpoints (the best curve point of each run,
:mod:`hanoiworld_jax.training.selection`), evaluated on the same seeds as the final ones."""


def _episodes_file(run_dir: Path, selected: bool) -> Path | None:
    """A finished run's final evaluation records, or its selected checkpoint's: those of
    ``eval_selected/``, or of ``eval/`` when the selected checkpoint is the final one (the
    run then has ``selected/``, or its archive ``selected.json``, and no ``eval_selected/``);
    None when there are none."""
    from hanoiworld_jax.training.selection import SELECTED_EVAL_DIR, has_selected

    final = run_dir / "eval" / "episodes.jsonl"
    if not final.exists():
        return None
    if not selected:
        return final
    chosen = run_dir / SELECTED_EVAL_DIR / "episodes.jsonl"
    if chosen.exists():
        return chosen
    return final if has_selected(run_dir) else None


def collect_results(budget: Budget, out: Path, agents: Sequence[str] = AGENTS) -> dict[str, Any]:
    """Pooled and per-seed statistics of every finished (agent, task).

    Returns ``{agent: {task: {"seeds": [...], "episodes": n, metric: {"mean", "std", "n",
    "per_seed": [...]}}}}``, and under ``agent + SELECTED`` the same of the runs' selected
    checkpoints; cells with no finished run are absent.
    """
    results: dict[str, Any] = {}
    for agent, selected in ((a, s) for a in agents for s in (False, True)):
        for task in budget.tasks:
            per_seed: dict[int, list[dict[str, Any]]] = {}
            for seed in budget.seeds:
                path = _episodes_file(RunSpec(agent, task, seed).run_dir(out), selected)
                if path is not None:
                    per_seed[seed] = _read_jsonl(path)
            if not per_seed:
                continue
            cell: dict[str, Any] = {
                "seeds": sorted(per_seed),
                "episodes": sum(len(v) for v in per_seed.values()),
            }
            for name, get in METRICS.items():
                pooled = [get(e) for eps in per_seed.values() for e in eps]
                cell[name] = {
                    **_stats(pooled),
                    "per_seed": [
                        float(np.mean([get(e) for e in per_seed[s]])) for s in sorted(per_seed)
                    ],
                }
            results.setdefault(agent + SELECTED if selected else agent, {})[task] = cell
    return results


def load_floors(floors_path: Path, tasks: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Scripted floors ``{policy: {task: summary}}`` from ``floors.json`` (paper reward mode)."""
    if not Path(floors_path).exists():
        return {}
    floors: dict[str, dict[str, Any]] = {}
    for row in json.loads(Path(floors_path).read_text()):
        if row["task"] in tasks and row.get("reward_mode", "paper") == "paper":
            floors.setdefault(row["policy"], {})[row["task"]] = row
    return floors


def _base_task(task: str) -> str:
    return task.removesuffix("-fast")


def _cell(stat: dict[str, Any] | None, digits: int, seeds: bool = True) -> str:
    if stat is None:
        return "–"
    text = f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"
    if seeds and stat.get("per_seed") and len(stat["per_seed"]) > 1:
        text += " (seeds " + " / ".join(f"{v:.{digits}f}" for v in stat["per_seed"]) + ")"
    return text


def markdown_tables(
    results: dict[str, Any],
    budget: Budget,
    floors: dict[str, dict[str, Any]] | None = None,
    agents: Sequence[str] = AGENTS,
) -> str:
    """The paper's two tables plus speed/success, as Markdown."""
    floors = floors or {}
    header = "| agent | " + " | ".join(budget.tasks) + " |\n|---|" + "---|" * len(budget.tasks)
    sections = []
    for metric, title, digits in (
        ("collision_rate", "Collision rate", 3),
        ("reward_paper", "Average episode reward (paper reward)", 2),
        ("mean_speed", "Mean speed (m/s)", 1),
        ("success_rate", "Success rate", 2),
    ):
        rows = [f"**{title}** (mean ± std over all evaluation episodes of all seeds)", "", header]
        for agent in [n for a in agents for n in (a, a + SELECTED) if n == a or n in results]:
            cells = [
                _cell(results.get(agent, {}).get(t, {}).get(metric), digits) for t in budget.tasks
            ]
            rows.append(f"| {agent} | " + " | ".join(cells) + " |")
        for policy in ("random", "idle", "slower", "safe"):
            if policy in floors:
                cells = [
                    _cell(floors[policy].get(t, {}).get(metric), digits, False)
                    for t in budget.tasks
                ]
                rows.append(f"| floor: {policy} | " + " | ".join(cells) + " |")
        if metric in PUBLISHED:
            for agent in (a for a in agents if a in PUBLISHED[metric]):
                pub = PUBLISHED[metric][agent]
                cells = []
                for t in budget.tasks:
                    value = pub.get(_base_task(t))
                    cells.append(f"{value[0]:.{digits}f} ± {value[1]:.{digits}f}" if value else "–")
                rows.append(f"| *published: {agent}* | " + " | ".join(cells) + " |")
        sections.append("\n".join(rows))
    sections.append(bar_table(results, budget, agents))
    return "\n\n".join(sections) + "\n"


def bar_table(results: dict[str, Any], budget: Budget, agents: Sequence[str] = AGENTS) -> str:
    """Whether each agent's pooled evaluation meets the learning bar of each task (collision
    rate <= 0.05 and paper reward >= 0.95 x the best scripted floor's), as Markdown."""
    from hanoiworld_jax.floors import floor_bar

    header = "| agent | " + " | ".join(budget.tasks) + " |\n|---|" + "---|" * len(budget.tasks)
    rows = [
        "**Learning bar** (pooled over the seeds listed: collision rate <= 0.05 and paper "
        "reward >= 0.95 x the best scripted floor's)",
        "",
        header,
    ]
    for agent in [n for a in agents for n in (a, a + SELECTED) if n in results]:
        cells = []
        for task in budget.tasks:
            cell, bar = results[agent].get(task), floor_bar(task)
            if cell is None or bar is None:
                cells.append("–")
                continue
            cr, reward = cell["collision_rate"]["mean"], cell["reward_paper"]["mean"]
            verdict = "**met**" if bar.met(cr, reward) else "not met"
            seeds = "/".join(str(s) for s in cell["seeds"])
            cells.append(f"{verdict} (seeds {seeds}; bar {bar.reward_paper:.2f})")
        rows.append(f"| {agent} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def learning_curves(
    budget: Budget, out: Path, path: Path, agents: Sequence[str] = AGENTS, bins: int = 12
) -> Path:
    """One panel per task: training-episode return vs env steps, one line per agent."""
    from hanoiworld_jax.report import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(1, len(budget.tasks), figsize=(5.0 * len(budget.tasks), 3.8))
    axes = np.atleast_1d(axes)
    top = max(budget.steps_for(a) for a in agents)
    edges = np.linspace(0, top, bins + 1)
    centres = 0.5 * (edges[1:] + edges[:-1])
    for ax, task in zip(axes, budget.tasks, strict=True):
        for agent in agents:
            curves = []
            for seed in budget.seeds:
                metrics = RunSpec(agent, task, seed).run_dir(out) / "metrics.jsonl"
                if not metrics.exists():
                    continue
                eps = [r for r in _read_jsonl(metrics) if r.get("kind") == "episode"]
                xs = np.asarray([r["step"] for r in eps], float)
                ys = np.asarray([r["return"] for r in eps], float)
                which = np.digitize(xs, edges) - 1
                curves.append(
                    [ys[which == b].mean() if np.any(which == b) else np.nan for b in range(bins)]
                )
            if not curves:
                continue
            curves_arr = np.asarray(curves)
            with warnings.catch_warnings():  # bins without an episode in any seed are NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(curves_arr, axis=0)
                low, high = np.nanmin(curves_arr, 0), np.nanmax(curves_arr, 0)
            ax.plot(centres, mean, lw=1.8, marker=".", label=f"{agent} ({len(curves)} seeds)")
            ax.fill_between(centres, low, high, alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("env steps")
        ax.set_ylabel("training episode return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _curve_records(run_dir: Path) -> list[dict[str, Any]]:
    """A run's learning-curve records (``kind: "eval"``, one per evaluation during training)."""
    metrics = run_dir / "metrics.jsonl"
    if not metrics.exists():
        return []
    return [r for r in _read_jsonl(metrics) if r.get("kind") == "eval"]


_CURVE_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


def heldout_curves(
    budget: Budget, out: Path, path: Path, agents: Sequence[str] = AGENTS
) -> Path | None:
    """The held-out learning curves: per task, paper reward (top) and collision rate (bottom)
    of the greedy evaluations during training against env steps, one line per agent (the mean
    over seeds at each evaluation), band = min..max over seeds, the bar dotted. None when no
    run has curve records."""
    from hanoiworld_jax.floors import floor_bar
    from hanoiworld_jax.report import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(
        2, len(budget.tasks), figsize=(5.0 * len(budget.tasks), 6.4), squeeze=False, sharex="col"
    )
    drawn = False
    for col, task in enumerate(budget.tasks):
        top, bottom = axes[0, col], axes[1, col]
        for index, agent in enumerate(agents):
            per_seed = [_curve_records(RunSpec(agent, task, s).run_dir(out)) for s in budget.seeds]
            per_seed = [c for c in per_seed if c]
            if not per_seed:
                continue
            drawn = True
            points = min(len(c) for c in per_seed)  # the evaluations every seed has made
            steps = np.mean([[r["step"] for r in c[:points]] for c in per_seed], axis=0)
            for ax, key in ((top, "reward_paper"), (bottom, "collision_rate")):
                values = np.asarray([[r[key] for r in c[:points]] for c in per_seed], float)
                label = f"{agent} ({len(per_seed)} seeds)" if ax is top else None
                # Hollow markers of a shape per agent: rows whose seed means coincide (common
                # at 5 curve episodes) stay visible on top of each other.
                marker = _CURVE_MARKERS[index % len(_CURVE_MARKERS)]
                ax.plot(steps, values.mean(0), marker=marker, mfc="none", ms=6, lw=1.6,
                        color=f"C{index}", label=label)  # fmt: skip
                ax.fill_between(steps, values.min(0), values.max(0), color=f"C{index}", alpha=0.15)
        bar = floor_bar(task)
        if bar is not None:
            top.axhline(bar.reward_paper, color="k", ls=":", lw=1, label="bar")
            bottom.axhline(bar.collision_rate, color="k", ls=":", lw=1)
        top.set_title(task)
        top.set_ylabel("held-out paper reward")
        bottom.set_ylabel("held-out collision rate")
        bottom.set_xlabel("env steps")
        bottom.set_ylim(-0.05, 1.05)
        top.legend(fontsize=7)
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
    if drawn:
        fig.tight_layout()
        fig.savefig(path, dpi=110)
    plt.close(fig)
    return path if drawn else None


def steps_to_bar_table(budget: Budget, out: Path, agents: Sequence[str] = AGENTS) -> str:
    """Sample efficiency as Markdown: per agent and task, each seed's env steps at which the
    held-out curve first met the learning bar and held it at the next evaluation
    (:func:`hanoiworld_jax.floors.time_to_floor`), or "not reached" with the closest point."""
    from hanoiworld_jax.floors import floor_bar, time_to_floor

    header = "| agent | " + " | ".join(budget.tasks) + " |\n|---|" + "---|" * len(budget.tasks)
    rows = [
        "**Env steps to the learning bar** (per seed: the first evaluation during training that "
        "meets it and whose next evaluation meets it too; else the closest point's collision "
        "rate / paper reward)",
        "",
        header,
    ]
    for agent in agents:
        cells, any_run = [], False
        for task in budget.tasks:
            bar, seeds = floor_bar(task), []
            for seed in budget.seeds:
                curve = _curve_records(RunSpec(agent, task, seed).run_dir(out))
                if not curve or bar is None:
                    continue
                any_run = True
                found = time_to_floor(curve, bar)
                seeds.append(
                    f"s{seed} {found['env_steps_to_floor']}"
                    if found["reached"]
                    else f"s{seed} not reached ({found['best_collision_rate']:.2f} / "
                    f"{found['best_reward_paper']:.1f})"
                )
            cells.append("; ".join(seeds) if seeds else "–")
        if any_run:
            rows.append(f"| {agent} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


ONE_ACTION = 0.95
"""Share of the greedy steps above which the diagnostics call a policy "always <action>"."""
UNIFORM_MARGIN = 0.01
"""An actor whose entropy ends within this of ln |A| (the uniform policy's) has not moved."""


def action_mix(fractions: dict[str, float] | None) -> str:
    """A greedy evaluation's actions in words: ``always SLOWER`` when one action takes at least
    :data:`ONE_ACTION` of the steps, else each action of at least 5 % by share
    (``SLOWER 63 %, LANE_RIGHT 34 %``); ``–`` without a record (continuous actions)."""
    if not fractions:
        return "–"
    ranked = sorted(fractions.items(), key=lambda item: -item[1])
    name, top = ranked[0]
    if top >= ONE_ACTION:
        return f"always {name}"
    return ", ".join(f"{n} {100 * share:.0f} %" for n, share in ranked if share >= 0.05)


def run_diagnostics(run_dir: Path) -> dict[str, Any] | None:
    """What a finished run learned, from its records: the actor's entropy at its last train
    record (``actor/entropy``, or PPO's ``ppo/entropy``) and the number of discrete actions
    (ln of it is the uniform policy's entropy), the final and selected greedy evaluations'
    action fractions (``eval*/summary.json``; ``selected`` is ``"final"`` where the selected
    checkpoint is the final one) and the reward head's calibration on the newest
    replayed steps (``reward_calibration.json``, which :mod:`hanoiworld_jax.archive` writes,
    else ``reward_calibration.npz``; :func:`hanoiworld_jax.training.curves.calibration_summary`).
    None for a run without a final evaluation."""
    run_dir = Path(run_dir)
    try:
        final = json.loads((run_dir / "eval" / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    entropy = None
    metrics = run_dir / "metrics.jsonl"
    if metrics.exists():
        for record in _read_jsonl(metrics):
            if record.get("kind") == "train":
                value = record.get("actor/entropy", record.get("ppo/entropy"))
                entropy = value if value is not None else entropy
    fractions = final.get("action_fractions")
    out: dict[str, Any] = {
        "entropy": entropy,
        "actions": len(fractions) if fractions else None,
        "final": fractions,
        "selected": None,
        "selected_update": None,
        "calibration": None,
    }
    try:
        selected = json.loads((run_dir / "eval_selected" / "summary.json").read_text())
        out["selected"] = selected.get("action_fractions")
        out["selected_update"] = selected.get("selected_update")
    except (OSError, ValueError):
        from hanoiworld_jax.training.selection import has_selected, selected_update

        if has_selected(run_dir):  # the selected checkpoint is the final one
            out["selected"] = "final"
            out["selected_update"] = selected_update(run_dir)
    if (run_dir / "reward_calibration.json").exists():
        out["calibration"] = json.loads((run_dir / "reward_calibration.json").read_text())
    elif (run_dir / "reward_calibration.npz").exists():
        from hanoiworld_jax.training.curves import calibration_summary

        with np.load(run_dir / "reward_calibration.npz") as data:
            out["calibration"] = calibration_summary(dict(data))
    return out


def diagnostics_table(budget: Budget, out: Path, agents: Sequence[str] = AGENTS) -> str:
    """Markdown: for every finished run, the checks to make before believing its row (a table
    whose actor did not move measures nothing): the actor's entropy at the end against the
    uniform policy's ln |A| (flagged "uniform" within :data:`UNIFORM_MARGIN`), the final and
    selected greedy evaluations' actions (:func:`action_mix`), and the reward head's correlation
    with the observed reward and its mean prediction at terminal (crash) steps against the
    observed reward there."""
    rows = [
        "**What each run learned** (before believing a row: the actor's entropy at the end of "
        "training against the uniform policy's ln |A|; the greedy final and selected evaluations' "
        'actions, "always X" at ≥ 95 % of the steps; the reward head on the newest replayed '
        "steps: correlation with the observed reward, and at terminal steps its mean prediction "
        "→ the observed mean)",
        "",
        "| agent | task | seed | entropy (ln \\|A\\|) | final: actions | selected (update): "
        "actions | reward head: corr.; at terminals predicted → observed |",
        "|---|---|---|---|---|---|---|",
    ]
    found = False
    for agent in agents:
        for task in budget.tasks:
            for seed in budget.seeds:
                diag = run_diagnostics(RunSpec(agent, task, seed).run_dir(out))
                if diag is None:
                    continue
                found = True
                entropy, n = diag["entropy"], diag["actions"]
                if entropy is None:
                    ent = "–"
                elif n:
                    uniform = float(np.log(n))
                    flag = " **uniform**" if entropy >= uniform - UNIFORM_MARGIN else ""
                    ent = f"{entropy:.2f} ({uniform:.2f}){flag}"
                else:
                    ent = f"{entropy:.2f}"
                if diag["selected"] is None:
                    sel = "–"
                elif diag["selected"] == "final":
                    update = diag["selected_update"]
                    sel = "the final" if update is None else f"({update}) the final"
                else:
                    sel = f"({diag['selected_update']}) {action_mix(diag['selected'])}"
                cal = diag["calibration"]
                if cal is None:
                    head = "–"
                else:
                    head = f"{cal['corr']:.2f}"
                    if cal.get("terminal_steps"):
                        head += f"; {cal['pred_at_terminal']:+.2f} → {cal['obs_at_terminal']:+.2f}"
                rows.append(
                    f"| {agent} | {task} | {seed} | {ent} | {action_mix(diag['final'])} | {sel} "
                    f"| {head} |"
                )
    return "\n".join(rows) if found else ""


def write_report(
    budget_name: str,
    out: Path,
    *,
    agents: Sequence[str] = AGENTS,
    floors_path: Path = Path("docs/floors/floors.json"),
    command: str | None = None,
    budget: Budget | None = None,
) -> Path:
    """results.md, results.json and learning_curves.png under ``out``.

    ``budget`` (default ``BUDGETS[budget_name]``) is the grid as run, e.g. a :func:`subset`.
    """
    budget = budget or BUDGETS[budget_name]
    out = Path(out)
    results = collect_results(budget, out, agents)
    floors = load_floors(floors_path, budget.tasks)
    learning_curves(budget, out, out / "learning_curves.png", agents)
    heldout = heldout_curves(budget, out, out / "heldout_curves.png", agents)
    wall = {}
    for agent in agents:
        for task in budget.tasks:
            for seed in budget.seeds:
                timings = RunSpec(agent, task, seed).run_dir(out) / "timings.json"
                if timings.exists():
                    wall.setdefault(agent, []).append(sum(
                        v for k, v in json.loads(timings.read_text()).items()
                        if k in ("collect", "train", "sample", "checkpoint")
                    ))  # fmt: skip
    steps = ", ".join(f"{a} {budget.steps_for(a)}" for a in agents)
    first = 100_000
    lines = [
        f"# Paper grid: budget `{budget_name}`",
        "",
        f"Command: `{command}`" if command else "",
        "",
        f"Tasks {', '.join(budget.tasks)}; seeds {', '.join(map(str, budget.seeds))}; preset "
        f"`{budget.preset}`; env steps per run: {steps}"
        + (f"; random warm-up {budget.warmup_steps}" if budget.warmup_steps is not None else "")
        + (f"; train ratio {budget.train_ratio:g}" if budget.train_ratio else "")
        + f". Evaluation: {budget.eval_episodes} greedy episodes per run on held-out seeds "
        f"{first}..{first + budget.eval_episodes - 1} (the same scenarios for every agent and "
        "seed), paper reward. Cells: mean ± std over all episodes of all seeds, then each seed's "
        "mean. Floors: scripted policies from `docs/floors` (seeds 0..N-1, not the held-out "
        "seeds). *Published* rows: the paper's tables for highway-v0 / merge-v0 / roundabout-v0 "
        "(its agents saw other observations, actions and rewards; not reproduced here).",
        "",
        markdown_tables(results, budget, floors, agents),
        "Training wall time per run (collect + train + sample + checkpoint, seconds): "
        + "; ".join(
            f"{a} {np.mean(v):.0f} (min {np.min(v):.0f}, max {np.max(v):.0f})"
            for a, v in wall.items()
        )
        + ".",
        "",
        steps_to_bar_table(budget, out, agents),
        "",
        diagnostics_table(budget, out, agents),
        "",
        "Learning curves: `learning_curves.png` (training episodes)"
        + (
            ", `heldout_curves.png` (held-out greedy evaluations during training)"
            if heldout
            else ""
        )
        + ".",
        "",
    ]
    variants = [a for a in agents if a not in AGENTS]
    if variants:
        lines += ["Rows: " + "; ".join(f"`{a}`: {VARIANTS[a].what}" for a in agents) + ".", ""]
    (out / "results.json").write_text(
        json.dumps({"budget": budget_name, "results": results}, indent=1)
    )
    path = out / "results.md"
    path.write_text("\n".join(lines))
    return path
