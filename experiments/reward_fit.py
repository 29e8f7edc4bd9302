"""How fast can the world model fit the reward? World-model-only training on a run's replay.

A run's learning curve mixes three things: what replay holds, how fast the world model learns
the reward and the crashes from it, and what the actor makes of that. This isolates the
second: it trains fresh world models of the run's agent (RSSM agents: ``hanoiworld``,
``dreamerv3``, the kinematics control) on the run's saved replay with the actor-critic left out,
at one or more world-model learning rates, and measures the reward head every ``--every``
updates on steps it did not train on:

- ``corr``: correlation of the reward head's mean with the observed reward;
- ``terminal``: its mean prediction at terminal (crash) steps (the observed mean is printed
  beside it);
- ``other``: its mean prediction at the other steps, likewise;
- ``cont_terminal``, ``cont_other``: the continue head's mean probability there (imagination
  sees an episode end only where ``cont_terminal`` is near 0).

Held-out steps: the last ``--heldout-fraction`` of each replay stream (time split: later
episodes), or every step of another run's replay with ``--heldout-run`` (same observation; a
HanoiWorld run must use the same encoder bundle).

Run: ``python experiments/reward_fit.py --run-dir runs/quick_highway-fast --lr 1e-4 1e-3``
(the quick preset's 875 updates are the default; ``--out fit.json`` keeps the rows).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import optax

from hanoiworld_jax.agents import world_model_agent as wma
from hanoiworld_jax.agents.diagnostics import make_reward_predictor
from hanoiworld_jax.replay import TransitionQueue
from hanoiworld_jax.training.agent import build_agent
from hanoiworld_jax.training.observation import Observation, setup_observation
from hanoiworld_jax.training.run_eval import train_config_from_json


def load_run(run_dir: Path) -> tuple[Any, Observation, TransitionQueue, str | None]:
    """The run's agent, observation, saved replay (``replay.npz``) and encoder bundle path.

    Raises:
        SystemExit: not a run directory, no saved replay, or not an RSSM agent.
    """
    for name in ("config.json", "replay.npz"):
        if not (run_dir / name).exists():
            raise SystemExit(
                f"{run_dir} has no {name}: pass the --run-dir of a `hanoiworld train` run that "
                "saved a checkpoint (its replay is saved with it)"
            )
    saved = json.loads((run_dir / "config.json").read_text())
    cfg = train_config_from_json(saved["train"])
    obs = setup_observation(cfg, saved.get("encoder_bundle"))
    agent = build_agent(cfg, obs)
    if not isinstance(agent, wma.WorldModelAgent):
        raise SystemExit(
            f"{run_dir} is a {cfg.agent} run: this fits the RSSM agents' reward head "
            "(hanoiworld, dreamerv3, --obs kinematics)"
        )
    return agent, obs, TransitionQueue.load(run_dir / "replay.npz"), saved.get("encoder_bundle")


def split_by_time(
    queue: TransitionQueue, fraction: float
) -> tuple[TransitionQueue, TransitionQueue]:
    """(train, held-out) queues: each stream's last ``fraction`` of stored steps held out.

    The held-out part's first step is marked ``is_first`` (the RSSM starts afresh there)."""
    sizes = queue.stream_sizes()
    cut = [int(round(n * (1.0 - fraction))) for n in sizes]
    parts = []
    for lo, name in ((True, "train"), (False, "held-out")):
        lengths = [c if lo else n - c for c, n in zip(cut, sizes, strict=True)]
        if min(lengths) < 2:
            raise SystemExit(
                f"the {name} split has a stream of {min(lengths)} steps: change "
                "--heldout-fraction or pass --heldout-run"
            )
        part = TransitionQueue(max(lengths) * queue.num_streams, queue.num_streams, queue.spec, 0)
        for stream in range(queue.num_streams):
            steps = queue.read_stream(stream)
            rows = slice(0, cut[stream]) if lo else slice(cut[stream], sizes[stream])
            steps = {k: v[rows] for k, v in steps.items()}
            if not lo:
                steps["is_first"][0] = True
            for i in range(len(steps["reward"])):
                part.add({k: v[i] for k, v in steps.items()}, stream)
        parts.append(part)
    return parts[0], parts[1]


