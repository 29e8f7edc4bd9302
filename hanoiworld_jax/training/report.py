"""The end-of-run report of ``hanoiworld train`` (host): curves, evaluation table, video.

Writes into the run directory:

- ``world_model_losses.png``: continue, dynamics, KL, model, representation and reward losses
  (the paper's appendix figures), plus the embedding decoder loss;
- ``actor_critic.png``: actor, critic and slow-critic losses, entropy, return scale;
- ``returns.png``: training episode returns against env steps;
- ``learning_curve.png``: the held-out greedy evaluations during training (``eval_every``)
  against env steps, with the task's scripted floors and the learning bar;
- ``actions.png``: the actions of the collection policy and of the greedy policy over
  training (stacked);
- ``reward_calibration.png``: the reward head's prediction against the observed reward on the
  newest replayed steps, terminal steps marked, and the continue head (RSSM agents);
- ``report.md``: the evaluation table (mean ± std over held-out episodes), the file list, and
  the run's recoveries when a ``--resume`` fell back to an older checkpoint or continued with
  an empty queue (``--fresh-replay``), from ``meta.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hanoiworld_jax.evaluation import format_actions, markdown_table
from hanoiworld_jax.logging import read_metrics
from hanoiworld_jax.report import plot_metric_grid, plot_returns
from hanoiworld_jax.training.selection import SELECTED_EVAL_DIR

WORLD_MODEL_CURVES = {
    "loss/continuation": "continue loss",
    "loss/dynamics": "dynamics loss",
    "loss/kl": "KL(q || p)",
    "loss/model": "model loss",
    "loss/representation": "representation loss",
    "loss/reward": "reward loss",
    "loss/decoder": "embedding decoder loss",
    "loss/reward_prior": "reward loss, prior's features",
    "loss/continuation_prior": "continue loss, prior's features",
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


def learning_curve_lines(run_dir: Path, task: str) -> list[str]:
    """The evaluations during training as a markdown table (and the learning bar's verdict)."""
    from hanoiworld_jax.floors import floor_bar

    metrics_path = run_dir / "metrics.jsonl"
    records = read_metrics(metrics_path, kind="eval") if metrics_path.exists() else []
    if not records:
        return []
    bar = floor_bar(task)
    actions = [k for k in records[0] if k.startswith("action/")]
    head = ["env steps", "update", "return", "collision rate", "speed m/s"]
    head += [k.split("/", 1)[1] for k in actions]
    lines = [
        "## Learning curve (held-out greedy evaluations during training)",
        "",
        f"Each row: the same {int(records[0].get('episodes') or 0)} held-out episodes (seeds "
        "from `curve_seed`); return in the run's reward mode; action columns: the fraction of "
        "the greedy policy's actions.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]

    def cell(value: Any, digits: int) -> str:
        return "n/a" if value is None else f"{value:.{digits}f}"

    for r in records:
        row = [str(r["step"]), str(int(r.get("updates", 0))), cell(r.get("reward"), 2)]
        row += [cell(r.get("collision_rate"), 2), cell(r.get("mean_speed"), 1)]
        row += [cell(r.get(k), 2) for k in actions]
        lines.append("| " + " | ".join(row) + " |")
    if bar is not None:
        met = [
            r["step"]
            for r in records
            if r.get("collision_rate") is not None
            and r.get("reward_paper") is not None
            and bar.met(r["collision_rate"], r["reward_paper"])
        ]
        verdict = (
            f"first met at env step {met[0]} ({len(met)} of {len(records)} evaluations)"
            if met
            else "not met by any evaluation"
        )
        lines += [
            "",
            f"Learning bar on {task}: collision rate <= {bar.collision_rate} and paper reward "
            f">= {bar.reward_paper:.2f} (0.95 x `{bar.policy}`): {verdict}.",
        ]
    return [*lines, ""]


def training_episode_lines(episodes: list[dict]) -> list[str]:
    """The training episodes' counts: crashes and, on the driving tasks, NPC wrecks."""
    if not episodes:
        return []
    crashed = sum(bool(r.get("crashed")) for r in episodes)
    line = f"Training episodes: {len(episodes)}, {crashed} ended in a crash"
    wrecks = [r for r in episodes if r.get("npc_crashed") is not None]
    if wrecks:
        with_wreck = sum(bool(r["npc_crashed"]) for r in wrecks)
        after = sum(bool(r.get("crashed_after_npc_crash")) for r in wrecks)
        line += (
            f"; {with_wreck} had an NPC wreck (other vehicles crashed) by their end, and in "
            f"{after} the ego crashed after one was on the road"
        )
    return [line + ".", ""]


def calibration_lines(run_dir: Path) -> list[str]:
    """The reward calibration's summary numbers."""
    import numpy as np

    from hanoiworld_jax.training.curves import calibration_summary

    path = run_dir / "reward_calibration.npz"
    if not path.exists():
        return []
    with np.load(path) as data:
        stats = calibration_summary({k: data[k] for k in data.files})
    return [
        "## Reward head calibration (newest replayed steps)",
        "",
        f"{int(stats['steps'])} steps: mean |predicted - observed| reward {stats['mae']:.3f}, "
        f"correlation {stats['corr']:.2f}; {int(stats['terminal_steps'])} terminal steps: "
        f"observed reward there {stats['obs_at_terminal']:.3f}, predicted "
        f"{stats['pred_at_terminal']:.3f}; predicted continue probability "
        f"{stats['cont_at_terminal']:.2f} at terminal steps, {stats['cont_elsewhere']:.2f} "
        "elsewhere.",
        *(
            [
                "",
                "One-step prediction of the next observation by the prior (decoder loss): "
                f"{stats['pred_replayed']:.3f} under the replayed action, "
                f"{stats['pred_other']:.3f} under another, a ratio of "
                f"{stats['action_gain']:.3f} (1: the world model ignores the action, so "
                "imagination holds no consequence of the actor's choice).",
            ]
            if "action_gain" in stats
            else []
        ),
        "",
    ]


def action_share_lines(summary: dict[str, Any], selected: dict[str, Any] | None) -> list[str]:
    """The share of each discrete action in the final (and selected) evaluation's greedy
    decisions; nothing for continuous actions or a summary written before it was counted."""
    rows = [("final", summary)] + ([("selected", selected)] if selected is not None else [])
    shown = [(name, s["action_fractions"]) for name, s in rows if s.get("action_fractions")]
    if not shown:
        return []
    parts = "; ".join(f"{name}: {format_actions(f)}" for name, f in shown)
    return [f"Actions of the evaluation (share of the greedy decisions): {parts}.", ""]


def write_run_report(
    run_dir: str | Path, summary: dict[str, Any], selected: dict[str, Any] | None = None
) -> Path:
    """Writes the figures and ``report.md``; returns the report path.

    Args:
        summary: the final checkpoint's evaluation.
        selected: the selected checkpoint's (the best curve point's) on the same seeds, a
            second row of the table; None when there is none or it is the final one.
    """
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
    from hanoiworld_jax.training.curves import plot_actions, plot_learning_curve

    figures = ["world_model_losses.png", "actor_critic.png", "returns.png"]
    for name, draw in (("learning_curve.png", plot_learning_curve), ("actions.png", plot_actions)):
        if draw(run_dir) is not None:
            figures.append(name)
    if (run_dir / "reward_calibration.png").exists():
        figures.append("reward_calibration.png")
    videos = sorted((run_dir / "eval").glob("episode_*")) if (run_dir / "eval").exists() else []
    lines = [
        f"# Run report: {run_dir.name}",
        "",
        f"Evaluation: {summary['episodes']} held-out episodes, seeds {summary['first_seed']}"
        f"..{summary['first_seed'] + summary['episodes'] - 1}, greedy policy, reward mode "
        f"`{summary['reward_mode']}` (both returns shown).",
        "",
        markdown_table(
            [(summary["task"], summary["policy"], summary)]
            + (
                [
                    (
                        summary["task"],
                        f"{summary['policy']} (selected: update {selected['selected_update']})",
                        selected,
                    )
                ]
                if selected is not None
                else []
            )
        ),
        *action_share_lines(summary, selected),
        *(
            [
                f"Selected: the checkpoint of the best evaluation during training (lowest "
                f"collision rate, then highest return, on the curve's seeds), update "
                f"{selected['selected_update']}, evaluated on the same seeds as the final one "
                f"(`{SELECTED_EVAL_DIR}/`).",
                "",
            ]
            if selected is not None
            else []
        ),
        "Figures: " + ", ".join(f"`{f}`" for f in figures) + ".",
        "Video: " + (", ".join(f"`eval/{v.name}`" for v in videos) if videos else "none") + ".",
        "",
        *training_episode_lines(episodes),
        *learning_curve_lines(run_dir, summary.get("task", "")),
        *calibration_lines(run_dir),
    ]
    recoveries = recovery_lines(run_dir)
    if recoveries:
        lines += ["Recoveries (from `meta.json`):", "", *recoveries, ""]
    path = run_dir / "report.md"
    path.write_text("\n".join(lines))
    return path
