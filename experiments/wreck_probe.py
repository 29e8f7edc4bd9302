"""Is an NPC wreck near the ego linearly readable from a frame, or from an encoder's embedding?

On the roundabout HanoiWorld drives into stationary wrecks (NPCs crashed into each other) that
the kinematics control avoids. Before blaming the world model or the actor, ask whether the
observation the agent learns from holds the wreck at all. ``collect`` steps a task and its view
variants (``floors.VIEW_OF``: the same simulation drawn differently) in lockstep with scripted
drivers (``idle`` and ``safe``, alternating per episode), records every task step's frame of
each view and two labels from the simulator: a crashed NPC within ``--near`` m of the ego
(``near``), and one within ``--ahead`` m inside a 45° cone around the ego's heading (``ahead``).
``probe`` embeds the clips an agent with ``--action-repeat 4`` sees, ``(o_{t-4}, o_t)``, with
each bundle (or takes the frames' pixels, 2×2-averaged, as the reference) and fits linear ridge
classifiers cross-validated over episodes (fold = episode % 5), on every frame with a label plus
a random sample of the others (subsampling one class leaves the ROC AUC unchanged in
expectation); it reports the AUC of the out-of-fold scores per ridge strength.

Run::

    python experiments/wreck_probe.py collect --out runs/wreck_probe/frames.npz --episodes 150
    python experiments/wreck_probe.py probe --data runs/wreck_probe/frames.npz \\
        --embed pixels_rf=roundabout-fast:pixels \\
        rf=roundabout-fast:runs/encoders/roundabout-fast_quick_clip2_std_seed0/bundle \\
        --out runs/wreck_probe/probe.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from hanoiworld_jax.encoder.probe import RidgePath, pixel_features

LAMBDAS: tuple[float, ...] = (1e1, 1e2, 1e3, 1e4)
"""Ridge strengths tried (on standardised features; all are reported)."""


def wreck_labels(base: Any, near: float, ahead: float) -> tuple[bool, bool, float]:
    """``(near, ahead, distance)`` of the crashed NPCs around the ego of a highway-env env.

    ``near``: one within ``near`` m; ``ahead``: one within ``ahead`` m whose bearing is within
    45° of the ego's heading; ``distance``: the nearest one's (inf: none)."""
    ego = base.vehicle
    heading = np.array([np.cos(ego.heading), np.sin(ego.heading)])
    nearest, is_ahead = np.inf, False
    for vehicle in base.road.vehicles:
        if vehicle is ego or not getattr(vehicle, "crashed", False):
            continue
        offset = np.asarray(vehicle.position, float) - np.asarray(ego.position, float)
        distance = float(np.linalg.norm(offset))
        nearest = min(nearest, distance)
        is_ahead |= distance < ahead and offset @ heading > np.cos(np.pi / 4) * distance
    return bool(nearest < near), bool(is_ahead), nearest


def collect(tasks: list[str], episodes: int, seed: int, near: float, ahead: float) -> dict:
    """Frames of every view (``frames_<task>`` ``[N, 64, 64, 3]`` uint8) and labels ``[N]``.

    Episodes end at the ego's crash (the wreck it makes is not an NPC wreck ahead of it)."""
    from hanoiworld_jax.envs.repeat import make_agent_env
    from hanoiworld_jax.envs.scripted import make_scripted_policy
    from hanoiworld_jax.floors import VIEW_OF

    bases = {VIEW_OF.get(task, task) for task in tasks}
    if len(bases) != 1:
        raise SystemExit(f"error: --tasks must be views of one simulation, got {tasks}")
    envs = {task: make_agent_env(task) for task in tasks}
    lead = envs[tasks[0]]
    frames: dict[str, list[np.ndarray]] = {task: [] for task in tasks}
    columns: dict[str, list] = {"near": [], "ahead": [], "distance": [], "episode": [], "t": []}
    for episode in range(episodes):
        policy = make_scripted_policy(("idle", "safe")[episode % 2], seed=seed + episode)
        policy.reset(seed + episode)
        obs = {task: env.reset(seed=seed + episode)[0] for task, env in envs.items()}
        t = 0
        while True:
            is_near, is_ahead, distance = wreck_labels(lead.unwrapped, near, ahead)
            for task in tasks:
                frames[task].append(obs[task])
            for key, value in zip(columns, (is_near, is_ahead, distance, episode, t), strict=True):
                columns[key].append(value)
            action = policy.act(obs[tasks[0]], lead)
            for task, env in envs.items():
                obs[task], _, terminated, truncated, info = env.step(action)
            if terminated or truncated or info.get("crashed"):
                break
            t += 1
        print(f"episode {episode}: {t + 1} steps, {sum(columns['near'])} near-wreck frames so far")
    data = {f"frames_{task}": np.stack(frames[task]) for task in tasks}
    data.update({key: np.asarray(value) for key, value in columns.items()})
    return data


def agent_clips(frames: np.ndarray, t: np.ndarray, lag: int = 4) -> np.ndarray:
    """``[N, 2, H, W, 3]`` clips ``(o_{t-lag}, o_t)`` of each row's own episode (``t``: the
    step in the episode; the episode's first frame where ``t < lag``, as an agent's first
    clip repeats its first frame)."""
    rows = np.arange(len(frames))
    return np.stack([frames[rows - np.minimum(t, lag)], frames[rows]], axis=1)


