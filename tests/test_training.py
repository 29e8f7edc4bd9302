"""The `hanoiworld train` loop end to end at the debug size: run directory, resume, Ctrl-C, NaN."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from hanoiworld_jax.agents.config import AgentConfig, WorldModelConfig
from hanoiworld_jax.checkpoint import Checkpointer
from hanoiworld_jax.config_overrides import overrides_class
from hanoiworld_jax.encoder import PRESETS, pretrain_encoder
from hanoiworld_jax.envs import ACTION_NAMES
from hanoiworld_jax.evaluation import EvalConfig
from hanoiworld_jax.logging import read_metrics
from hanoiworld_jax.replay import TransitionQueue
from hanoiworld_jax.training import NonFiniteLossError, TrainConfig, curves, evaluate_run, train
from hanoiworld_jax.training.selection import CurveSelection


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    out = tmp_path_factory.mktemp("encoder")
    cfg = dataclasses.replace(PRESETS["debug"], task="highway-fast", out_dir=out, probe=False)
    return pretrain_encoder(cfg)


def debug_config(run_dir, bundle, **kwargs) -> TrainConfig:
    defaults = dict(
        preset="debug",
        task="highway-fast",
        encoder=bundle,
        run_dir=run_dir,
        env_steps=60,
        warmup_steps=20,
        eval_episodes=1,
        progress=False,
    )
    defaults.update(kwargs)
    return TrainConfig(**defaults)


def test_train__debug_run_writes_the_whole_run_directory_and_refuses_to_overwrite_it(
    tmp_path, bundle
):
    run_dir = tmp_path / "run"
    summary = train(debug_config(run_dir, bundle))
    for name in (
        "config.json",
        "meta.json",
        "metrics.jsonl",
        "replay.npz",
        "report.md",
        "world_model_losses.png",
        "returns.png",
        "timings.json",
        "eval/summary.json",
        "eval/episode_000.mp4",
    ):
        assert (run_dir / name).exists(), name
    assert summary["episodes"] == 1 and summary["first_seed"] == 100_000
    # The final evaluation's greedy actions, shared out over highway-env's five meta-actions.
    assert list(summary["action_fractions"]) == [
        "LANE_LEFT",
        "IDLE",
        "LANE_RIGHT",
        "FASTER",
        "SLOWER",
    ]
    assert sum(summary["action_fractions"].values()) == pytest.approx(1.0)
    assert (
        "Actions of the evaluation (share of the greedy decisions): final: "
        in (run_dir / "report.md").read_text()
    )
    meta = json.loads((run_dir / "meta.json").read_text())
    assert "jax" in meta["versions"]
    train_records = read_metrics(run_dir / "metrics.jsonl", kind="train")
    # 40 post-warm-up env steps at 8 replayed steps per env step, B2 x T8 per update: 20 updates.
    assert [r["step"] for r in train_records] == list(range(1, 21))
    for key in (
        "loss/model",
        "loss/dynamics",
        "loss/representation",
        "loss/reward",
        "loss/continuation",
        "loss/kl",
    ):
        assert train_records[-1][key] is not None, key
    timings = json.loads((run_dir / "timings.json").read_text())
    assert timings["updates"] == 20 and timings["env_steps"] == 60
    # Training episodes carry the driving tasks' wreck fields, and the report counts them.
    episodes = read_metrics(run_dir / "metrics.jsonl", kind="episode")
    assert episodes, "60 random-policy steps on highway-fast finish at least one episode"
    for record in episodes:
        assert record["npc_crashed"] in (0.0, 1.0)
        assert record["crashed_after_npc_crash"] <= record["crashed"]
    assert f"Training episodes: {len(episodes)}, " in (run_dir / "report.md").read_text()
    assert (run_dir / "checkpoints" / "20").exists()
    # A finished run is never overwritten: training into it again asks for --resume (this
    # run's directory serves, rather than a second run of its own: a minute of CI less).
    with pytest.raises(ValueError, match="--resume"):
        train(debug_config(run_dir, bundle))


def test_train__resume_continues_counters_and_replay(tmp_path, bundle, capsys):
    run_dir = tmp_path / "run"
    curve = dict(eval_every=10, curve_episodes=1, checkpoint_every=10)
    train(debug_config(run_dir, bundle, env_steps=40, **curve))
    first = json.loads((run_dir / "timings.json").read_text())
    capsys.readouterr()
    train(debug_config(run_dir, bundle, env_steps=60, resume=True, **curve))
    assert "at update 10, env step 40" in capsys.readouterr().err
    second = json.loads((run_dir / "timings.json").read_text())
    assert first["updates"] == 10 and second["updates"] == 20
    assert second["env_steps"] == 60
    steps = [r["step"] for r in read_metrics(run_dir / "metrics.jsonl", kind="train")]
    assert steps == list(range(1, 21))  # no update lost or repeated
    # The learning curve: one evaluation every 10 updates, across the resume, on fixed seeds.
    evals = read_metrics(run_dir / "metrics.jsonl", kind="eval")
    assert [r["updates"] for r in evals] == [10, 20]
    assert [r["step"] for r in evals] == [40, 60]
    for r in evals:
        assert r["collision_rate"] in (0.0, 1.0) and r["reward_paper"] is not None
        assert sum(r[f"action/{a}"] for a in ACTION_NAMES) == pytest.approx(1.0)
    for update in (10, 20):
        summary = json.loads((run_dir / f"curve/update_{update:07d}/summary.json").read_text())
        assert summary["seeds"] == [200_000]
    actions = read_metrics(run_dir / "metrics.jsonl", kind="actions")
    assert sum(sum(r[f"count/{a}"] for a in ACTION_NAMES) for r in actions) == 60
    assert [r["warmup"] for r in actions][:2] == [1.0, 1.0] and actions[-1]["warmup"] == 0.0
    for name in ("learning_curve.png", "actions.png", "reward_calibration.png"):
        assert (run_dir / name).exists(), name
    # The figure's star: the final evaluation, at the run's last env step.
    final = curves._final_evaluation(run_dir, default_step=0)
    assert final is not None and final["step"] == 60 and final["summary"]["seeds"] == [100_000]
    report = (run_dir / "report.md").read_text()
    assert "## Learning curve" in report and "Learning bar on highway-fast" in report
    assert "## Reward head calibration" in report
    assert "One-step prediction of the next observation by the prior" in report
    # The selected checkpoint: the best curve point (lowest collision rate, then return; the
    # earlier on a tie), across the resume, holding the state of that update exactly.
    best = max(evals, key=lambda r: (-r["collision_rate"], r["reward"], -r["updates"]))
    selection = CurveSelection(run_dir, read_only=True)
    try:
        checkpoints = Checkpointer(run_dir / "checkpoints", read_only=True)
        expected, _ = checkpoints.restore(_state_template(run_dir), best["updates"])
        checkpoints.close()
        state, point = selection.restore(expected)
    finally:
        selection.close()
    assert point["updates"] == best["updates"] and point["env_steps"] == best["step"]
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(expected.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Evaluated on the final seeds beside the final checkpoint (unless it is the final one).
    assert (run_dir / "eval_selected" / "summary.json").exists() == (best["updates"] != 20)
    summary = evaluate_run(EvalConfig(run_dir=run_dir, episodes=1, seed=5, checkpoint="selected"))
    assert summary["checkpoint"] == "selected"
    assert (run_dir / "eval_selected_seed5" / "summary.json").exists()
    calibration = np.load(run_dir / "reward_calibration.npz")
    valid = calibration["pred_valid"]
    assert valid.any() and np.all(calibration["pred_other"][valid] >= 0.0)
    queue = TransitionQueue.load(run_dir / "replay.npz")
    np.testing.assert_array_equal(calibration["observed"], queue.read_stream(0)["reward"])
    # The seconds so far travel with the checkpoint: resuming the finished run (only its final
    # evaluation is redone, as after a kill during that evaluation) keeps the training's seconds
    # in timings.json instead of starting them from zero.
    train(debug_config(run_dir, bundle, env_steps=60, resume=True, **curve))
    third = json.loads((run_dir / "timings.json").read_text())
    assert third["updates"] == 20
    for phase in ("collect", "train", "sample"):
        assert third[phase] == pytest.approx(second[phase]) and third[phase] > 0, phase


def _state_template(run_dir):
    """A freshly initialised train state of the run's agent (the structure to restore into)."""
    import jax

    from hanoiworld_jax.agents.registry import agent_module
    from hanoiworld_jax.training.agent import build_agent
    from hanoiworld_jax.training.observation import setup_observation
    from hanoiworld_jax.training.run_eval import train_config_from_json

    saved = json.loads((run_dir / "config.json").read_text())
    cfg = train_config_from_json(saved["train"])
    agent = build_agent(cfg, setup_observation(cfg, saved["encoder_bundle"]))
    return agent_module(agent).init_state(agent, jax.random.PRNGKey(0))