def fit(
    agent: Any,
    obs: Observation,
    train: TransitionQueue,
    heldout: dict[str, np.ndarray],
    *,
    lr: float,
    updates: int,
    every: int,
    seed: int,
    terminal_fraction: float = 0.0,
) -> list[dict[str, float]]:
    """Trains a fresh world model (lr ``lr``) for ``updates`` updates of the agent's batch shape
    on ``train`` (``terminal_fraction``: as the run option, the share of windows drawn around a
    terminal step); every ``every`` updates, the reward and continue heads on ``heldout``."""
    wm_cfg = dataclasses.replace(agent.cfg.world_model, lr=lr)
    agent = dataclasses.replace(agent, cfg=dataclasses.replace(agent.cfg, world_model=wm_cfg))
    state = wma.init_state(agent, jax.random.PRNGKey(seed))
    optimizer = agent.optimizers()["world_model"]

    @jax.jit
    def step(params, opt_state, batch, key):
        def loss(p):
            # The train step's own world-model loss (L_model of eq:L_pred, eq:L_dyn, eq:L_rep),
            # so the fit is the train step's first half exactly, with no actor-critic after it.
            return wma._world_model_loss(agent, p, batch, key)

        (_, (_, metrics)), grads = jax.value_and_grad(loss, has_aux=True)(params)
        deltas, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, deltas), opt_state, metrics

    predict = make_reward_predictor(agent)
    observed = heldout["reward"].astype(np.float32).ravel()
    terminal = heldout["is_terminal"].ravel().astype(bool)
    params, opt_state = state.params["world_model"], state.opt_state["world_model"]
    key = jax.random.PRNGKey(seed + 1)
    rows, t0 = [], time.perf_counter()
    batch_size, seq_len = agent.cfg.batch_size, agent.cfg.seq_len
    for update in range(1, updates + 1):
        key, key_step = jax.random.split(key)
        batch = obs.to_batch(train.sample(batch_size, seq_len, terminal_fraction))
        params, opt_state, metrics = step(params, opt_state, batch, key_step)
        if update % every and update != updates:
            continue
        out = predict({"world_model": params}, heldout, jax.random.PRNGKey(seed + 2))
        predicted = np.asarray(out["reward"], np.float64).ravel()
        cont = np.asarray(out["cont"], np.float64).ravel()
        row = {
            "lr": lr,
            "terminal_fraction": terminal_fraction,
            "update": update,
            "corr": float(np.corrcoef(predicted, observed)[0, 1]) if predicted.std() else 0.0,
            "terminal": float(predicted[terminal].mean()) if terminal.any() else float("nan"),
            "other": float(predicted[~terminal].mean()),
            "cont_terminal": float(cont[terminal].mean()) if terminal.any() else float("nan"),
            "cont_other": float(cont[~terminal].mean()),
            "train_reward_loss": float(metrics["loss/reward"]),
            "seconds": round(time.perf_counter() - t0, 1),
        }
        rows.append(row)
        print(
            f"lr {lr:g} update {update:5d}: corr {row['corr']:+.3f}, terminal "
            f"{row['terminal']:+.2f} (observed {observed[terminal].mean():+.2f}), other "
            f"{row['other']:+.2f} (observed {observed[~terminal].mean():+.2f}), continue "
            f"{row['cont_terminal']:.2f} at terminal steps, {row['cont_other']:.3f} elsewhere, "
            f"train reward loss {row['train_reward_loss']:.3f}, {row['seconds']:.0f} s",
            flush=True,
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run-dir", type=Path, required=True, help="a train run with replay.npz")
    parser.add_argument(
        "--lr",
        type=float,
        nargs="+",
        default=[1e-4, 1e-3],
        help="world-model learning rates to try (default: 1e-4 1e-3)",
    )
    parser.add_argument("--updates", type=int, default=875, help="updates per lr (quick: 875)")
    parser.add_argument("--every", type=int, default=125, help="measure every N updates")
    parser.add_argument(
        "--heldout-fraction",
        type=float,
        default=0.2,
        help="last share of each replay stream held out (default 0.2)",
    )
    parser.add_argument(
        "--heldout-run",
        type=Path,
        default=None,
        help="hold out another run's whole replay instead (same observation)",
    )
    parser.add_argument(
        "--terminal-fraction",
        type=float,
        default=0.0,
        help="share of train windows drawn around a crash (as `train`'s option)",
    )
    parser.add_argument("--windows", type=int, default=64, help="held-out windows measured")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON")
    args = parser.parse_args(argv)  # fmt: skip
    if args.updates < 1 or args.every < 1:
        parser.error("--updates and --every must be >= 1")
    if not 0.0 < args.heldout_fraction < 1.0:
        parser.error(f"--heldout-fraction must be in (0, 1), got {args.heldout_fraction}")
    if not 0.0 <= args.terminal_fraction <= 1.0:
        parser.error(f"--terminal-fraction must be in [0, 1], got {args.terminal_fraction}")
    if any(lr <= 0 for lr in args.lr):
        parser.error(f"--lr values must be > 0, got {args.lr}")
    agent, obs, queue, bundle = load_run(args.run_dir)
    if args.heldout_run is not None:
        _, _, heldout_queue, heldout_bundle = load_run(args.heldout_run)
        if heldout_queue.spec != queue.spec or heldout_bundle != bundle:
            raise SystemExit(
                f"--heldout-run {args.heldout_run} observes differently from --run-dir "
                f"(replay {heldout_queue.spec} with encoder {heldout_bundle}, against "
                f"{queue.spec} with {bundle}): pass a run of the same observation and encoder"
            )
        train = queue
    else:
        train, heldout_queue = split_by_time(queue, args.heldout_fraction)
    # Drawn once: every learning rate is measured on the same held-out steps.
    heldout = obs.to_batch(heldout_queue.sample(args.windows, agent.cfg.seq_len))
    terminal = int(heldout["is_terminal"].sum())
    print(f"train {len(train)} steps; held-out {args.windows} x {agent.cfg.seq_len} steps "
          f"({terminal} terminal)", flush=True)  # fmt: skip
    rows = []
    for lr in args.lr:
        rows += fit(agent, obs, train, heldout, lr=lr, updates=args.updates, every=args.every,
                    seed=args.seed, terminal_fraction=args.terminal_fraction)  # fmt: skip
    if args.out is not None:
        args.out.write_text(json.dumps({"run_dir": str(args.run_dir), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
