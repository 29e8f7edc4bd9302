"""The end-of-run report of ``hanoiworld train`` (host): curves, evaluation table, video.

Writes into the run directory:

- ``world_model_losses.png``: continue, dynamics, KL, model, representation and reward losses
  (the paper's appendix figures), plus the embedding decoder loss;
- ``actor_critic.png``: actor, critic and slow-critic losses, entropy, return scale;
- ``returns.png``: training episode returns against env steps;
- ``report.md``: the evaluation table (mean ± std over held-out episodes), the file list, and
  the run's recoveries when a ``--resume`` fell back to an older checkpoint or continued with
  an empty queue (``--fresh-replay``), from ``meta.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hanoiworld_jax.evaluation import markdown_table
from hanoiworld_jax.logging import read_metrics
from hanoiworld_jax.report import plot_metric_grid, plot_returns

WORLD_MODEL_CURVES = {
    "loss/continuation": "continue loss",
    "loss/dynamics": "dynamics loss",
    "loss/kl": "KL(q || p)",
    "loss/model": "model loss",
    "loss/representation": "representation loss",
    "loss/reward": "reward loss",
    "loss/decoder": "embedding decoder loss",
}
"""Metric key -> panel title of the world-model figure (RSSM agents)."""

VQ_WORLD_MODEL_CURVES = {
    "vq/recon_mse": "reconstruction MSE",
    "vq/commitment": "commitment",
    "vq/perplexity": "codebook perplexity",
    "dynamics/code_nll": "next-code NLL",
    "dynamics/code_accuracy": "next-code accuracy",
    "dynamics/reward_mse": "reward MSE",
    "dynamics/term_nll": "termination NLL",
    "world_model/loss": "world-model loss",
}
"""The same for the VQ-VAE + ConvLSTM baseline."""


def recovery_lines(run_dir: str | Path) -> list[str]:
    """One markdown bullet per recovery recorded in ``meta.json`` (none for a clean run)."""
    try:
        meta = json.loads((Path(run_dir) / "meta.json").read_text())
    except (OSError, ValueError):
        return []
    lines = []
    for event in meta.get("recoveries") or []:
        parts = [f"resumed from checkpoint {event.get('resumed_from_update')}"]
        skipped = [str(s.get("step")) for s in event.get("skipped_checkpoints") or []]
        if skipped:
            parts.append(
                f"after skipping damaged checkpoint(s) {', '.join(skipped)} (kept in damaged/; "
                "the updates after the older checkpoint were redone)"
            )
        if event.get("fresh_replay"):
            parts.append("with an empty transition queue (`--fresh-replay`: replay lost)")
        if event.get("unpaired_replay"):
            parts.append("with an unpaired `replay.npz` from an older version")
        lines.append("- " + ", ".join(parts) + ".")
    return lines


def write_run_report(run_dir: str | Path, summary: dict[str, Any]) -> Path:
    """Writes the figures and ``report.md``; returns the report path."""
    run_dir = Path(run_dir)
    metrics_path = run_dir / "metrics.jsonl"
    train = read_metrics(metrics_path, kind="train") if metrics_path.exists() else []
    episodes = read_metrics(metrics_path, kind="episode") if metrics_path.exists() else []
    window = max(1, len(train) // 30)
    curves = (
        VQ_WORLD_MODEL_CURVES if any("vq/recon_mse" in r for r in train) else WORLD_MODEL_CURVES
    )
    plot_metric_grid(
        train,
        list(curves),
        run_dir / "world_model_losses.png",
        titles=curves,
        suptitle=f"world model ({summary.get('task', '')})",
        window=window,
    )
    ac_keys = sorted(
        {
            k
            for r in train
            for k in r
            if k.startswith(
                ("actor/", "critic/", "loss/actor", "loss/critic", "loss/slow_critic", "ppo/")
            )
        }
    )
    if ac_keys:
        plot_metric_grid(
            train, ac_keys[:9], run_dir / "actor_critic.png", window=window, suptitle="actor-critic"
        )
    xs = [r["step"] for r in episodes if r.get("return") is not None]
    ys = [r["return"] for r in episodes if r.get("return") is not None]
    plot_returns(
        {"training episodes": (xs, ys)}, run_dir / "returns.png", window=max(1, len(ys) // 20)
    )
    videos = sorted((run_dir / "eval").glob("episode_*")) if (run_dir / "eval").exists() else []
    lines = [
        f"# Run report: {run_dir.name}",
        "",
        f"Evaluation: {summary['episodes']} held-out episodes, seeds {summary['first_seed']}"
        f"..{summary['first_seed'] + summary['episodes'] - 1}, greedy policy, reward mode "
        f"`{summary['reward_mode']}` (both returns shown).",
        "",
        markdown_table([(summary["task"], summary["policy"], summary)]),
        "Figures: `world_model_losses.png`, `actor_critic.png`, `returns.png`.",
        "Video: " + (", ".join(f"`eval/{v.name}`" for v in videos) if videos else "none") + ".",
        "",
    ]
    recoveries = recovery_lines(run_dir)
    if recoveries:
        lines += ["Recoveries (from `meta.json`):", "", *recoveries, ""]
    path = run_dir / "report.md"
    path.write_text("\n".join(lines))
    return path