def test_train__ctrl_c_saves_a_checkpoint_first(tmp_path, bundle, monkeypatch):
    from hanoiworld_jax.envs.collector import Collector

    real_collect = Collector.collect
    calls = {"n": 0}

    def collect_then_interrupt(self, policy, num_steps):
        calls["n"] += 1
        if calls["n"] == 5:  # after warm-up and some updates
            raise KeyboardInterrupt
        return real_collect(self, policy, num_steps)

    monkeypatch.setattr(Collector, "collect", collect_then_interrupt)
    run_dir = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train(debug_config(run_dir, bundle, env_steps=100, checkpoint_every=1000))
    steps = sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [10]  # no periodic save; 40 env steps, 20 after warm-up: 10 updates


def test_train__non_finite_loss_stops_naming_it_and_keeps_last_checkpoint(
    tmp_path, bundle, monkeypatch
):
    from hanoiworld_jax.agents import world_model_agent

    real_make = world_model_agent.make_train_step

    def poisoned_make_train_step(agent, **kwargs):
        step = real_make(agent, **kwargs)

        def poisoned(state, batch, key):
            state, metrics = step(state, batch, key)
            if int(state.step) > 6:
                metrics = dict(metrics, finite=False)
                metrics["loss/reward"] = float("nan")
            return state, metrics

        return poisoned

    monkeypatch.setattr(world_model_agent, "make_train_step", poisoned_make_train_step)
    run_dir = tmp_path / "run"
    with pytest.raises(NonFiniteLossError, match="loss/reward"):
        train(debug_config(run_dir, bundle, env_steps=100, checkpoint_every=5))
    steps = sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [5]