def roc_auc(score: np.ndarray, label: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U / (n1 n0)); ties broken by order."""
    label = np.asarray(label, bool)
    n1, n0 = int(label.sum()), int((~label).sum())
    if n1 == 0 or n0 == 0:
        raise ValueError("roc_auc needs both classes")
    ranks = np.empty(len(score))
    ranks[np.argsort(score, kind="stable")] = np.arange(1, len(score) + 1)
    return float((ranks[label].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def ridge_oof_scores(
    x: np.ndarray, targets: np.ndarray, groups: np.ndarray, lambdas=LAMBDAS, folds: int = 5
) -> dict[float, np.ndarray]:
    """Out-of-fold scores of linear ridge fits (``encoder.probe.RidgePath``: standardised
    features, one decomposition for every strength), per ridge strength.

    Args:
        x: ``[N, D]`` features.
        targets: ``[N, K]`` regression targets (±1 per label).
        groups: ``[N]`` ints; rows of one group (an episode) share a fold (``group % folds``).

    Returns:
        ``{lambda: [N, K]}``."""
    scores = {lam: np.zeros(targets.shape) for lam in lambdas}
    for fold in range(folds):
        test = groups % folds == fold
        if not test.any():
            continue
        path = RidgePath(x[~test], targets[~test])
        for lam in lambdas:
            scores[lam][test] = path.predict(x[test], lam)
    return scores


def features(data: dict, task: str, source: str, keep: np.ndarray) -> np.ndarray:
    """``[len(keep), D]``: the frames' pixels 2×2-averaged (``source`` "pixels") or the
    embeddings of the agent's clips by the encoder bundle at ``source``."""
    key = f"frames_{task}"
    if key not in data:
        raise SystemExit(f"error: the data has no frames of {task!r} (it has {sorted(data)})")
    frames = data[key]
    if source == "pixels":
        return pixel_features(frames[keep])
    from hanoiworld_jax.encoder.bundle import load_bundle

    bundle = load_bundle(source)
    clips = agent_clips(frames, data["t"])[keep]
    return np.asarray(bundle.embed_many(clips if bundle.clip_frames == 2 else clips[:, 1]))


def probe(data: dict, specs: list[str], negatives: int, seed: int) -> list[dict]:
    """One row per (spec, label): the out-of-fold ROC AUC per ridge strength."""
    labels = ("near", "ahead")
    positive = data["near"] | data["ahead"]
    rng = np.random.default_rng(seed)
    others = np.flatnonzero(~positive)
    keep = np.sort(
        np.concatenate(
            [np.flatnonzero(positive), rng.choice(others, min(negatives, len(others)), False)]
        )
    )
    groups = data["episode"][keep]
    targets = np.stack([np.where(data[label][keep], 1.0, -1.0) for label in labels], axis=1)
    rows = []
    for spec in specs:
        name, _, rest = spec.partition("=")
        task, _, source = rest.partition(":")
        if not (name and task and source):
            raise SystemExit(
                f"error: --embed takes NAME=TASK:BUNDLE or NAME=TASK:pixels, got {spec!r}"
            )
        start = time.time()
        x = features(data, task, source, keep)
        scores = ridge_oof_scores(x, targets, groups)
        for j, label in enumerate(labels):
            y = targets[:, j] > 0
            rows.append(
                {
                    "name": name,
                    "task": task,
                    "source": source,
                    "label": label,
                    "dim": int(x.shape[1]),
                    "auc_by_lambda": {
                        str(lam): round(roc_auc(s[:, j], y), 4) for lam, s in scores.items()
                    },
                    "positives": int(y.sum()),
                    "rows": int(len(y)),
                    "episodes_with_positives": int(len(set(groups[y].tolist()))),
                    "seconds": round(time.time() - start, 1),
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collect", help="frames of a task's views and wreck labels")
    c.add_argument("--out", type=Path, required=True, help="the .npz to write")
    c.add_argument("--tasks", nargs="+", default=["roundabout-fast", "roundabout-fast-zoom"])
    c.add_argument("--episodes", type=int, default=150)
    c.add_argument("--seed", type=int, default=300000, help="first episode seed")
    c.add_argument("--near", type=float, default=20.0, help="m: the near label's radius")
    c.add_argument("--ahead", type=float, default=25.0, help="m: the ahead label's radius")
    p = sub.add_parser("probe", help="cross-validated linear probes of the labels")
    p.add_argument("--data", type=Path, required=True, help="collect's .npz")
    p.add_argument("--embed", nargs="+", required=True, help="NAME=TASK:BUNDLE or NAME=TASK:pixels")
    p.add_argument("--negatives", type=int, default=2500, help="unlabelled frames sampled")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="the .json to write")
    args = parser.parse_args()
    if args.command == "collect":
        data = collect(args.tasks, args.episodes, args.seed, args.near, args.ahead)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(args.out, **data)
        print(f"wrote {args.out}: {len(data['t'])} frames, {int(data['near'].sum())} near a wreck")
        return
    if not args.data.exists():
        raise SystemExit(f"error: {args.data} does not exist (write it with `collect --out`)")
    data = dict(np.load(args.data))
    rows = probe(data, args.embed, args.negatives, args.seed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"data": str(args.data), "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
