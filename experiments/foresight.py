"""Does a run's world model foresee its agent's crashes, k decisions ahead?

The actor-critic learns only in imagination: if the world model, started from the real
posterior k decisions before a crash and rolled forward under the actions the agent really
took, predicts continue ~1 at the crash step, the actor has no reason to avoid it. k = 0 is
the posterior's own reading of the crash step (it has seen the crash: the heads should know).

For each held-out episode the run's own evaluation crashed in (``<run>/<sub>/episodes.jsonl``), this
replays the episode under the greedy policy (``imagine.record_episode``: the evaluation's
episode again, usually: a replay that no longer crashes is listed and not counted), computes
the posterior states, and from every step t0 rolls the prior k steps
open-loop under the real actions (the prior's mode z, as ``hanoiworld imagine``). It reports,
per k, the continue probability and the reward the heads give the crash step (rolled from k
before it) and, as the false-alarm side, the mean and 5th percentile of the continue probability
at the other steps of the same episodes (also rolled k steps).

Run::

    python experiments/foresight.py --run-dir RUN [--checkpoint final] [--sub eval] \\
        [--ks 0 1 2 3] [--out RUN/foresight.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np


def rolled_heads(
    agent: Any, world_model: Any, states: Any, action: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """The heads at each step t >= k, predicted from the posterior state at t - k by k prior
    (mode) steps under the real actions a_{t-k} .. a_{t-1}; k = 0: on the posterior itself.

    Args:
        states: posterior states, leading [1, T].
        action: [T] (or [T, A]) the episode's actions, a_t chosen at o_t.
        k: steps rolled, >= 0.

    Returns:
        (continue probability [T - k], reward mean [T - k]); entry i is step i + k.
    """
    import jax
    import jax.numpy as jnp

    from hanoiworld_jax.nets.rssm import RSSM
    from hanoiworld_jax.training.imagine import _heads, _open_loop

    steps = len(action)
    if not 0 <= k < steps:
        raise ValueError(f"k must be in [0, {steps - 1}] for a {steps}-step episode, got {k}")
    if k == 0:
        reward, cont = _heads(agent, world_model, RSSM.features(states)[0])
        return np.asarray(cont), np.asarray(reward)
    starts = jax.tree.map(lambda x: x[0, : steps - k], states)
    windows = np.stack([action[t0 : t0 + k] for t0 in range(steps - k)])
    feats = _open_loop(agent, world_model, starts, jnp.asarray(windows))
    reward, cont = _heads(agent, world_model, feats[:, k - 1])
    return np.asarray(cont), np.asarray(reward)


def foresight(run_dir: Path, checkpoint: str, sub: str, ks: list[int]) -> dict[str, Any]:
    """The per-crash and pooled numbers (module doc) of one run's checkpoint."""
    import jax

    from hanoiworld_jax.envs import make_agent_env
    from hanoiworld_jax.training.imagine import _posterior_features, record_episode
    from hanoiworld_jax.training.run_eval import load_trained_agent

    records = [json.loads(line) for line in (run_dir / sub / "episodes.jsonl").open()]
    crash_seeds = [int(r["seed"]) for r in records if r.get("crashed")]
    trained = load_trained_agent(run_dir, checkpoint)
    cfg = trained.train_cfg
    env = make_agent_env(
        cfg.task, reward=cfg.reward, action=cfg.action, action_repeat=cfg.action_repeat
    )
    world_model = trained.state.params["world_model"]
    per_crash, others = [], {k: [] for k in ks}
    for seed in crash_seeds:
        episode = record_episode(trained, env, seed, None)
        steps = len(episode["reward"])
        row: dict[str, Any] = {
            "seed": seed,
            "steps": steps,
            "crashed_again": bool(episode["is_terminal"][-1]),
            "after_npc_crash": next(
                (r.get("crashed_after_npc_crash") for r in records if r["seed"] == seed), None
            ),
            "real_reward": float(episode["reward"][-1]),
        }
        states, _ = _posterior_features(
            trained.agent,
            world_model,
            episode["obs"][None],
            episode["action"][None],
            jax.random.PRNGKey(seed),
        )
        # The replay can differ from the evaluation's episode (the agent's arithmetic at batch
        # 1 against the evaluation's; an arg-max tie flips): only a crash replayed is counted.
        for k in ks if row["crashed_again"] else ():
            if k >= steps:
                continue
            cont, reward = rolled_heads(trained.agent, world_model, states, episode["action"], k)
            row[f"cont_k{k}"] = float(cont[-1])
            row[f"reward_k{k}"] = float(reward[-1])
            others[k].extend(cont[:-1].tolist())
        per_crash.append(row)
    env.close()
    pooled: dict[str, Any] = {}
    for k in ks:
        at_crash = [r[f"cont_k{k}"] for r in per_crash if f"cont_k{k}" in r]
        pooled[f"k{k}"] = {
            "crashes": len(at_crash),
            "cont_at_crash_mean": float(np.mean(at_crash)) if at_crash else None,
            "crashes_foreseen": int(sum(c < 0.5 for c in at_crash)),
            "cont_elsewhere_mean": float(np.mean(others[k])) if others[k] else None,
            "cont_elsewhere_p05": float(np.percentile(others[k], 5)) if others[k] else None,
            "elsewhere_steps": len(others[k]),
        }
    return {
        "run_dir": str(run_dir),
        "checkpoint": checkpoint,
        "sub": sub,
        "task": cfg.task,
        "crash_seeds": crash_seeds,
        "per_crash": per_crash,
        "pooled": pooled,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run-dir", type=Path, required=True, help="a HanoiWorld or DreamerV3 run")
    parser.add_argument("--checkpoint", choices=("final", "selected"), default="final")
    parser.add_argument(
        "--sub", default=None, help="evaluation folder (default: eval, or eval_selected)"
    )
    parser.add_argument("--ks", type=int, nargs="+", default=[0, 1, 2, 3], help="steps ahead")
    parser.add_argument("--out", type=Path, default=None, help="JSON (default: print only)")
    args = parser.parse_args(argv)
    if any(k < 0 for k in args.ks):
        parser.error(f"--ks must be >= 0, got {args.ks}")
    sub = args.sub or ("eval_selected" if args.checkpoint == "selected" else "eval")
    if not (args.run_dir / sub / "episodes.jsonl").exists():
        parser.error(f"{args.run_dir / sub / 'episodes.jsonl'} not found: evaluate the run first")
    start = time.time()
    result = foresight(args.run_dir, args.checkpoint, sub, args.ks)
    for row in result["per_crash"]:
        conts = " ".join(f"k{k} {row.get(f'cont_k{k}', float('nan')):.2f}" for k in args.ks)
        print(
            f"seed {row['seed']} steps {row['steps']} again {row['crashed_again']} "
            f"after-wreck {row['after_npc_crash']}: continue at the crash {conts}"
        )
    for name, p in result["pooled"].items():
        print(name, json.dumps(p))
    print(f"{time.time() - start:.0f} s")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