def test_evaluate_run__reloads_the_trained_agent_on_new_seeds(tmp_path, bundle):
    run_dir = tmp_path / "run"
    # A size override: evaluate_run must rebuild the overridden network to restore it.
    sizes = overrides_class(AgentConfig)(world_model=overrides_class(WorldModelConfig)(deter=24))
    # The final evaluation's env in a worker process (eval_workers 2; its one episode): the
    # records are compared with evaluate_run's, one env in this process, below.
    train(debug_config(run_dir, bundle, env_steps=40, agent_config=sizes, eval_workers=2))
    assert json.loads((run_dir / "eval" / "summary.json").read_text())["workers"] == 2
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["agent"]["world_model"]["deter"] == 24
    assert saved["agent_overrides"] == {"agent_config.world_model.deter": 24}
    # No --task: the run's own (highway-fast), not the scripted evaluation's default (merge).
    cfg = EvalConfig(run_dir=run_dir, episodes=1, seed=5, render=True)
    assert cfg.out_dir == run_dir / "eval_seed5"
    summary = evaluate_run(cfg)
    assert summary["policy"] == "hanoiworld" and summary["seeds"] == [5]
    assert summary["task"] == "highway-fast" and summary["action"] == "discrete"
    assert summary["action_choice"] == "mode"
    assert (run_dir / "eval_seed5" / "summary.json").exists()
    # On the run's own evaluation seeds it gives the final evaluation's episodes again (the
    # run's eval key, not one from the episode seeds: the RSSM samples its posterior).
    again = evaluate_run(EvalConfig(run_dir=run_dir, episodes=1, seed=100_000, out=tmp_path / "a"))
    assert again["seeds"] == [100_000]
    assert (tmp_path / "a" / "episodes.jsonl").read_text() == (
        run_dir / "eval" / "episodes.jsonl"
    ).read_text()
    # Two episodes at once, each env in a worker process and the agent in a thread per
    # worker: the records of one env here.
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        cfg = EvalConfig(run_dir=run_dir, episodes=2, seed=100_000, workers=workers, out=out)
        assert evaluate_run(cfg)["episodes"] == 2
    assert (tmp_path / "w2" / "episodes.jsonl").read_text() == (
        tmp_path / "w1" / "episodes.jsonl"
    ).read_text()
    # --sample draws the actions (seeded per episode: the same records twice), in its own dir.
    sampled = [
        evaluate_run(EvalConfig(run_dir=run_dir, episodes=1, seed=5, sample=True, out=out))
        for out in (tmp_path / "s1", tmp_path / "s2")
    ]
    assert sampled[0]["action_choice"] == "sample"
    assert (tmp_path / "s1" / "episodes.jsonl").read_text() == (
        tmp_path / "s2" / "episodes.jsonl"
    ).read_text()
    assert EvalConfig(run_dir=run_dir, sample=True).out_dir == run_dir / "eval_sample_seed0"
    _imagine_writes_videos_and_never_touches_the_world_model(run_dir, tmp_path)
    # No evaluation during training (debug: eval_every 0), so nothing was selected: named.
    with pytest.raises(FileNotFoundError, match="--checkpoint final"):
        evaluate_run(EvalConfig(run_dir=run_dir, episodes=1, checkpoint="selected"))
    with pytest.raises(ValueError, match="give --run-dir"):
        EvalConfig(checkpoint="selected")


