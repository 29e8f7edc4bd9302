"""``pretrain_encoder``: the whole encoder stage, end to end (host world).

1. Frames: collect with scripted policies (or read a folder), cache as ``frames.npz``; split by
   episode into training frames and held-out frames (probe test set, never trained on).
2. Backbone: V-JEPA pretraining from scratch (skipped with a converted checkpoint); the EMA
   target encoder becomes the frozen backbone, as V-JEPA evaluates its target encoder.
3. Head: bottleneck + spatial predictor against the EMA teacher on the frozen backbone
   (``head_objective``: the paper's masked prediction of the same frame, or "next", the
   teacher's tokens of the episode's next frame).
4. Outputs in ``out_dir``: ``config.json``, ``meta.json``, ``metrics.jsonl``,
   ``curves.png`` (head: L1 alignment, variance, covariance, total: the paper's appendix
   figures), ``curves_backbone.png``, ``checkpoints/{backbone,head}`` (orbax),
   ``probe.json`` and ``probe.md`` (trained vs randomly initialised encoder, linear and MLP
   probes) and ``bundle/`` (with ``ablation_bundles``, also ``bundle_random/`` and
   ``bundle_random_head/``, see :mod:`~hanoiworld_jax.encoder.ablation`).
"""

from __future__ import annotations

import json
import platform
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from hanoiworld_jax.encoder.ablation import (
    ablation_metadata,
    random_encoder,
    write_variant_bundles,
)
from hanoiworld_jax.encoder.bundle import EncoderBundle, embedding_statistics, save_bundle
from hanoiworld_jax.encoder.clips import check_clip_frames
from hanoiworld_jax.encoder.config import PretrainConfig, resolve_backbone_config
from hanoiworld_jax.encoder.frames import LABEL_KEYS, FrameSet, collect_frames, load_frame_dir
from hanoiworld_jax.encoder.mlp_probe import mlp_probe
from hanoiworld_jax.encoder.probe import (
    constant_scores,
    linear_probe,
    mean_scores,
    pixel_features,
    probe_markdown,
)
from hanoiworld_jax.encoder.steps import make_backbone_step, make_head_step
from hanoiworld_jax.logging import cpu_info, git_commit
from hanoiworld_jax.vjepa2 import io as vjepa2_io

CURVE_PANELS = (
    ("loss/align", "L1 alignment (student predictor vs teacher bottleneck)"),
    ("loss/var", "Variance regularisation"),
    ("loss/cov", "Covariance regularisation"),
    ("loss/total", "Total encoder loss"),
)
"""Head-stage panels of curves.png: metric key and title (paper appendix figures)."""


class MetricsLog:
    """Appends metric rows to ``metrics.jsonl`` (one JSON object per line)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def write(self, row: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")

    def rows(self, stage: str) -> list[dict[str, Any]]:
        """Rows of one stage, last write wins per step (a resumed run may repeat steps)."""
        if not self.path.exists():
            return []
        by_step: dict[int, dict[str, Any]] = {}
        for line in self.path.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                if row.get("stage") == stage:
                    by_step[int(row["step"])] = row
        return [by_step[s] for s in sorted(by_step)]


def plot_curves(
    rows: list[dict[str, Any]], panels: tuple[tuple[str, str], ...], path: Path
) -> None:
    """One subplot per (metric, title) against the step; writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")  # headless, and never opens a window from a library call
    import matplotlib.pyplot as plt

    cols = 2 if len(panels) > 1 else 1
    rows_n = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows_n, cols, figsize=(5.5 * cols, 3.6 * rows_n), squeeze=False)
    steps = [r["step"] for r in rows]
    for ax, (key, title) in zip(axes.flat, panels, strict=False):
        ax.plot(steps, [r.get(key, np.nan) for r in rows], lw=1.4)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
        ax.set_ylabel(key)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _meta() -> dict[str, Any]:
    import flax
    import optax

    return {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "flax": flax.__version__,
        "optax": optax.__version__,
        "orbax": getattr(ocp, "__version__", None),
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.default_backend(),
        "git_commit": git_commit(),
        "cpu": cpu_info(),  # XLA compiles for the host CPU: bit-reproducible on one kind only
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _frames(cfg: PretrainConfig, out: Path) -> FrameSet:
    cache = out / "frames.npz"
    if cfg.frame_dir is not None:
        return load_frame_dir(cfg.frame_dir)
    if cfg.resume and cache.exists():
        cached = FrameSet.load(cache)
        if len(cached) == cfg.frames:
            return cached
    frames = collect_frames(
        cfg.task, cfg.frames, cfg.policies, seed=cfg.seed, progress=cfg.progress
    )
    frames.save(cache)
    return frames


def _checkpoint_manager(path: Path) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=2, create=True)
    return ocp.CheckpointManager(path.resolve(), options=options, item_names=("state", "meta"))


