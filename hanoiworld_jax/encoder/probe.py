"""Linear probe on frozen embeddings (host world: NumPy, float64), and probe.md's table.

Ridge regression from a frame's embedding to simulator quantities, fitted on training frames
and scored on held-out episodes:

- ``speed`` (m/s) and ``leader_distance`` (m): R^2 on the held-out frames
  (``1 - SSE / SST`` around the held-out mean; 0 = predicting the mean, can be negative);
- ``lane``: ridge on one-hot lane targets, the arg-max is the prediction; accuracy, with the
  majority-class accuracy alongside as the floor to beat.

Features are standardised with the training statistics. The ridge strength is chosen per label
from :data:`LAMBDAS` on an episode-wise 80/20 split of the training frames, then the probe is
refitted on all of them. One eigendecomposition of ``X^T X`` serves every strength. The
nonlinear probe beside it (same split, same scores) is :mod:`~hanoiworld_jax.encoder.mlp_probe`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

LAMBDAS = (1e-2, 1e-1, 1.0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8)
"""Ridge strengths searched (features are standardised, so these are on a fixed scale). The grid
reaches strengths at which the probe is the training mean: on 3125 highway-fast frames with
2048 features, speed chose 1e5, the largest of a grid that ended there, for every encoder, so the
search was cut off at its edge; with this grid it chooses 1e6."""


def r2_score(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Coefficient of determination ``1 - SSE / SST`` (SST around ``y_true``'s mean).

    Returns 0.0 when ``y_true`` is constant and predicted exactly, ``-inf`` if constant but
    missed (as the definition implies).
    """
    y_true = np.asarray(y_true, np.float64)
    y_pred = np.asarray(y_pred, np.float64)
    sse = float(np.sum((y_true - y_pred) ** 2))
    sst = float(np.sum((y_true - y_true.mean()) ** 2))
    if sst == 0.0:
        return 0.0 if sse == 0.0 else float("-inf")
    return 1.0 - sse / sst


class RidgePath:
    """Ridge solutions for many strengths from one eigendecomposition.

    Fits ``W = argmin ||Xs W - Yc||^2 + lam ||W||^2`` with standardised features ``Xs`` and
    centred targets ``Yc``; the intercept is the training target mean.
    """

    def __init__(self, x: np.ndarray, y: np.ndarray) -> None:
        """Args:
        x: ``[n, D]`` features.
        y: ``[n, K]`` targets.
        """
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        if x.ndim != 2 or y.ndim != 2 or len(x) != len(y) or len(x) < 2:
            raise ValueError(f"need x [n, D] and y [n, K] with n >= 2, got {x.shape}, {y.shape}")
        self.mean = x.mean(axis=0)
        self.scale = np.maximum(x.std(axis=0), 1e-6)
        self.y_mean = y.mean(axis=0)
        xs = (x - self.mean) / self.scale
        yc = y - self.y_mean
        if xs.shape[0] < xs.shape[1]:
            # Dual form: with fewer samples than features, decompose the n x n Gram matrix.
            self._dual = True
            self._evals, self._evecs = np.linalg.eigh(xs @ xs.T)
            self._xs = xs
            self._proj = self._evecs.T @ yc
        else:
            self._dual = False
            self._evals, self._evecs = np.linalg.eigh(xs.T @ xs)
            self._proj = self._evecs.T @ (xs.T @ yc)
        self._evals = np.maximum(self._evals, 0.0)

    def weights(self, lam: float) -> np.ndarray:
        """``[D, K]`` ridge weights for strength ``lam``."""
        scaled = self._evecs @ (self._proj / (self._evals + lam)[:, None])
        return self._xs.T @ scaled if self._dual else scaled

    def predict(self, x: np.ndarray, lam: float) -> np.ndarray:
        """``[m, K]`` predictions for features ``x [m, D]``."""
        xs = (np.asarray(x, np.float64) - self.mean) / self.scale
        return xs @ self.weights(lam) + self.y_mean