def _imagine_writes_videos_and_never_touches_the_world_model(run_dir, tmp_path):
    """`hanoiworld imagine` on a HanoiWorld debug run: its probe decoder learns, the agent's
    parameters stay exactly what the checkpoint holds, and the videos and figure are written."""
    from hanoiworld_jax.envs import make_task_env
    from hanoiworld_jax.training.imagine import ImagineConfig, fit_probe_decoder, run_imagine
    from hanoiworld_jax.training.run_eval import load_trained_agent

    cfg = ImagineConfig(
        run_dir=run_dir, episodes=1, horizon=3, max_steps=8, probe_episodes=1, probe_steps=20,
        probe_depth=2, out=tmp_path / "imagine",
    )  # fmt: skip
    trained = load_trained_agent(run_dir)
    before = jax.tree.map(np.array, trained.state.params)
    env = make_task_env("highway-fast")
    probe, losses, frames = fit_probe_decoder(trained, env, cfg, jax.random.PRNGKey(0))
    env.close()
    assert frames == 8 and losses[-1] < losses[0]  # the probe trained ...
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(trained.state.params), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))  # ... and the agent did not change
    summary = run_imagine(cfg)
    assert summary["agent"] == "hanoiworld" and summary["restarts"] == 3  # t0 = 0, 3, 6
    assert summary["counts"] == [3, 3, 2, 2] and summary["probe_loss"][1] < summary["probe_loss"][0]
    assert np.isfinite(summary["frame_mse"]).all() and summary["still_mse"][0] == 0.0
    for name in ("episode_000.mp4", "imagination_error.png", "imagine_summary.json"):
        assert (tmp_path / "imagine" / name).stat().st_size > 0, name


def test_train__dreamerv3_debug_run_replays_frames(tmp_path):
    run_dir = tmp_path / "run"
    cfg = TrainConfig(
        agent="dreamerv3",
        preset="debug",
        task="highway-fast",
        run_dir=run_dir,
        env_steps=40,
        warmup_steps=20,
        eval_episodes=1,
        progress=False,
    )
    summary = train(cfg)
    queue = TransitionQueue.load(run_dir / "replay.npz")
    assert "frame" in queue.spec and "embed" not in queue.spec
    assert json.loads((run_dir / "config.json").read_text())["encoder_bundle"] is None
    assert summary["policy"] == "dreamerv3"
    records = read_metrics(run_dir / "metrics.jsonl", kind="train")
    assert len(records) == 10 and records[-1]["loss/decoder"] is not None
    # `hanoiworld imagine` decodes with the agent's own decoder (no probe).
    from hanoiworld_jax.training.imagine import ImagineConfig, run_imagine

    imagined = run_imagine(ImagineConfig(run_dir=run_dir, episodes=1, horizon=4, max_steps=6))
    assert imagined["decoder"] == "the agent's own decoder" and imagined["probe_loss"] is None
    assert imagined["counts"] == [2, 2, 1, 1, 1]  # restarts at t0 = 0 and 4 of 6 steps
    assert (run_dir / "imagine" / "episode_000.mp4").exists()


def test_train_config__encoder_is_only_for_hanoiworld(tmp_path):
    with pytest.raises(ValueError, match="pixels"):
        TrainConfig(agent="dreamerv3", encoder=tmp_path)


