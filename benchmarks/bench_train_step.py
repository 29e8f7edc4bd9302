"""Train-step throughput of the RSSM agents on synthetic batches.

Lines (per agent preset, default ``quick`` and ``paper``):

- ``train_step/full``: ``make_train_step(agent)`` as training calls it (state donated, the
  returned state fed to the next call): world-model update, imagination from all B*T
  posterior states, actor and critic updates.
- ``train_step/world_model``: the world-model loss, its gradient and the Adam update alone.
- ``train_step/actor_critic``: ``_actor_critic_update`` alone (imagination + actor/critic
  gradients + updates) from fixed posterior states.
- ``train_step/imagine``: the imagination rollout alone (no gradients), the FLOP-heavy part.
- ``train_step/dreamerv3_pixel``: the DreamerV3 pixel baseline's step on uint8 frames, when
  ``hanoiworld_jax.agents.dreamerv3`` exists; otherwise a ``skipped`` line saying so.

The batch is put on the device once (its host->device copy is ``bench_replay``'s
``sample_to_device`` line). ``--smoke`` runs the ``debug`` preset's ``full`` line only.

Run: ``PYTHONPATH=. .venv/bin/python -m benchmarks.bench_train_step [--presets quick,paper]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
import optax

from benchmarks import common
from hanoiworld_jax.agents import world_model_agent as wma
from hanoiworld_jax.agents.config import ActionSpec, AgentConfig, agent_config
from hanoiworld_jax.agents.hanoiworld import make_agent

PARTS = ("full", "world_model", "actor_critic", "imagine", "dreamerv3_pixel")
ACTION_SPEC = ActionSpec(discrete=True, size=5)


def synthetic_batch(
    batch_size: int,
    seq_len: int,
    *,
    embed_dim: int | None = 2048,
    frame_shape: tuple[int, ...] | None = None,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """A replay-like batch: episodes start at t=0 and at a few random places.

    Returns:
        ``embed`` [B, T, E] float32 (and/or ``frame`` [B, T, *frame_shape] uint8), ``action``
        int32 [B, T] in [0, 5), ``reward`` float32, ``is_first`` / ``is_last`` /
        ``is_terminal`` bool [B, T] (the step before every later episode start is last; about
        half of the last steps are terminal).
    """
    rng = np.random.default_rng(seed)
    shape = (batch_size, seq_len)
    is_first = rng.random(shape) < 0.03
    is_first[:, 0] = True
    is_last = np.zeros(shape, bool)
    is_last[:, :-1] = is_first[:, 1:]
    is_terminal = is_last & (rng.random(shape) < 0.5)
    action = rng.integers(0, ACTION_SPEC.size, shape).astype(np.int32)
    action[is_last] = 0
    reward = rng.normal(0.0, 0.5, shape).astype(np.float32)
    reward[is_first] = 0.0
    batch = {
        "action": action,
        "reward": reward,
        "is_first": is_first,
        "is_last": is_last,
        "is_terminal": is_terminal,
    }
    if embed_dim is not None:
        batch["embed"] = rng.normal(0.0, 1.0, (*shape, embed_dim)).astype(np.float32)
    if frame_shape is not None:
        batch["frame"] = rng.integers(0, 256, (*shape, *frame_shape), dtype=np.uint8)
    return batch


def _config(preset: str, cfg: AgentConfig, embed_dim: int | None) -> dict[str, Any]:
    wm, ac = cfg.world_model, cfg.actor_critic
    out = {
        "preset": preset,
        "batch_size": cfg.batch_size,
        "seq_len": cfg.seq_len,
        "horizon": ac.horizon,
        "deter": wm.deter,
        "stoch": f"{wm.stoch}x{wm.classes}",
        "units": wm.units,
        "start_stride": ac.start_stride,
    }
    if embed_dim is not None:
        out["embed_dim"] = embed_dim
    return out


@functools.lru_cache(maxsize=8)
def _jitted_init(agent: wma.WorldModelAgent) -> Any:
    return jax.jit(functools.partial(wma.init_state, agent))


def _init_state(agent: wma.WorldModelAgent) -> wma.TrainState:
    """``init_state`` under jit: one compile instead of hundreds of eager ops (seconds on CPU)."""
    return _jitted_init(agent)(jax.random.PRNGKey(0))


def world_model_update(agent: wma.WorldModelAgent) -> Any:
    """Jitted world-model loss + gradient + Adam update (the first half of the train step).

    ``(state, batch, key) -> (world_model params, opt state, metrics, posterior states)``.
    """
    opt = agent.optimizers()["world_model"]

    def update(state: wma.TrainState, batch: dict, key: jax.Array) -> tuple[Any, ...]:
        params = state.params["world_model"]
        (_, (post_states, metrics)), grads = jax.value_and_grad(
            lambda p: wma._world_model_loss(agent, p, batch, key), has_aux=True
        )(params)
        updates, opt_state = opt.update(grads, state.opt_state["world_model"], params)
        # The posteriors are an output anyway (the train step hands them to the actor-critic).
        return optax.apply_updates(params, updates), opt_state, metrics, post_states

    return jax.jit(update)


def actor_critic_update(agent: wma.WorldModelAgent) -> Any:
    """Jitted ``_actor_critic_update``: ``(state, world_model, post_states, is_terminal, key)``."""

    def update(state, world_model, post_states, is_terminal, key):
        return wma._actor_critic_update(agent, state, world_model, post_states, is_terminal, key)

    return jax.jit(update)


def imagine_rollout(agent: wma.WorldModelAgent) -> Any:
    """Jitted ``_imagine``: ``(world_model, actor, start [N, ...], key) -> (feat, samples)``."""

    def imagine(world_model, actor, start, key):
        return wma._imagine(agent, world_model, actor, start, key)

    return jax.jit(imagine)


def flat_starts(post_states: Any) -> Any:
    """[B, T, ...] posterior states -> [B*T, ...] imagination starts (as the train step does)."""
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), post_states)


def _posterior(agent: wma.WorldModelAgent, state: wma.TrainState, batch: dict, key: jax.Array):
    """Posterior states of a batch (inputs of the actor-critic update)."""

    def post(params: Any) -> Any:
        _, (post_states, _) = wma._world_model_loss(agent, params, batch, key)
        return post_states

    return jax.jit(post)(state.params["world_model"])


def _bench_full(
    name: str,
    agent: wma.WorldModelAgent,
    batch: dict,
    config: dict[str, Any],
    args: argparse.Namespace,
) -> None:
    """The jitted train step as training calls it: state donated, the returned one reused."""
    cfg = agent.cfg
    state = _init_state(agent)
    step = wma.make_train_step(agent)
    timing = common.time_jitted(
        step,
        (state, batch, jax.random.PRNGKey(1)),
        repeats=args.repeats,
        warmup=args.warmup,
        next_args=lambda out, a: (out[0], a[1], a[2]),
    )
    finite = bool(np.asarray(timing["output"][1]["finite"]))
    if args.profile is not None:
        _profile(args.profile / name.replace("/", "_"), timing, batch)
    common.emit(
        common.record(
            name,
            config,
            timing,
            items=1.0,
            unit="updates/s",
            replayed_steps_per_s=cfg.batch_size * cfg.seq_len / timing["median_s"],
            finite=finite,
        ),
        args.out,
    )


def _profile(path: Path, timing: dict[str, Any], batch: dict, steps: int = 3) -> None:
    """A ``jax.profiler`` trace of a few steady-state steps of the compiled train step."""
    compiled, state = timing["compiled"], timing["output"][0]
    key = jax.random.PRNGKey(2)
    with jax.profiler.trace(str(path)):
        for _ in range(steps):
            state, metrics = compiled(state, batch, key)
            jax.block_until_ready(metrics)
    # The optimised HLO names the trace's ops; benchmarks.profile_summary maps them to modules.
    (path / "hlo.txt").write_text(compiled.as_text())
    print(f"# profile of {steps} steps written under {path}", file=sys.stderr)


def _bench_parts(
    agent: wma.WorldModelAgent,
    parts: Sequence[str],
    args: argparse.Namespace,
    batch: dict,
    config: dict[str, Any],
) -> None:
    cfg = agent.cfg
    steps = float(cfg.batch_size * cfg.seq_len)
    imagined = steps * cfg.actor_critic.horizon
    key = jax.random.PRNGKey(1)
    if "full" in parts:
        _bench_full("train_step/full", agent, batch, config, args)
    if not {"world_model", "actor_critic", "imagine"} & set(parts):
        return
    state = _init_state(agent)
    post_states = None
    if "world_model" in parts:
        timing = common.time_jitted(
            world_model_update(agent),
            (state, batch, key),
            repeats=args.repeats,
            warmup=args.warmup,
        )
        line = common.record(
            "train_step/world_model",
            config,
            timing,
            items=1.0,
            unit="updates/s",
            replayed_steps_per_s=steps / timing["median_s"],
        )
        common.emit(line, args.out)
        post_states = timing["output"][3]
    if post_states is None:
        post_states = _posterior(agent, state, batch, key)
    world_model = state.params["world_model"]
    if "actor_critic" in parts:
        timing = common.time_jitted(
            actor_critic_update(agent),
            (state, world_model, post_states, batch["is_terminal"], key),
            repeats=args.repeats,
            warmup=args.warmup,
        )
        line = common.record(
            "train_step/actor_critic",
            config,
            timing,
            items=1.0,
            unit="updates/s",
            imagined_steps_per_s=imagined / timing["median_s"],
        )
        common.emit(line, args.out)
    if "imagine" in parts:
        timing = common.time_jitted(
            imagine_rollout(agent),
            (world_model, state.params["actor"], flat_starts(post_states), key),
            repeats=args.repeats,
            warmup=args.warmup,
        )
        line = common.record(
            "train_step/imagine", config, timing, items=imagined, unit="imagined_steps/s"
        )
        common.emit(line, args.out)


def dreamerv3_setup(preset: str, cfg: AgentConfig) -> tuple[Any, dict, dict[str, Any]]:
    """The DreamerV3 pixel agent of a preset, a uint8 frame batch, and the line's config.

    Raises:
        ModuleNotFoundError: ``hanoiworld_jax.agents.dreamerv3`` does not exist.
    """
    module = importlib.import_module("hanoiworld_jax.agents.dreamerv3")
    config = {**_config(preset, cfg, None), "frame_shape": [64, 64, 3]}
    # The CNN size that goes with this preset (pixel_config), else make_agent's default.
    kwargs = {}
    if hasattr(module, "pixel_config"):
        kwargs["depth"] = module.pixel_config(preset).depth
        config["cnn_depth"] = kwargs["depth"]
    agent = module.make_agent(cfg, ACTION_SPEC, **kwargs)
    batch = synthetic_batch(cfg.batch_size, cfg.seq_len, embed_dim=None, frame_shape=(64, 64, 3))
    if agent.obs_model.obs_key != "frame":
        batch[agent.obs_model.obs_key] = batch.pop("frame")
    return agent, batch, config


def _bench_dreamerv3(preset: str, cfg: AgentConfig, args: argparse.Namespace) -> None:
    name = "train_step/dreamerv3_pixel"
    if importlib.util.find_spec("hanoiworld_jax.agents.dreamerv3") is None:
        config = {**_config(preset, cfg, None), "frame_shape": [64, 64, 3]}
        reason = "hanoiworld_jax/agents/dreamerv3.py does not exist yet"
        common.emit(common.skipped(name, config, reason), args.out)
        return
    try:
        agent, batch, config = dreamerv3_setup(preset, cfg)
    except Exception as error:  # noqa: BLE001 - an unknown API is reported, not fatal
        config = {**_config(preset, cfg, None), "frame_shape": [64, 64, 3]}
        reason = f"could not build the DreamerV3 agent: {type(error).__name__}: {error}"
        common.emit(common.skipped(name, config, reason), args.out)
        return
    _bench_full(name, agent, jax.device_put(batch), config, args)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--presets",
        type=common.csv_list,
        default=None,
        help="agent presets (default quick,paper; smoke: debug)",
    )
    parser.add_argument(
        "--parts",
        type=common.csv_list,
        default=None,
        help=f"which lines to run (default all: {','.join(PARTS)}; smoke: full)",
    )
    parser.add_argument(
        "--profile",
        type=Path,
        default=None,
        help="write a jax.profiler trace of 3 steady-state full steps per preset under DIR",
    )
    parser.add_argument(
        "--embed-dim",
        type=int,
        default=None,
        help="E of the embeddings (default 2048; smoke 64, the debug encoder bundle's E)",
    )
    parser.add_argument(
        "--start-stride",
        type=int,
        default=None,
        help="ActorCriticConfig.start_stride: imagine from every k-th replayed step (default: "
        "the preset's, 1)",
    )


def main(argv: Sequence[str] | None = None) -> None:
    args = common.parse_args(__doc__.splitlines()[0], argv, add_arguments, repeats=10)
    presets = args.presets or (["debug"] if args.smoke else ["quick", "paper"])
    if args.embed_dim is None:
        args.embed_dim = 64 if args.smoke else 2048
    if args.parts is None:
        # Smoke: the headline line only; every XLA compile of a train step costs 5-15 s of CPU
        # and the smoke test must stay under a minute. tests/test_benchmarks.py traces the
        # other parts' wrappers (jax.eval_shape) instead.
        args.parts = ["full"] if args.smoke else list(PARTS)
    unknown = [p for p in args.parts if p not in PARTS]
    if unknown:
        raise SystemExit(f"unknown --parts {unknown}; choose from {PARTS}")
    for preset in presets:
        cfg = agent_config(preset)
        if args.start_stride is not None:
            cfg = dataclasses.replace(
                cfg,
                actor_critic=dataclasses.replace(cfg.actor_critic, start_stride=args.start_stride),
            )
        agent = make_agent(cfg, args.embed_dim, ACTION_SPEC)
        # On device once: the host->device copy is bench_replay's "sample+transfer" line.
        batch = jax.device_put(
            synthetic_batch(cfg.batch_size, cfg.seq_len, embed_dim=args.embed_dim)
        )
        config = _config(preset, cfg, args.embed_dim)
        _bench_parts(agent, args.parts, args, batch, config)
        if "dreamerv3_pixel" in args.parts:
            _bench_dreamerv3(preset, cfg, args)


if __name__ == "__main__":
    main()
