"""A 2-layer MLP probe on frozen embeddings, beside the linear one (host driver, one jit).

The ridge probe asks what a linear map of the embedding recovers; an embedding can hold a label
nonlinearly (a lane as a band of positions, a distance as a magnitude) that a linear probe
scores near zero. This probe is one hidden layer (SiLU) with three heads on a shared trunk:
speed and leader distance regressed on standardised targets (MSE), lane classified (cross
entropy over the training frames' lanes). It is scored exactly like
:func:`~hanoiworld_jax.encoder.probe.linear_probe` on the held-out frames (R^2, accuracy with
the majority floor) and returns the same keys, so the two sit side by side in probe.json.

Model selection mirrors the ridge's strength search: it trains with AdamW on the training frames
outside the same episode-wise validation split
(:func:`~hanoiworld_jax.encoder.probe.validation_split`), scores the validation frames every
``eval_every`` steps, and keeps, per label, its best evaluation (early stopping; step 0, the
untrained probe, is the constant floor, see ``_init``). Unlike the ridge it is not refit on the
validation frames afterwards (a refit would be a second run of the same length). Features are
standardised with the fitting frames' statistics. Deterministic given the seed: the split, the
initialisation and the minibatches derive from it.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hanoiworld_jax.encoder.probe import check_labels, label_scores, validation_split

Params = dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class MLPProbeConfig:
    """Settings of the MLP probe (the defaults cost a few seconds on 3000 x 2048 features)."""

    hidden: int = 256
    """Width of the hidden layer."""
    steps: int = 300
    """AdamW steps (about 30 epochs of 2500 frames at batch 256: long enough to overfit, which
    the early stopping then undoes)."""
    batch_size: int = 256
    """Frames per step, drawn with replacement from the fitting frames."""
    eval_every: int = 20
    """Steps between validation scores (the candidates early stopping chooses among)."""
    lr: float = 1e-3
    """AdamW learning rate."""
    weight_decay: float = 1e-2
    """AdamW decoupled weight decay."""

    def __post_init__(self) -> None:
        for name in ("hidden", "steps", "batch_size", "eval_every", "lr"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"MLPProbeConfig.{name} must be positive, got {value}")
        if not self.weight_decay >= 0:
            raise ValueError(
                f"MLPProbeConfig.weight_decay must be non-negative, got {self.weight_decay}"
            )
        if self.steps % self.eval_every:
            raise ValueError(
                f"MLPProbeConfig.steps ({self.steps}) must be a multiple of eval_every "
                f"({self.eval_every})"
            )


def _init(key: jax.Array, in_dim: int, hidden: int, log_prior: jax.Array) -> Params:
    """``w1 [D, H]`` LeCun-normal, ``b1`` zero; ``w2 [H, 2 + C]`` zero and ``b2`` = (0, 0,
    log lane frequencies ``log_prior [C]``).

    Why: the untrained probe is then the constant floor (training mean, majority lane) rather
    than a random function (a LeCun-initialised output layer scores R^2 about -0.3 before any
    step), so early stopping can stop at step 0 where nothing transfers, as the ridge's largest
    strength does.
    """
    return {
        "w1": jax.random.normal(key, (in_dim, hidden)) / np.sqrt(in_dim),
        "b1": jnp.zeros(hidden),
        "w2": jnp.zeros((hidden, 2 + log_prior.shape[0])),
        "b2": jnp.concatenate([jnp.zeros(2), log_prior]),
    }


def _apply(params: Params, x: jax.Array) -> jax.Array:
    """``x [N, D]`` -> ``[N, 2 + C]``: standardised speed, leader distance, lane logits."""
    return jax.nn.silu(x @ params["w1"] + params["b1"]) @ params["w2"] + params["b2"]


def _loss(params: Params, x: jax.Array, y: jax.Array, lane: jax.Array) -> jax.Array:
    """MSE of both standardised regression targets ``y [B, 2]`` + cross entropy of ``lane [B]``
    (class indices): each term is about 1 for a probe that predicts nothing."""
    out = _apply(params, x)
    mse = jnp.mean(jnp.square(out[:, :2] - y), axis=0).sum()
    ce = optax.softmax_cross_entropy_with_integer_labels(out[:, 2:], lane).mean()
    return mse + ce


@functools.lru_cache(maxsize=4)
def _fitter(cfg: MLPProbeConfig) -> Callable[..., jax.Array]:
    """The whole training run, initialisation included, as one jitted function for ``cfg``.

    ``fit(x [n, D], y [n, 2], lane [n], x_eval [M, D], log_prior [C], key)
    -> [K + 1, M, 2 + C]``: the probe's outputs on ``x_eval`` before training and after each of
    the ``K = steps / eval_every`` chunks. One compile per config and feature shape (the
    encoders of a pipeline run share them) and one dispatch per probe: on a small set,
    compiling and host round trips, not the steps, would dominate.
    """
    optimizer = optax.adamw(cfg.lr, weight_decay=cfg.weight_decay)

    @jax.jit
    def fit(x, y, lane, x_eval, log_prior, key):
        key_init, key_steps = jax.random.split(key)
        params = _init(key_init, x.shape[1], cfg.hidden, log_prior)
        batch = min(cfg.batch_size, x.shape[0])  # a small set: no duplicate rows per batch

        def step(carry, step_key):
            params, opt_state = carry
            index = jax.random.randint(step_key, (batch,), 0, x.shape[0])
            grads = jax.grad(_loss)(params, x[index], y[index], lane[index])
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), None

        def chunk(carry, chunk_key):
            carry, _ = jax.lax.scan(step, carry, jax.random.split(chunk_key, cfg.eval_every))
            return carry, _apply(carry[0], x_eval)

        keys = jax.random.split(key_steps, cfg.steps // cfg.eval_every)
        _, outs = jax.lax.scan(chunk, (params, optimizer.init(params)), keys)
        return jnp.concatenate([_apply(params, x_eval)[None], outs])

    return fit


def mlp_probe(
    train_x: np.ndarray,
    train_labels: Mapping[str, np.ndarray],
    test_x: np.ndarray,
    test_labels: Mapping[str, np.ndarray],
    train_episode: np.ndarray | None = None,
    seed: int = 0,
    cfg: MLPProbeConfig = MLPProbeConfig(),
) -> dict:
    """Fits the MLP probe on training embeddings and scores it on held-out ones.

    Args:
        train_x: ``[n, E]`` training embeddings.
        train_labels: ``{"speed", "lane", "leader_distance"}`` arrays ``[n]``.
        test_x: ``[m, E]`` held-out embeddings.
        test_labels: the same keys, ``[m]``.
        train_episode: ``[n]`` episode ids, so early stopping sees held-out episodes
            (frame-wise split if None); the split is the linear probe's for the same seed.
        seed: split, initialisation and minibatches.
        cfg: network and optimisation settings.

    Returns:
        ``{"speed_r2", "leader_distance_r2", "lane_accuracy", "lane_majority_accuracy",
        "steps": {label: step of the parameters kept}, "hidden", "n_train", "n_test"}``.
    """
    check_labels(train_labels, test_labels)
    train_x = np.asarray(train_x, np.float32)
    n = len(train_x)
    is_val = validation_split(n, train_episode, seed)
    fit = ~is_val
    # Standardise with the fitting frames; a feature constant on them carries nothing the probe
    # could learn, and scaling it by a floored std would turn a held-out frame's tiny change into
    # a huge input the untrained weights then amplify: it is zeroed instead.
    mean = train_x[fit].mean(axis=0)
    std = train_x[fit].std(axis=0)
    scale = np.where(std > 1e-6, 1.0 / np.maximum(std, 1e-6), 0.0).astype(np.float32)

    def features(x: np.ndarray) -> jax.Array:
        return jnp.asarray((x - mean) * scale)

    classes = np.unique(np.asarray(train_labels["lane"]))
    reg = np.stack(
        [np.asarray(train_labels[k], np.float64) for k in ("speed", "leader_distance")], axis=1
    )
    y_mean, y_std = reg[fit].mean(axis=0), np.maximum(reg[fit].std(axis=0), 1e-8)
    y = jnp.asarray((reg[fit] - y_mean) / y_std, jnp.float32)
    lane = np.searchsorted(classes, np.asarray(train_labels["lane"])[fit])

    prior = np.bincount(lane, minlength=len(classes)) / len(lane)
    log_prior = jnp.asarray(np.log(np.maximum(prior, 1e-6)), jnp.float32)
    n_val = int(is_val.sum())
    x_eval = features(np.concatenate([train_x[is_val], np.asarray(test_x, np.float32)]))
    key = jax.random.key(seed)
    outs = np.asarray(
        _fitter(cfg)(features(train_x[fit]), y, jnp.asarray(lane), x_eval, log_prior, key),
        np.float64,
    )
    outs[..., :2] = outs[..., :2] * y_std + y_mean  # label units, what label_scores reads
    val_labels = {k: np.asarray(v)[is_val] for k, v in train_labels.items()}
    # Per label, the first evaluation with the best validation score (index 0: untrained).
    val_scores = [label_scores(out[:n_val], val_labels, classes) for out in outs]
    result: dict = {"steps": {}, "hidden": cfg.hidden}
    for name in ("speed", "leader_distance", "lane"):
        best = int(np.argmax([scores[name] for scores in val_scores]))
        scores = label_scores(outs[best, n_val:], test_labels, classes)
        result["steps"][name] = best * cfg.eval_every
        result["lane_accuracy" if name == "lane" else f"{name}_r2"] = scores[name]
    majority = classes[np.argmax([(np.asarray(train_labels["lane"]) == c).sum() for c in classes])]
    result["lane_majority_accuracy"] = float(np.mean(np.asarray(test_labels["lane"]) == majority))
    result["n_train"] = int(n)
    result["n_test"] = int(len(test_x))
    return result