def test_resolve_encoder__next_head_objective_trains_its_own_cached_bundle(tmp_path, monkeypatch):
    import hanoiworld_jax.encoder as encoder_lib
    from hanoiworld_jax.training import resolve_encoder

    seen = []
    monkeypatch.setattr(encoder_lib, "pretrain_encoder", lambda cfg: seen.append(cfg) or "b")
    monkeypatch.chdir(tmp_path)
    for objective in ("masked", "next"):
        resolve_encoder(TrainConfig(preset="debug", encoder_head_objective=objective))
    assert [cfg.head_objective for cfg in seen] == ["masked", "next"]
    # Masked bundles keep their cache names; the next-frame head is never mistaken for one.
    assert seen[0].out_dir.name == "highway-fast_debug_clip2_std_seed0"
    assert seen[1].out_dir.name == "highway-fast_debug_clip2_next_std_seed0"
    with pytest.raises(ValueError, match=r"encoder_head_objective must be one of \('masked'"):
        TrainConfig(encoder_head_objective="future")
    with pytest.raises(ValueError, match="--agent dreamerv3 has none"):
        TrainConfig(agent="dreamerv3", encoder_head_objective="next")


def test_train__encoder_may_be_a_converted_vjepa2_checkpoint(tmp_path, monkeypatch):
    import jax
    import numpy as np

    from hanoiworld_jax import vjepa2
    from hanoiworld_jax.encoder.config import DEBUG_BACKBONE

    # A "converted checkpoint": what `hanoiworld convert-vjepa2` writes (random weights).
    module = vjepa2.VisionTransformer(DEBUG_BACKBONE)
    params = module.init(jax.random.PRNGKey(0), np.zeros((1, 1, 64, 64, 3), np.float32))
    checkpoint = tmp_path / "converted"
    vjepa2.save(checkpoint, DEBUG_BACKBONE, params["params"])
    monkeypatch.chdir(tmp_path)  # the head stage's bundle is cached under ./runs/encoders/
    run_dir = tmp_path / "run"
    train(debug_config(run_dir, checkpoint, env_steps=30))
    bundle = json.loads((run_dir / "config.json").read_text())["encoder_bundle"]
    assert "_on_converted_" in bundle
    meta = json.loads((tmp_path / bundle / "bundle.json").read_text())
    assert meta["metadata"]["backbone_name"] is None  # the backbone came from the checkpoint


def test_train__vqvae_debug_run_resumes_and_reevaluates(tmp_path):
    run_dir = tmp_path / "run"

    def cfg(env_steps, resume=False):
        return TrainConfig(
            agent="vqvae",
            preset="debug",
            task="highway-fast",
            run_dir=run_dir,
            env_steps=env_steps,
            warmup_steps=20,
            eval_episodes=1,
            progress=False,
            resume=resume,
        )

    summary = train(cfg(40))
    assert summary["policy"] == "vqvae"
    queue = TransitionQueue.load(run_dir / "replay.npz")
    assert "frame" in queue.spec and "embed" not in queue.spec
    records = read_metrics(run_dir / "metrics.jsonl", kind="train")
    assert len(records) == 10 and records[-1]["dynamics/code_nll"] is not None
    assert (run_dir / "world_model_losses.png").exists()
    train(cfg(60, resume=True))
    steps = [r["step"] for r in read_metrics(run_dir / "metrics.jsonl", kind="train")]
    assert steps == list(range(1, 21))
    again = evaluate_run(
        EvalConfig(task="highway-fast", run_dir=run_dir, episodes=1, seed=5, render=True)
    )
    assert again["policy"] == "vqvae" and again["seeds"] == [5]


def test_train_config__vqvae_is_discrete_only():
    with pytest.raises(ValueError, match="discrete actions only"):
        TrainConfig(agent="vqvae", action="continuous")


def _deter_energy(inputs):
    """A user world-model term for the tests: mean squared deterministic state, [B, T]."""
    import jax.numpy as jnp

    return jnp.mean(jnp.square(inputs.deter), axis=-1)


