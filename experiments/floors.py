"""The scripted floors: every scripted policy on every task, through the evaluation harness.

    python experiments/floors.py --out docs/floors --workers 2
    python experiments/floors.py --out docs/floors_heldout --seed 100000 --episodes 50 \
        --tasks highway-fast merge-fast roundabout-fast

Each (task, policy) cell runs N episodes on seeds S..S+N-1 (S = ``--seed``, 0 by default; 100 on
the cheap tasks, 20 on highway and roundabout by default). The second command scores the floors
on the held-out seeds that every trained agent's final evaluation uses (``eval_seed`` 100000), so
an agent's row and a floor's compare the same scenarios. Every cell runs with render=False
(scripted policies read the simulator, not the frames; dynamics are the same). One run records
both reward modes. Writes ``<out>/<task>_<policy>/`` per cell, ``<out>/floors.json`` and
``<out>/floors.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

TASK_EPISODES = {
    "highway-fast": 100,
    "merge": 100,
    "merge-fast": 100,
    "roundabout-fast": 100,
    "highway": 20,
    "roundabout": 20,
}
POLICIES = ("random", "idle", "slower", "safe")


def run_cell(task: str, policy: str, episodes: int, out: str, seed: int = 0) -> dict:
    from hanoiworld_jax.evaluation import EvalConfig, run_evaluation

    cfg = EvalConfig(
        task=task, policy=policy, episodes=episodes, seed=seed, out=Path(out), render=False
    )
    return run_evaluation(cfg)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("docs/floors"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--tasks", nargs="*", default=list(TASK_EPISODES))
    parser.add_argument("--policies", nargs="*", default=list(POLICIES))
    parser.add_argument("--episodes", type=int, default=None, help="override every cell's N")
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of every cell's first episode (default 0)"
    )
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cells = [(t, p) for t in args.tasks for p in args.policies]
    start = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        futures = {
            (t, p): pool.submit(
                run_cell,
                t,
                p,
                args.episodes or TASK_EPISODES[t],
                str(args.out / f"{t}_{p}"),
                args.seed,
            )
            for t, p in cells
        }
        summaries = {}
        for (t, p), future in futures.items():
            summaries[(t, p)] = future.result()
            print(f"{t:16s} {p:7s} done ({summaries[(t, p)]['wall_seconds']:.0f} s)", flush=True)
    from hanoiworld_jax.evaluation import markdown_table

    rows = [(t, p, summaries[(t, p)]) for t, p in cells]
    (args.out / "floors.md").write_text(markdown_table(rows))
    (args.out / "floors.json").write_text(
        json.dumps([{"task": t, "policy": p, **s} for t, p, s in rows], indent=1) + "\n"
    )
    print(markdown_table(rows))
    print(f"total {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
