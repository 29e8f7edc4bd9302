"""Pool the held-out evaluations of several runs of one task (e.g. seeds 0..2 of one recipe).

    python experiments/pool_runs.py RUN_DIR [RUN_DIR ...] [--sub eval eval_selected]
        [--floors docs/floors_heldout/floors.json]

For each evaluation folder (``eval/``: the final checkpoint; ``eval_selected/``: the selected
one) prints a Markdown table: one row per run (seed, update, episodes, crashes, collision rate,
paper reward, speed, the greedy policy's action shares where the records counted them, the
crashes that came after an NPC crash was on the road where the env reports it), the
pooled row (mean ± std over all the runs' episodes, with the per-run means) and whether it
meets the learning bar of the task (:func:`hanoiworld_jax.floors.floor_bar`). With
``--floors``, the scripted floors scored on the same seeds are printed below for comparison.
Reads only the run directories' records, so it works on archived runs (``docs/``) too.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from hanoiworld_jax.envs import action_names
from hanoiworld_jax.evaluation import (
    EpisodeRecord,
    action_fractions,
    format_actions,
    format_pm,
    summarize,
)
from hanoiworld_jax.floors import floor_bar

FIELDS = {f.name for f in dataclasses.fields(EpisodeRecord)}


def read_records(path: Path) -> list[EpisodeRecord]:
    """The episode records of an ``episodes.jsonl`` (fields of other versions ignored)."""
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    return [EpisodeRecord(**{k: v for k, v in json.loads(x).items() if k in FIELDS}) for x in lines]


def run_info(run_dir: Path) -> dict[str, Any]:
    """Task and seed from the run's ``config.json``."""
    path = run_dir / "config.json"
    if not path.exists():
        raise SystemExit(f"{run_dir}: no config.json (not a run directory of `hanoiworld train`)")
    train = json.loads(path.read_text())["train"]
    return {"task": train["task"], "seed": train["seed"]}


def _update(run_dir: Path, sub: str) -> str:
    """The update the folder's checkpoint was taken at: the selected one's from its summary,
    the final one's (``eval/``, or a folder whose summary says ``checkpoint: final``) from the
    run's ``timings.json``; ``?`` where neither says."""
    summary = run_dir / sub / "summary.json"
    loaded = json.loads(summary.read_text()) if summary.exists() else {}
    if "selected_update" in loaded:
        return str(loaded["selected_update"])
    timings = run_dir / "timings.json"
    final = sub == "eval" or loaded.get("checkpoint") == "final"  # `hanoiworld evaluate --out`
    if final and timings.exists():
        return str(json.loads(timings.read_text()).get("updates", "?"))
    return "?"


def pool_table(run_dirs: list[Path], sub: str) -> tuple[str, dict[str, Any] | None]:
    """The Markdown table of ``sub`` over the runs, and the pooled summary (None: no run has
    that folder)."""
    infos = [run_info(d) for d in run_dirs]
    tasks = {i["task"] for i in infos}
    if len(tasks) != 1:
        raise SystemExit(f"the runs are of tasks {sorted(tasks)}: pool one task at a time")
    task = tasks.pop()
    lines = [
        f"**{sub}/** ({task})",
        "",
        "| run | seed | update | episodes | crashes | collision rate | reward (paper) | "
        "speed m/s | actions | crashed after an NPC crash |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    pooled: list[EpisodeRecord] = []
    means: list[tuple[float, float]] = []
    for run_dir, info in zip(run_dirs, infos, strict=True):
        path = run_dir / sub / "episodes.jsonl"
        if not path.exists():
            lines.append(f"| {run_dir.name} | {info['seed']} | – | 0 | – | – | – | – | – | – |")
            continue
        records = read_records(path)
        summary = summarize(records)
        counted = records[0].action_counts
        names = None if counted is None else action_names(len(counted), task)
        crashes = sum(bool(r.crashed) for r in records)
        lines.append(
            f"| {run_dir.name} | {info['seed']} | {_update(run_dir, sub)} | {len(records)} | "
            f"{crashes} | {format_pm(summary['collision_rate'])} | "
            f"{format_pm(summary['reward_paper'], 2)} | {format_pm(summary['mean_speed'], 1)} | "
            f"{format_actions(action_fractions(records, names))} | {_after_npc(records, crashes)} |"
        )
        pooled += records
        means.append((summary["collision_rate"]["mean"], summary["reward_paper"]["mean"]))
    if not pooled:
        return "\n".join(lines) + "\n", None
    total = summarize(pooled)
    crashes = sum(bool(r.crashed) for r in pooled)
    per_run = " / ".join(f"{c:.3f}, {r:.2f}" for c, r in means)
    lines.append(
        f"| **pooled** | | | {len(pooled)} | {crashes} | {format_pm(total['collision_rate'])} | "
        f"{format_pm(total['reward_paper'], 2)} | {format_pm(total['mean_speed'], 1)} | | "
        f"{_after_npc(pooled, crashes)} |"
    )
    bar = floor_bar(task)
    lines += ["", f"Per-run means (collision rate, reward): {per_run}."]
    if bar is not None:
        met = bar.met(total["collision_rate"]["mean"], total["reward_paper"]["mean"])
        lines.append(
            f"Learning bar on {task} (collision rate <= 0.05, paper reward >= "
            f"{bar.reward_paper:.2f}): {'**met**' if met else 'not met'} by the pooled row."
        )
    return "\n".join(lines) + "\n", total


def _after_npc(records: list[EpisodeRecord], crashes: int) -> str:
    """How many of the ``crashes`` came after an NPC crash was on the road (highway-env's NPCs
    collide with each other; the roundabout's wrecks), ``k of n`` (``–`` where the records do
    not say)."""
    if any(r.crashed_after_npc_crash is None for r in records):
        return "–"
    return f"{sum(bool(r.crashed_after_npc_crash) for r in records)} of {crashes}"


def floors_table(path: Path, task: str) -> str:
    """The scripted floors of ``task`` in a ``floors.json`` (``experiments/floors.py``)."""
    rows = [r for r in json.loads(path.read_text()) if r["task"] == task]
    if not rows:
        return f"({path} has no floors of {task})\n"
    seeds = rows[0].get("seeds") or []
    first = f", seeds {seeds[0]}..{seeds[-1]}" if seeds else ""
    lines = [
        f"**Scripted floors** ({path}{first})",
        "",
        "| policy | episodes | collision rate | reward (paper) |",
        "|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['policy']} | {r['episodes']} | {format_pm(r['collision_rate'])} | "
            f"{format_pm(r['reward_paper'], 2)} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dirs", nargs="+", type=Path, help="run directories of one task")
    parser.add_argument(
        "--sub",
        nargs="+",
        default=["eval", "eval_selected"],
        help="evaluation folders to pool (default: eval eval_selected)",
    )
    parser.add_argument("--floors", type=Path, default=None, help="a floors.json to print beside")
    args = parser.parse_args(argv)
    for run_dir in args.run_dirs:
        if not run_dir.is_dir():
            parser.error(f"{run_dir} is not a directory")
    if args.floors is not None and not args.floors.exists():
        parser.error(f"--floors {args.floors} does not exist (experiments/floors.py writes one)")
    for sub in args.sub:
        table, _ = pool_table(args.run_dirs, sub)
        print(table)
    if args.floors is not None:
        print(floors_table(args.floors, run_info(args.run_dirs[0])["task"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
