"""End to end: pretrain_encoder on a fake frame folder; training steps learn on a fixed batch."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import chex
import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from hanoiworld_jax.encoder import (
    PRESETS,
    FrameSet,
    ablation,
    load_bundle,
    load_frame_dir,
    pretrain_encoder,
)
from hanoiworld_jax.encoder.config import HeadConfig
from hanoiworld_jax.encoder.masking import random_patch_mask
from hanoiworld_jax.encoder.steps import head_loss
from hanoiworld_jax.nets.jepa_head import JEPAHead, ema_update, init_teacher

STEPS = 12


def fake_road_frames(n: int, seed: int) -> FrameSet:
    """Grey road, three lanes, a red ego in its lane and a blue leader ahead (labelled)."""
    rng = np.random.default_rng(seed)
    lane = rng.integers(0, 3, n).astype(np.int32)
    distance = rng.uniform(5.0, 40.0, n).astype(np.float32)
    speed = (20.0 + 0.2 * distance + rng.normal(0, 0.5, n)).astype(np.float32)
    return FrameSet(
        frames=draw_road(lane, distance),
        episode=np.arange(n) // 8,
        labels={"speed": speed, "lane": lane, "leader_distance": distance},
    )


def draw_road(lane: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """``[N, 64, 64, 3]`` frames: grey road, lane markings, the ego and its leader."""
    frames = np.full((len(lane), 64, 64, 3), 90, np.uint8)
    frames[:, [21, 42], :, :] = 230  # lane markings
    for i in range(len(lane)):
        row = 4 + 21 * lane[i]
        frames[i, row : row + 12, 8:18] = (220, 30, 30)
        col = 18 + int(distance[i])
        frames[i, row : row + 12, col : col + 10] = (30, 30, 220)
    return frames


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("encoder_run")
    fake_road_frames(96, seed=0).save(root / "frames" / "road.npz")
    cfg = dataclasses.replace(
        PRESETS["debug"],
        frame_dir=root / "frames",
        out_dir=root / "run",
        backbone_steps=STEPS,
        head_steps=STEPS,
        checkpoint_every=STEPS // 2,
        resume=False,
        mlp_probe=False,  # tests/encoder/test_mlp_probe.py covers it (9 fits cost seconds here)
        ablation_bundles=True,
    )
    bundle = pretrain_encoder(cfg)
    return cfg, bundle


def _rows(out: Path, stage: str) -> list[dict]:
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r["stage"] == stage]


def test_pretrain_encoder__writes_bundle_curves_metrics_probe(run):
    cfg, bundle = run
    out = cfg.out_dir
    assert bundle == out / "bundle"
    assert {p.name for p in bundle.iterdir()} == {
        "bundle.json",
        "backbone",
        "head.msgpack",
        "embed_norm.msgpack",
    }
    for png in ("curves.png", "curves_backbone.png"):
        image = iio.imread(out / png)
        assert image.ndim == 3 and image.shape[0] > 100
    for stage in ("backbone", "head"):
        steps = sorted(int(p.name) for p in (out / "checkpoints" / stage).iterdir())
        assert steps == [STEPS // 2, STEPS]  # orbax kept the last two
        assert [r["step"] for r in _rows(out, stage)] == list(range(1, STEPS + 1))
    assert {"loss/align", "loss/var", "loss/cov", "loss/total"} <= set(_rows(out, "head")[0])
    probe = json.loads((out / "probe.json").read_text())
    assert len(probe["random_seeds"]) == cfg.probe_random_encoders == 3
    assert probe["random"]["leader_distance_r2"] == pytest.approx(
        np.mean(probe["random"]["leader_distance_r2_per_seed"])
    )
    tokens = probe["backbone_tokens"]
    assert len(tokens["random_seeds"]) == 3
    for scores in (
        *(probe[n] for n in ("trained", "random", "pixels", "constant")),
        tokens["trained"],
        tokens["random"],
    ):
        assert np.isfinite([scores["speed_r2"], scores["leader_distance_r2"]]).all()
        assert 0.0 <= scores["lane_accuracy"] <= 1.0
    assert "mlp" not in probe["trained"]  # mlp_probe=False
    assert "| trained encoder |" in (out / "probe.md").read_text()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["frames"]["train"] + meta["frames"]["held_out"] == 96
    encoder = load_bundle(bundle)
    assert encoder.embed_dim == 2 * 2 * 16
    assert encoder.metadata["probe"] == probe
    assert encoder.metadata["variant"] == "trained"
    # embed_many pads to the probe's chunk size: reuses the probe's compiled embed.
    assert encoder.clip_frames == cfg.clip_frames == 2  # the default: (o_{t-1}, o_t) clips
    embeddings = encoder.embed_many(fake_road_frames(3, seed=1).clips(encoder.clip_frames))
    assert embeddings.shape == (3, 64) and np.isfinite(embeddings).all()
    # The agent reads the embedding standardised with the training frames' statistics.
    assert encoder.embed_norm is not None
    # (its statistics are the training split's; these are all 96 frames of the run.)
    standardised = encoder.embed_many(fake_road_frames(96, seed=0).clips(encoder.clip_frames))
    assert float(np.abs(standardised.mean(axis=0)).max()) < 0.5
    assert 0.7 < float(np.median(standardised.std(axis=0))) < 1.3
    raw = encoder.with_embed_norm(None).embed_many(fake_road_frames(3, seed=1).clips(2))
    np.testing.assert_allclose(
        embeddings, (raw - encoder.embed_norm["mean"]) / encoder.embed_norm["std"], atol=1e-4
    )


def _train_clips(cfg) -> np.ndarray:
    """The run's training split's encoder inputs (what its embedding statistics saw)."""
    train, _ = load_frame_dir(cfg.frame_dir).split_episodes(cfg.holdout_fraction, cfg.seed)
    return train.clips(cfg.clip_frames)


def test_pretrain_encoder__ablation_bundles_load_with_their_own_statistics(run):
    cfg, _ = run
    bundles = {v: load_bundle(cfg.out_dir / name) for v, name in ablation.VARIANT_DIRS.items()}
    assert {v: ablation.bundle_variant(b) for v, b in bundles.items()} == {
        v: v for v in ablation.VARIANT_DIRS
    }
    trained, random, random_head = (bundles[v] for v in ("trained", "random", "random_head"))
    clips = _train_clips(cfg)

    def same(a, b) -> bool:
        leaves = jax.tree.leaves(jax.tree.map(lambda x, y: bool(jnp.all(x == y)), a, b))
        return all(leaves)

    # random_head: the trained backbone, the random bundle's head; random: nothing trained.
    assert same(random_head.params["backbone"], trained.params["backbone"])
    assert same(random_head.params["head"], random.params["head"])
    assert not same(random_head.params["head"], trained.params["head"])
    assert not same(random.params["backbone"], trained.params["backbone"])
    for variant, encoder in bundles.items():
        assert (encoder.embed_dim, encoder.clip_frames) == (trained.embed_dim, trained.clip_frames)
        # Each standardises its own embeddings of the training frames to mean 0, std 1.
        x = encoder.embed_many(clips)
        assert float(np.abs(x.mean(axis=0)).max()) < 1e-3, variant
        assert float(np.median(x.std(axis=0))) == pytest.approx(1.0, abs=1e-3), variant
    # ... which the trained bundle's statistics would not do for a random encoder.
    raw = random.with_embed_norm(None).embed_many(clips)
    with_trained = (raw - trained.embed_norm["mean"]) / trained.embed_norm["std"]
    assert float(np.abs(with_trained.mean(axis=0)).max()) > 1.0


def test_write_ablation_bundles__from_the_run_directory_match_the_pipelines(run, tmp_path):
    cfg, _ = run
    paths = ablation.write_ablation_bundles(cfg.out_dir, out_dir=tmp_path)
    assert paths["random_head"] == tmp_path / "bundle_random_head"
    for variant in ("random", "random_head"):
        written = load_bundle(cfg.out_dir / ablation.VARIANT_DIRS[variant])
        derived = load_bundle(tmp_path / ablation.VARIANT_DIRS[variant])
        chex.assert_trees_all_equal(derived.params, written.params)
        chex.assert_trees_all_equal(derived.embed_norm, written.embed_norm)
        assert derived.metadata == written.metadata


def test_pretrain_encoder__both_stage_losses_fall(run):
    cfg, _ = run
    backbone = [r["loss/vjepa_l1"] for r in _rows(cfg.out_dir, "backbone")]
    head = [r["loss/total"] for r in _rows(cfg.out_dir, "head")]
    # By a margin: measured 0.88 (backbone) and 0.86 (head) of the first three steps' loss here,
    # and 0.9987 / 0.9978 with both learning rates at 1e-12 (batch noise alone).
    assert np.mean(backbone[-3:]) < 0.95 * np.mean(backbone[:3])
    assert np.mean(head[-3:]) < 0.95 * np.mean(head[:3])


def _load_script(name: str):
    path = Path(__file__).resolve().parents[2] / "experiments" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def test_head_vs_random_head_script__reproduces_the_runs_trained_head(run):
    cfg, _ = run
    script = _load_script("head_vs_random_head")
    result = script.compare(cfg.out_dir, random_heads=2)
    probe = json.loads((cfg.out_dir / "probe.json").read_text())
    # The head stage re-run with the run's seed, batches and keys is the run's head: same probe.
    for key in ("speed_r2", "leader_distance_r2", "lane_accuracy"):
        assert result["trained_head"][key] == pytest.approx(probe["trained"][key], abs=1e-9)
    assert len(result["random_heads"]["leader_distance_r2_per_seed"]) == 2
    assert result["head"]["residual"] is False


def test_probe_bundles_script__scores_the_ablation_bundles_as_the_runs_probe_did(run, tmp_path):
    cfg, bundle = run
    script = _load_script("probe_bundles")
    # The trained bundle once more under another name: an extra bundle row.
    result = script.probe_bundles(cfg.out_dir, [("again", bundle)], mlp=False)
    assert result["rows"] == ["trained", "random", "random_head", "again"]
    probe = json.loads((cfg.out_dir / "probe.json").read_text())
    # The bundles standardise their embedding and the ridge probe standardises its features,
    # so the bundles score as the run's probe scored the raw embeddings: the trained encoder,
    # and the random bundle, which is the probe's random encoder 0.
    for key in ("speed_r2", "leader_distance_r2", "lane_accuracy"):
        assert result["trained"][key] == pytest.approx(probe["trained"][key], abs=1e-6)
        assert result["again"][key] == result["trained"][key]
        assert result["random"][key] == pytest.approx(probe["random_seeds"][0][key], abs=1e-6)
        assert result["constant"][key] == pytest.approx(probe["constant"][key])
    text = script.markdown(result)
    assert "| random_head |" in text and "| constant floor |" in text
    with pytest.raises(SystemExit, match="row names must differ"):
        script.probe_bundles(cfg.out_dir, [("random", bundle)], mlp=False)
    with pytest.raises(SystemExit, match="no bundle.json"):
        script.probe_bundles(cfg.out_dir, [("missing", tmp_path)], mlp=False)
    with pytest.raises(SystemExit, match="has no config.json"):
        script.probe_bundles(tmp_path)


def test_pretrain_encoder__resume_skips_finished_stages(run):
    cfg, _ = run
    before = (cfg.out_dir / "metrics.jsonl").read_text()
    bundle = pretrain_encoder(dataclasses.replace(cfg, resume=True, probe=False))
    assert (cfg.out_dir / "metrics.jsonl").read_text() == before  # no step re-run
    assert load_bundle(bundle).embed_dim == 64


def test_pretrain_encoder__next_frame_head_learns_and_records_its_objective(tmp_path):
    # Drives in time: the leader closes in 2 px a frame in a fixed lane, episodes of 8 frames,
    # so o_{t+1} is predictable from o_t. Random frozen backbone (no pretraining): seconds.
    episode = np.arange(48) // 8
    lane = np.random.default_rng(1).integers(0, 3, 6)[episode].astype(np.int32)
    distance = (30.0 - 2.0 * (np.arange(48) % 8) + 2.0 * episode).astype(np.float32)
    FrameSet(frames=draw_road(lane, distance), episode=episode).save(tmp_path / "f" / "d.npz")
    steps = 12
    cfg = dataclasses.replace(
        PRESETS["debug"],
        frame_dir=tmp_path / "f",
        out_dir=tmp_path / "run",
        backbone_steps=0,
        head_steps=steps,
        head_objective="next",
        probe=False,
        checkpoint_every=steps,
        resume=False,
    )
    bundle = load_bundle(pretrain_encoder(cfg))
    rows = _rows(cfg.out_dir, "head")
    assert len(rows) == steps
    # By a margin: with the learner broken (zero updates) batch noise alone moves it < 0.2 %.
    for key in ("loss/total", "loss/align"):
        curve = [r[key] for r in rows]
        assert np.mean(curve[-3:]) < 0.95 * np.mean(curve[:3]), key
    assert bundle.metadata["head_objective"] == "next"
    assert json.loads((cfg.out_dir / "config.json").read_text())["head_objective"] == "next"
    # The agent's side is unchanged: one embedding of o_t per clip (o_{t-1}, o_t).
    embeddings = bundle.embed_many(fake_road_frames(3, seed=1).clips(bundle.clip_frames))
    assert embeddings.shape == (3, 2 * 2 * 16) and np.isfinite(embeddings).all()
    # A HanoiWorld run reading this bundle must say so (a silent mismatch is refused).
    from hanoiworld_jax.training import TrainConfig

    path = cfg.out_dir / "bundle"
    with pytest.raises(ValueError, match="trained with head objective 'next'"):
        TrainConfig(preset="debug", encoder=path)
    run = TrainConfig(preset="debug", encoder=path, encoder_head_objective="next")
    assert run.agent_name == "hanoiworld-next"


def test_head_loss__falls_on_a_fixed_batch():
    # Fixed backbone tokens (a smooth random field, so neighbours predict masked cells) and a
    # fixed mask: L_encoder of the student head must fall under Adam with the EMA teacher.
    head = HeadConfig(features=16, hidden=16, pool_grid=(2, 2))
    key_tokens, key_mask, key_init = jax.random.split(jax.random.key(0), 3)
    coarse = jax.random.normal(key_tokens, (4, 2, 2, 32))
    tokens = jax.image.resize(coarse, (4, 8, 8, 32), "bilinear").reshape(4, 64, 32)
    patch_mask = random_patch_mask(key_mask, 4, 64, 0.5)
    visible = jnp.take_along_axis(tokens, patch_mask.keep_ids[..., None], axis=1)
    init = jax.jit(JEPAHead(16, 16).init, static_argnums=3)
    params = init(key_init, tokens, patch_mask.mask, (8, 8))["params"]
    teacher = init_teacher(params)
    optimizer = optax.adam(3e-3)

    @jax.jit
    def update(params, teacher, opt_state):
        grads, metrics = jax.grad(head_loss, has_aux=True)(
            params, teacher, tokens, visible, patch_mask, (8, 8), head
        )
        updates, opt_state = optimizer.update(grads, opt_state)
        params = optax.apply_updates(params, updates)
        teacher = ema_update(teacher, {"bottleneck": params["bottleneck"]}, 0.996)
        return params, teacher, opt_state, metrics

    opt_state = optimizer.init(params)
    totals, variances = [], []
    for _ in range(40):
        params, teacher, opt_state, metrics = update(params, teacher, opt_state)
        totals.append(float(metrics["loss/total"]))
        variances.append(float(metrics["loss/var"]))
    assert np.mean(totals[-5:]) < 0.8 * np.mean(totals[:5])
    assert variances[-1] < variances[0]  # the variance hinge pushes embeddings apart


def test_encoder_device_modules__import_no_host_libraries():
    code = (
        "import sys\n"
        "import hanoiworld_jax.encoder.masking, hanoiworld_jax.encoder.steps\n"
        "import hanoiworld_jax.encoder.embed, hanoiworld_jax.nets.jepa_head\n"
        "import hanoiworld_jax.losses.jepa\n"
        "bad = [m for m in ('gymnasium', 'highway_env', 'pygame', 'torch') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == ""


def test_backbone_step__future_tubelet_objective_learns_on_fixed_clips():
    from hanoiworld_jax.encoder.config import DEBUG_BACKBONE, BackboneTrainConfig
    from hanoiworld_jax.encoder.masking import FUTURE
    from hanoiworld_jax.encoder.steps import make_backbone_step

    train = BackboneTrainConfig(
        steps=15, batch_size=4, lr=1e-3, mask_specs=(FUTURE,), clip_frames=4
    )
    init, step = make_backbone_step(DEBUG_BACKBONE, train, 64)
    frames = fake_road_frames(8, seed=3)
    clips = frames.clips(4, np.arange(4, 8))  # [4, 4, 64, 64, 3]: two tubelets each
    assert clips.shape == (4, 4, 64, 64, 3)
    state, jit_step, key = init(jax.random.key(0)), jax.jit(step), jax.random.key(1)
    losses = []
    for _ in range(train.steps):
        state, metrics = jit_step(state, clips, key)
        losses.append(float(metrics["loss/vjepa_l1"]))
    assert np.mean(losses[-3:]) < np.mean(losses[:3])
