"""Plots for run reports: metric curves on a grid, return curves (host; matplotlib, Agg)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def smooth(values: Sequence[float], window: int) -> np.ndarray:
    """Trailing moving average (the first points average what is there)."""
    array = np.asarray(values, dtype=np.float64)
    if window <= 1 or array.size == 0:
        return array
    cumsum = np.cumsum(np.insert(array, 0, 0.0))
    out = np.empty_like(array)
    for i in range(array.size):
        lo = max(0, i + 1 - window)
        out[i] = (cumsum[i + 1] - cumsum[lo]) / (i + 1 - lo)
    return out


def plot_metric_grid(
    records: Sequence[Mapping[str, Any]],
    keys: Sequence[str],
    path: str | Path,
    *,
    titles: Mapping[str, str] | None = None,
    x_key: str = "step",
    x_label: str = "update",
    suptitle: str | None = None,
    window: int = 1,
) -> Path:
    """One subplot per metric key (raw faint, smoothed solid) against ``x_key``.

    Keys missing from every record are drawn as an empty panel that says so, so a figure never
    silently drops a curve.
    """
    plt = _pyplot()
    cols = min(3, max(1, len(keys)))
    rows = (len(keys) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    for ax, key in zip(axes.flat, keys, strict=False):
        points = [(r[x_key], r[key]) for r in records if r.get(key) is not None and x_key in r]
        ax.set_title((titles or {}).get(key, key), fontsize=10)
        ax.set_xlabel(x_label, fontsize=8)
        ax.grid(alpha=0.3)
        if not points:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
            continue
        xs, ys = zip(*points, strict=True)
        ax.plot(xs, ys, alpha=0.3 if window > 1 else 1.0, lw=1)
        if window > 1:
            ax.plot(xs, smooth(ys, window), lw=1.5)
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_returns(
    curves: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | Path,
    *,
    title: str = "episode return",
    x_label: str = "env steps",
    references: Mapping[str, float] | None = None,
    window: int = 10,
) -> Path:
    """Return curves ``name -> (x, returns)``, smoothed, with optional horizontal references."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.0))
    for name, (xs, ys) in curves.items():
        if len(xs) == 0:
            continue
        ax.plot(xs, ys, alpha=0.25, lw=1)
        ax.plot(xs, smooth(ys, window), lw=1.8, label=name)
    for name, value in (references or {}).items():
        ax.axhline(value, ls="--", lw=1, color="gray")
        ax.text(ax.get_xlim()[0], value, f" {name}", va="bottom", fontsize=8, color="gray")
    ax.set_xlabel(x_label)
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