def test_train__user_loss_terms_reach_the_run_and_are_logged(tmp_path, bundle):
    from hanoiworld_jax.losses import LossTerm

    run_dir = tmp_path / "run"
    train(
        debug_config(run_dir, bundle, env_steps=30),
        world_model_losses={"deter_energy": LossTerm(_deter_energy, 0.5)},
    )
    records = read_metrics(run_dir / "metrics.jsonl", kind="train")
    assert records and all(r.get("loss/deter_energy", 0.0) > 0.0 for r in records)


def test_build_agent__user_loss_terms_and_the_vqvae_refusal(tmp_path):
    from hanoiworld_jax.losses import LossTerm
    from hanoiworld_jax.training import build_agent, setup_observation

    term = {"deter_energy": LossTerm(_deter_energy, 0.5)}
    cfg = TrainConfig(agent="dreamerv3", preset="debug", run_dir=tmp_path, progress=False)
    agent = build_agent(cfg, setup_observation(cfg), world_model_losses=term)
    assert [name for name, _ in agent.world_model_losses] == ["deter_energy"]
    cfg = dataclasses.replace(cfg, agent="vqvae")
    with pytest.raises(ValueError, match="no loss registry"):
        build_agent(cfg, setup_observation(cfg), world_model_losses=term)


def test_train__action_repeat_reaches_collection_and_evaluation(tmp_path, bundle, monkeypatch):
    """--action-repeat 2: the collector's envs and the final evaluation's env repeat each
    action (the evaluation's episode length counts task steps), and config.json records it."""
    from hanoiworld_jax.envs import repeat as repeat_module
    from hanoiworld_jax.training import loop

    made = {}
    make_collection = loop.make_collection

    def spy_collection(cfg, obs, agent, act_fn, queue, env_fn, **kwargs):
        made["env_fn"] = env_fn
        return make_collection(cfg, obs, agent, act_fn, queue, env_fn, **kwargs)

    steps = []
    step = repeat_module.ActionRepeat.step

    def spy_step(self, action):
        result = step(self, action)
        steps.append((id(self), result[4]["task_steps"]))
        return result

    monkeypatch.setattr(loop, "make_collection", spy_collection)
    monkeypatch.setattr(repeat_module.ActionRepeat, "step", spy_step)
    run_dir = tmp_path / "run"
    train(debug_config(run_dir, bundle, env_steps=40, action_repeat=2))
    assert made["env_fn"].keywords["action_repeat"] == 2
    assert isinstance(made["env_fn"](), repeat_module.ActionRepeat)
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["train"]["action_repeat"] == 2
    (record,) = [json.loads(line) for line in (run_dir / "eval" / "episodes.jsonl").open()]
    # The final evaluation ran in this process on an env of its own (the last one stepped),
    # through the wrapper: two task steps a call, the last call one or two.
    final = [n for env, n in steps if env == steps[-1][0]]
    assert set(final[:-1]) == {2} and final[-1] in (1, 2)
    assert record["length"] == sum(final)
    # `hanoiworld evaluate --run-dir` rebuilds the run's repeat from config.json.
    steps.clear()
    evaluate_run(EvalConfig(run_dir=run_dir, episodes=1, seed=100_000, out=tmp_path / "again"))
    (again,) = [json.loads(line) for line in (tmp_path / "again" / "episodes.jsonl").open()]
    assert {n for _, n in steps[:-1]} == {2} and again["length"] == sum(n for _, n in steps)


def test_training_episode_lines__counts_crashes_and_wrecks():
    from hanoiworld_jax.training.report import training_episode_lines

    assert training_episode_lines([]) == []
    plain = [{"crashed": 1.0}, {"crashed": 0.0}]  # a task without the wreck fields
    assert training_episode_lines(plain) == ["Training episodes: 2, 1 ended in a crash.", ""]
    driving = [
        {"crashed": 1.0, "npc_crashed": 1.0, "crashed_after_npc_crash": 1.0},
        {"crashed": 1.0, "npc_crashed": 1.0, "crashed_after_npc_crash": 0.0},
        {"crashed": 0.0, "npc_crashed": 1.0, "crashed_after_npc_crash": 0.0},
        {"crashed": 0.0, "npc_crashed": 0.0, "crashed_after_npc_crash": 0.0},
    ]
    (line, _) = training_episode_lines(driving)
    assert line == (
        "Training episodes: 4, 2 ended in a crash; 3 had an NPC wreck (other vehicles crashed) "
        "by their end, and in 1 the ego crashed after one was on the road."
    )