def _train_stage(
    stage: str,
    cfg: PretrainConfig,
    out: Path,
    init_state: Callable[[], Any],
    step_fn: Callable[[Any, np.ndarray], tuple[Any, dict[str, Any]]],
    frames: FrameSet,
    num_steps: int,
    batch_size: int,
    log: MetricsLog,
    clip_frames: int,
    next_frame: bool = False,
) -> Any:
    """Generic loop: sample a batch of clips, step, log every N, checkpoint every M (orbax).

    With ``next_frame`` a batch is the pair ``(clips at t, clips at t + 1)`` of frames t drawn
    from those whose next frame is in the same episode (:meth:`FrameSet.sample`).

    The state comes from the stage's latest checkpoint when resuming (restored against the
    abstract shapes of ``init_state``, so nothing is initialised or compiled for it), else from
    ``init_state()``.
    """
    from tqdm.auto import tqdm

    manager = _checkpoint_manager(out / "checkpoints" / stage)
    latest = manager.latest_step() if cfg.resume else None
    if latest is not None:
        restored = manager.restore(
            latest,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(jax.eval_shape(init_state)),
                meta=ocp.args.JsonRestore(),
            ),
        )
        state = restored.state
    else:
        state = init_state()
    start = int(state.step)
    stage_id = {"backbone": 0, "head": 1}[stage]
    bar = tqdm(total=num_steps, initial=start, desc=stage, disable=not cfg.progress, unit="step")
    t0 = time.perf_counter()
    try:
        for step in range(start, num_steps):
            # Per-step host RNG from (seed, stage, step): a resumed run draws the same batches.
            rng = np.random.default_rng((cfg.seed, stage_id, step))
            batch = frames.sample(rng, batch_size, clip_frames, next_frame=next_frame)
            state, metrics = step_fn(state, batch)
            done = step + 1
            if done % cfg.log_every == 0 or done == num_steps:
                row = {k: float(v) for k, v in jax.device_get(metrics).items()}
                row.update(stage=stage, step=done, wall_s=round(time.perf_counter() - t0, 3))
                log.write(row)
                main = row.get("loss/total", row.get("loss/vjepa_l1"))
                bar.set_postfix(loss=f"{main:.4f}")
            if done % cfg.checkpoint_every == 0 or done == num_steps:
                manager.save(
                    done,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardSave(state),
                        meta=ocp.args.JsonSave({"stage": stage, "step": done}),
                    ),
                )
            bar.update(1)
    finally:
        bar.close()
        manager.wait_until_finished()
        manager.close()
    return state