def pixel_features(clips: np.ndarray) -> np.ndarray:
    """The probe's no-encoder reference: pixels, 2x2 block-averaged, flattened.

    Args:
        clips: ``[N, H, W, 3]`` or ``[N, T, H, W, 3]`` uint8 (H, W even).

    Returns:
        ``[N, T * H/2 * W/2 * 3]`` float32 in [0, 1].
    """
    x = np.asarray(clips, np.float32) / 255.0
    if x.ndim == 4:
        x = x[:, None]
    n, t, h, w, c = x.shape
    x = x.reshape(n, t, h // 2, 2, w // 2, 2, c).mean(axis=(3, 5))
    return x.reshape(n, -1)


RANDOM_KEYS = ("speed_r2", "leader_distance_r2", "lane_accuracy")
"""Scores averaged over the random encoders in probe.json."""


def mean_scores(per_seed: list[dict]) -> dict:
    """Mean of :data:`RANDOM_KEYS` over several probe results, with each seed's values (and the
    same for their MLP probes under "mlp" when every result has one)."""
    out: dict = {k: float(np.mean([r[k] for r in per_seed])) for k in RANDOM_KEYS}
    out.update({f"{k}_per_seed": [float(r[k]) for r in per_seed] for k in RANDOM_KEYS})
    for key in ("lane_majority_accuracy", "n_train", "n_test"):
        out[key] = per_seed[0][key]
    if per_seed and all("mlp" in r for r in per_seed):
        out["mlp"] = mean_scores([r["mlp"] for r in per_seed])
    return out


SUMMARY_ROWS = (
    (("trained",), "trained encoder"),
    (("random",), "random encoders (mean)"),
    (("backbone_tokens", "trained"), "trained backbone tokens (no head)"),
    (("backbone_tokens", "random"), "random backbone tokens (mean)"),
    (("pixels",), "pixels (2x2 block means)"),
    (("constant",), "constant (training mean, majority lane)"),
)
"""probe.md's rows: where in probe.json, and the row's name."""


def probe_markdown(
    probe: Mapping, rows: tuple[tuple[tuple[str, ...], str], ...] = SUMMARY_ROWS
) -> str:
    """probe.md: probe.json's held-out scores as one table, the linear (ridge) and the MLP probe
    side by side per label (the MLP columns read "-" where it was not run). ``rows``: (where in
    ``probe``, row name) pairs, :data:`SUMMARY_ROWS` by default."""
    if "skipped" in probe:
        return f"# Probe\n\nSkipped: {probe['skipped']}\n"
    lines = [
        "# Probe on held-out episodes",
        "",
        f"{probe['trained']['n_train']} training frames, {probe['trained']['n_test']} held-out "
        f"frames ({probe['held_out_episodes']} episodes); embedding dimension "
        f"{probe['embed_dim']}. R^2 for speed and leader distance (0 = the training mean), lane "
        f"accuracy (majority class: {probe['trained']['lane_majority_accuracy']:.3f}).",
        "",
        "| features | speed R^2 linear | speed R^2 MLP | leader distance R^2 linear "
        "| leader distance R^2 MLP | lane accuracy linear | lane accuracy MLP |",
        "|---|---|---|---|---|---|---|",
    ]
    for path, name in rows:
        entry = probe
        for key in path:
            entry = entry[key]
        mlp = entry.get("mlp", {})
        cells = [
            f"{value:.3f}" if value is not None else "-"
            for key in RANDOM_KEYS
            for value in (entry[key], mlp.get(key))
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def constant_scores(
    train_labels: Mapping[str, np.ndarray], test_labels: Mapping[str, np.ndarray]
) -> dict:
    """The no-information floor: predict the training mean (speed, leader distance) and the
    majority lane for every held-out frame. A probe scoring below it has learned nothing that
    transfers to the held-out episodes."""
    out = {}
    for name in ("speed", "leader_distance"):
        mean = float(np.mean(train_labels[name]))
        out[f"{name}_r2"] = r2_score(test_labels[name], np.full(len(test_labels[name]), mean))
    lanes, counts = np.unique(np.asarray(train_labels["lane"]), return_counts=True)
    out["lane_accuracy"] = float(np.mean(np.asarray(test_labels["lane"]) == lanes[counts.argmax()]))
    return out


def check_labels(train_labels: Mapping[str, np.ndarray], test_labels: Mapping[str, np.ndarray]):
    """ValueError naming the probe labels either set lacks."""
    missing = [k for k in ("speed", "lane", "leader_distance") if k not in train_labels]
    missing += [k for k in ("speed", "lane", "leader_distance") if k not in test_labels]
    if missing:
        raise ValueError(f"probe labels missing: {sorted(set(missing))}")


def validation_split(n: int, train_episode: np.ndarray | None, seed: int) -> np.ndarray:
    """``[n]`` bool, True for the validation frames both probes select their settings on: a
    fifth of the training episodes (when there are at least 5), else a random fifth of the
    frames; never empty, never everything."""
    rng = np.random.default_rng(seed)
    if train_episode is not None and len(np.unique(train_episode)) >= 5:
        episodes = np.unique(train_episode)
        val_eps = rng.choice(episodes, size=max(1, len(episodes) // 5), replace=False)
        is_val = np.isin(train_episode, val_eps)
    else:
        is_val = rng.random(n) < 0.2
    if is_val.all() or not is_val.any():
        is_val = np.arange(n) >= int(0.8 * n)
    return is_val


def _targets(labels: Mapping[str, np.ndarray], classes: np.ndarray) -> np.ndarray:
    lane = np.asarray(labels["lane"])
    one_hot = (lane[:, None] == classes[None, :]).astype(np.float64)
    return np.concatenate(
        [
            np.asarray(labels["speed"], np.float64)[:, None],
            np.asarray(labels["leader_distance"], np.float64)[:, None],
            one_hot,
        ],
        axis=1,
    )


def label_scores(pred: np.ndarray, labels: Mapping[str, np.ndarray], classes: np.ndarray) -> dict:
    """Both probes' scores of ``pred [m, 2 + C]`` = (speed, leader distance, one score per lane
    class in ``classes``; the arg-max is the predicted lane): ``{"speed", "leader_distance"}``
    R^2 and ``"lane"`` accuracy."""
    lane_pred = classes[np.argmax(pred[:, 2:], axis=1)]
    return {
        "speed": r2_score(labels["speed"], pred[:, 0]),
        "leader_distance": r2_score(labels["leader_distance"], pred[:, 1]),
        "lane": float(np.mean(lane_pred == np.asarray(labels["lane"]))),
    }


def linear_probe(
    train_x: np.ndarray,
    train_labels: Mapping[str, np.ndarray],
    test_x: np.ndarray,
    test_labels: Mapping[str, np.ndarray],
    train_episode: np.ndarray | None = None,
    seed: int = 0,
) -> dict:
    """Fits the probe on training embeddings and scores it on held-out ones.

    Args:
        train_x: ``[n, E]`` training embeddings.
        train_labels: ``{"speed", "lane", "leader_distance"}`` arrays ``[n]``.
        test_x: ``[m, E]`` held-out embeddings.
        test_labels: the same keys, ``[m]``.
        train_episode: ``[n]`` episode ids, so the strength is chosen on held-out episodes
            (frame-wise split if None).
        seed: for the validation split.

    Returns:
        ``{"speed_r2", "leader_distance_r2", "lane_accuracy", "lane_majority_accuracy",
        "lambda": {label: chosen strength}, "n_train", "n_test"}``.
    """
    check_labels(train_labels, test_labels)
    classes = np.unique(np.asarray(train_labels["lane"]))
    y_train = _targets(train_labels, classes)
    n = len(train_x)
    is_val = validation_split(n, train_episode, seed)
    val_labels = {k: np.asarray(v)[is_val] for k, v in train_labels.items()}
    path = RidgePath(train_x[~is_val], y_train[~is_val])
    best: dict[str, tuple[float, float]] = {}
    for lam in LAMBDAS:
        scores = label_scores(path.predict(train_x[is_val], lam), val_labels, classes)
        for name, value in scores.items():
            if name not in best or value > best[name][0]:
                best[name] = (value, lam)
    full = RidgePath(train_x, y_train)
    result: dict = {"lambda": {}}
    for name in ("speed", "leader_distance", "lane"):
        lam = best[name][1]
        scores = label_scores(full.predict(test_x, lam), test_labels, classes)
        result["lambda"][name] = lam
        key = "lane_accuracy" if name == "lane" else f"{name}_r2"
        result[key] = scores[name]
    majority = classes[np.argmax([(np.asarray(train_labels["lane"]) == c).sum() for c in classes])]
    result["lane_majority_accuracy"] = float(np.mean(np.asarray(test_labels["lane"]) == majority))
    result["n_train"] = int(n)
    result["n_test"] = int(len(test_x))
    return result
