"""Which agents learn the known-answer toy tasks? Every agent on both, through `hanoiworld train`.

    python experiments/known_answer.py --out runs/known_answer [--agents vqvae] [--tasks ...]

Each run is the command a user types to check learning on a task in a minute or two
(:mod:`hanoiworld_jax.training.known_answer`'s settings, the ones ``tests/test_learning.py``
asserts), e.g.::

    hanoiworld train --agent hanoiworld --task hanoiworld/delayed --preset debug \\
        --env-steps 800 --train-ratio 128.0 --eval-episodes 20 --checkpoint-every 100000 \\
        --agent-config.world-model.lr 0.001 --agent-config.actor-critic.actor-lr 0.001 \\
        --agent-config.actor-critic.critic-lr 0.001 --agent-config.batch-size 16

and the table compares each run's greedy return on 20 held-out episodes with the task's
optimal and uniform-policy returns (a run "learns" at >= max(0.75 x optimal, uniform + margin),
the test's bar). Runs already finished in ``--out`` are read, not rerun.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import gymnasium

import hanoiworld_jax.envs  # noqa: F401  (registers the toy ids)
from hanoiworld_jax.training import known_answer


def run_one(agent: str, task: str, out: Path, seed: int) -> dict:
    run_dir = out / f"{agent}_{task.replace('/', '-')}_seed{seed}"
    summary_path = run_dir / "eval" / "summary.json"
    if not summary_path.exists():
        cmd = [sys.executable, "-m", "hanoiworld_jax.cli", "train", "--seed", str(seed),
               "--run-dir", str(run_dir), "--no-progress",
               *known_answer.cli_args(agent, task)]  # fmt: skip
        print(" ".join(cmd[2:]), flush=True)
        subprocess.run(cmd, check=True, cwd=out)
    summary = json.loads(summary_path.read_text())
    env = gymnasium.make(task).unwrapped
    achieved = summary["reward"]["mean"]
    want = known_answer.bar(task)
    return {
        "agent": agent,
        "task": task,
        "seed": seed,
        "greedy_return": achieved,
        "optimal": env.optimal_return,
        "uniform": env.uniform_return,
        "bar": want,
        "learns": achieved >= want,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/known_answer"))
    parser.add_argument("--agents", nargs="+", default=list(known_answer.LEARNING))
    parser.add_argument("--tasks", nargs="+", default=list(known_answer.TASKS))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [run_one(a, t, args.out.resolve(), args.seed) for t in args.tasks for a in args.agents]
    head = "| agent | task | greedy return | optimal | uniform | bar | learns |"
    lines = [head, "|---" * 7 + "|"]
    for r in rows:
        lines.append(
            f"| {r['agent']} | {r['task']} | {r['greedy_return']:.2f} | {r['optimal']:.2f} | "
            f"{r['uniform']:.2f} | {r['bar']:.2f} | {'yes' if r['learns'] else 'no'} |"
        )
    table = "\n".join(lines)
    (args.out / "known_answer.md").write_text(table + "\n")
    (args.out / "known_answer.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(table)


if __name__ == "__main__":
    main()