def _probe(
    cfg: PretrainConfig,
    trained: EncoderBundle,
    randoms: list[EncoderBundle],
    train: FrameSet,
    test: FrameSet,
) -> dict[str, Any]:
    """probe.json: the trained encoder, the random encoders (mean and each), the same for the
    backbone tokens alone (pooled like the embedding, no head), pixels and the constant
    (training mean / majority lane) floor. Each entry is the linear probe's result, with the
    MLP probe's beside it under "mlp" (when ``cfg.mlp_probe``)."""
    missing = [k for k in LABEL_KEYS if k not in train.labels or k not in test.labels]
    if missing:
        return {"skipped": f"frames carry no probe labels {missing} (a frame folder without them)"}
    train_clips, test_clips = train.clips(cfg.clip_frames), test.clips(cfg.clip_frames)

    def score(train_x: np.ndarray, test_x: np.ndarray) -> dict[str, Any]:
        """The linear probe's scores, with the MLP probe's under "mlp" (same frames, split)."""
        args = (train_x, train.labels, test_x, test.labels)
        result = linear_probe(*args, train_episode=train.episode, seed=cfg.seed)
        if cfg.mlp_probe:
            result["mlp"] = mlp_probe(*args, train_episode=train.episode, seed=cfg.seed)
        return result

    def score_encoder(encoder: EncoderBundle) -> dict[str, Any]:
        t0 = time.perf_counter()
        train_x, test_x = encoder.embed_many(train_clips), encoder.embed_many(test_clips)
        embed_s = time.perf_counter() - t0
        scores = score(train_x, test_x)
        scores["embed_frames_per_s"] = round((len(train) + len(test)) / embed_s, 1)
        return scores

    def score_backbone(encoder: EncoderBundle) -> dict[str, Any]:
        return score(
            encoder.backbone_features_many(train_clips),
            encoder.backbone_features_many(test_clips),
        )

    per_seed = [score_encoder(encoder) for encoder in randoms]
    backbone_per_seed = [score_backbone(encoder) for encoder in randoms]
    return {
        "trained": score_encoder(trained),
        "random": mean_scores(per_seed),
        "random_seeds": per_seed,
        # The backbones' own tokens, pooled as the embedding is: did backbone pretraining learn,
        # apart from what the head stage does?
        "backbone_tokens": {
            "trained": score_backbone(trained),
            "random": mean_scores(backbone_per_seed),
            "random_seeds": backbone_per_seed,
        },
        # No encoder at all: how much of each label a linear map of the pixels already has.
        "pixels": score(pixel_features(train_clips), pixel_features(test_clips)),
        "constant": constant_scores(train.labels, test.labels),
        "embed_dim": trained.embed_dim,
        "clip_frames": cfg.clip_frames,
        "held_out_episodes": int(len(np.unique(test.episode))),
    }


def pretrain_encoder(cfg: PretrainConfig) -> Path:
    """Runs the encoder stage end to end and writes the encoder bundle.

    Args:
        cfg: the run's configuration (see :class:`PretrainConfig`; presets in ``PRESETS``).

    Returns:
        Path of the encoder bundle (``cfg.out_dir / "bundle"``), loadable with
        :func:`hanoiworld_jax.encoder.load_bundle`.
    """
    wall0 = time.perf_counter()
    cpu0 = time.process_time()  # all threads of this process: robust to a shared machine
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    meta = _meta()
    log = MetricsLog(out / "metrics.jsonl")
    if not cfg.resume:
        # A fresh run: stale rows and checkpoints would mix two runs (and orbax refuses to
        # save a step that already exists).
        log.path.unlink(missing_ok=True)
        shutil.rmtree(out / "checkpoints", ignore_errors=True)
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    frames = _frames(cfg, out)
    train, held_out = frames.split_episodes(cfg.holdout_fraction, cfg.seed)
    if len(train) < cfg.batch_size:
        raise ValueError(
            f"only {len(train)} training frames after holding out {cfg.holdout_fraction:.0%} "
            f"of the episodes, fewer than batch_size={cfg.batch_size}; give more frames"
        )
    if cfg.head_objective == "next" and not len(train.next_pair_index()):
        # Fail before backbone pretraining spends its minutes, not at the head stage.
        raise ValueError(
            "head_objective 'next' needs frames with a next frame in the same episode; none "
            f"of the {len(train)} training frames has one (every episode is one frame long)"
        )
    timings["frames_s"] = time.perf_counter() - t0

    root = jax.random.key(cfg.seed)
    key_backbone, key_head, key_random, key_steps = jax.random.split(root, 4)

    t0 = time.perf_counter()
    init_bb = None
    if cfg.backbone_checkpoint is not None:
        backbone, backbone_params = vjepa2_io.load(cfg.backbone_checkpoint)
        backbone_config = backbone.config
        check_clip_frames(cfg.clip_frames, backbone_config.tubelet_size)
        backbone_source = f"converted checkpoint {cfg.backbone_checkpoint}"
    else:
        backbone_config = resolve_backbone_config(cfg.backbone)
        check_clip_frames(cfg.clip_frames, backbone_config.tubelet_size)
        init_bb, step_bb = make_backbone_step(backbone_config, cfg.backbone_train, cfg.image_size)
        if cfg.backbone_steps == 0:
            state_bb = init_bb(key_backbone)  # the random initialisation, kept frozen
        else:
            # Not donated: orbax may still be reading the previous state while the next step
            # runs, and the tiny states make donation's memory saving irrelevant on CPU.
            jit_bb = jax.jit(step_bb)
            key_bb_steps = jax.random.fold_in(key_steps, 0)
            state_bb = _train_stage(
                "backbone",
                cfg,
                out,
                lambda: init_bb(key_backbone),
                lambda s, b: jit_bb(s, b, key_bb_steps),
                train,
                cfg.backbone_steps,
                cfg.batch_size,
                log,
                cfg.pretrain_clip_frames,
            )
        # V-JEPA evaluates (and releases) its EMA target encoder, the smoother of the two.
        backbone_params = state_bb.target
        backbone_source = f"V-JEPA pretraining from scratch, {cfg.backbone_steps} steps"
    timings["backbone_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    init_head, step_head = make_head_step(backbone_config, cfg.head, cfg.head_train, cfg.image_size)
    jit_head = jax.jit(step_head)
    key_head_steps = jax.random.fold_in(key_steps, 1)
    state_head = _train_stage(
        "head",
        cfg,
        out,
        lambda: init_head(key_head),
        lambda s, b: jit_head(s, backbone_params, b, key_head_steps),
        train,
        cfg.head_steps,
        cfg.batch_size,
        log,
        cfg.clip_frames,
        next_frame=cfg.head_objective == "next",
    )
    timings["head_s"] = time.perf_counter() - t0

    plot_curves(log.rows("head"), CURVE_PANELS, out / "curves.png")
    if cfg.backbone_checkpoint is None and cfg.backbone_steps > 0:
        plot_curves(
            log.rows("backbone"),
            (
                ("loss/vjepa_l1", "V-JEPA L1 (predictor vs layer-normed EMA target)"),
                ("target_std", "Target token std across the batch (collapse monitor)"),
            ),
            out / "curves_backbone.png",
        )

    trained = EncoderBundle(
        backbone_config,
        backbone_params,
        cfg.head,
        state_head.params,
        cfg.image_size,
        clip_frames=cfg.clip_frames,
    )
    probe: dict[str, Any] = {"skipped": "probe disabled (probe=False)"}
    if cfg.probe:
        t0 = time.perf_counter()
        randoms = [
            random_encoder(
                cfg, backbone_config, init_head, init_bb, jax.random.fold_in(key_random, i)
            )
            for i in range(cfg.probe_random_encoders)
        ]
        probe = _probe(cfg, trained, randoms, train, held_out)
        timings["probe_s"] = time.perf_counter() - t0
    (out / "probe.json").write_text(json.dumps(probe, indent=2) + "\n")
    (out / "probe.md").write_text(probe_markdown(probe))

    # Standardise the embedding the agent reads with the training frames' statistics
    # (embedding_statistics says why); the probe above scored the raw embedding.
    train_clips = train.clips(cfg.clip_frames)
    embed_norm = embedding_statistics(trained.embed_many(train_clips))
    if cfg.ablation_bundles:
        # The agent-level ablation's encoders; the random one is the probe's random encoder 0.
        t0 = time.perf_counter()
        random = random_encoder(
            cfg, backbone_config, init_head, init_bb, jax.random.fold_in(key_random, 0)
        )
        metadata = ablation_metadata(cfg, out, cfg.seed, len(train))
        write_variant_bundles(out, trained, random, train_clips, metadata)
        timings["ablation_bundles_s"] = time.perf_counter() - t0

    timings["total_s"] = time.perf_counter() - wall0
    timings["total_cpu_s"] = time.process_time() - cpu0
    meta["timings_s"] = {k: round(v, 1) for k, v in timings.items()}
    meta["frames"] = {"train": len(train), "held_out": len(held_out)}
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return save_bundle(
        out / "bundle",
        backbone_config,
        backbone_params,
        cfg.head,
        state_head.params,
        cfg.image_size,
        metadata={
            "task": cfg.task,
            "backbone_source": backbone_source,
            "backbone_name": None if cfg.backbone_checkpoint else cfg.backbone,
            "head_steps": cfg.head_steps,
            "head_objective": cfg.head_objective,
            "mask_ratio": cfg.mask_ratio,
            "ema_tau": cfg.ema_tau,
            "train_frames": len(train),
            "probe": probe,
            "seed": cfg.seed,
            "variant": "trained",  # of the encoder ablation (encoder.ablation)
        },
        clip_frames=cfg.clip_frames,
        embed_norm=embed_norm,
    )
