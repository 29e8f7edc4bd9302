"""Smoke test of the benchmark suite: every benchmark runs once at tiny sizes and prints JSON.

One subprocess runs ``python -m benchmarks.run_all --smoke --in-process``: every benchmark's
``main`` with ``--smoke`` (one timed iteration, debug sizes), in one interpreter.
Two settings keep it short, and neither skips any code path of the benchmarks: XLA's backend
optimisation is turned off (``--xla_backend_optimization_level=0``: compiling is most of a
smoke run's time, and smoke numbers mean nothing anyway), and a fresh persistent compilation
cache lets identical programs (the debug train step of ``bench_train_step`` and of the training
loop, the act function, the embed) compile once. Only the lines' form is checked, never a number.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import common

ROOT = Path(__file__).resolve().parent.parent

# One xdist group: the module-scoped smoke run (about 100 s) then runs once, on one worker;
# spread over both workers, each computed it (two of the suite's slowest setups in CI).
pytestmark = pytest.mark.xdist_group("benchmarks")

EXPECTED_NAMES = {
    # --smoke runs the full step only; the other parts are traced below (compiles cost 5-15 s).
    "train_step": {"train_step/full"},
    "encoder": {"encoder/vjepa2", "encoder/embed"},
    "collect": {"collect/collector"},
    "replay": {"replay/insert", "replay/sample", "replay/sample_to_device"},
    "train_loop": {"train_loop/debug"},
    "ray_collect": {"ray_collect/collector", "ray_collect/rollout_overhead"},
}


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("benchmarks")
    out = tmp / "results.jsonl"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    flags = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flags}".strip()
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp / "jax_cache")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    # One process, benchmarks in order (train_step before train_loop, so the loop's identical
    # debug step comes from the cache). Two concurrent JAX processes were slower on 2 cores.
    result = subprocess.run(
        [sys.executable, "-m", "benchmarks.run_all", "--smoke", "--in-process", "--out", str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    lines = common.read_lines(out) if out.exists() else []
    return SimpleNamespace(result=result, lines=lines)


@pytest.mark.slow
def test_benchmarks__smoke_run_succeeds(smoke_run):
    assert smoke_run.result.returncode == 0, smoke_run.result.stderr[-4000:]


@pytest.mark.slow
def test_benchmarks__stdout_is_the_results_file(smoke_run):
    stdout = smoke_run.result.stdout
    printed = [json.loads(line) for line in stdout.splitlines() if line[:1] == "{"]
    assert printed == smoke_run.lines
    assert printed, "no JSON lines printed"


@pytest.mark.slow
@pytest.mark.parametrize("bench", sorted(EXPECTED_NAMES))
def test_benchmarks__lines_have_required_fields(smoke_run, bench):
    lines = [r for r in smoke_run.lines if r["name"].split("/")[0] == bench]
    assert {r["name"] for r in lines} == EXPECTED_NAMES[bench]
    for r in lines:
        missing = [key for key in common.REQUIRED_FIELDS if key not in r]
        assert not missing, (r["name"], missing)
        assert isinstance(r["config"], dict)
        assert r["jax_version"] == jax.__version__
        assert r["cpu_count"] >= 1 and r["affinity_cores"] >= 1
        assert isinstance(r["load_avg"], list) and r["date"]
        if r.get("skipped"):
            assert isinstance(r["skipped"], str) and r["median_s"] is None
            continue
        assert r["median_s"] > 0 and r["iqr_s"] >= 0, r["name"]
        assert r["throughput"] > 0 and r["throughput_unit"], r["name"]
        assert r["matmul_peak_flops_per_s"] > 0
        if r["flops"] is not None:
            assert r["flops"] > 0
            assert r["achieved_flops_per_s"] > 0 and r["peak_fraction"] > 0


@pytest.mark.slow
def test_benchmarks__jitted_lines_carry_compile_and_flops(smoke_run):
    jitted = [
        r
        for r in smoke_run.lines
        if r["name"].startswith(("train_step/", "encoder/", "train_loop/")) and not r.get("skipped")
    ]
    assert jitted
    for r in jitted:
        assert r["compile_s"] > 0, r["name"]
        assert r["flops"] > 0 and r["flops_jaxpr"] > 0, r["name"]


@pytest.mark.slow
def test_benchmarks__train_loop_reports_shares(smoke_run):
    (line,) = [r for r in smoke_run.lines if r["name"] == "train_loop/debug"]
    assert line["updates"] >= 1 and line["env_steps"] >= 1
    shares = sum(line[f"share_{k}"] for k in ("train", "collect", "sample", "checkpoint"))
    assert shares == pytest.approx(1.0, abs=1e-6)
    assert 0 < line["learner_step_share"] <= 1


def _debug_agent():
    from benchmarks import bench_train_step as bench
    from hanoiworld_jax.agents import world_model_agent as wma
    from hanoiworld_jax.agents.config import agent_config
    from hanoiworld_jax.agents.hanoiworld import make_agent

    agent = make_agent(agent_config("debug"), 64, bench.ACTION_SPEC)
    state = jax.eval_shape(functools.partial(wma.init_state, agent), jax.random.PRNGKey(0))
    return bench, wma, agent, state


def test_bench_train_step__part_wrappers_trace():
    bench, _, agent, state = _debug_agent()
    batch = bench.synthetic_batch(2, 8, embed_dim=64)
    key = jax.random.PRNGKey(1)
    world_model, _, metrics, post = jax.eval_shape(
        bench.world_model_update(agent), state, batch, key
    )
    assert post["deter"].shape[:2] == (2, 8) and metrics
    out = jax.eval_shape(
        bench.actor_critic_update(agent), state, world_model, post, batch["is_terminal"], key
    )
    assert len(out) == 5
    starts = jax.eval_shape(bench.flat_starts, post)
    feat, _ = jax.eval_shape(
        bench.imagine_rollout(agent), world_model, state.params["actor"], starts, key
    )
    assert feat.shape[:2] == (agent.cfg.actor_critic.horizon + 1, 16)


def test_bench_train_step__dreamerv3_step_traces():
    pytest.importorskip("hanoiworld_jax.agents.dreamerv3")
    bench, wma, _, _ = _debug_agent()
    from hanoiworld_jax.agents.config import agent_config

    agent, batch, config = bench.dreamerv3_setup("debug", agent_config("debug"))
    state = jax.eval_shape(functools.partial(wma.init_state, agent), jax.random.PRNGKey(0))
    new_state, metrics = jax.eval_shape(
        wma.make_train_step(agent), state, batch, jax.random.PRNGKey(1)
    )
    assert "finite" in metrics and config["frame_shape"] == [64, 64, 3]


def test_synthetic_batch__flags_are_consistent():
    from benchmarks.bench_train_step import synthetic_batch

    batch = synthetic_batch(4, 32, embed_dim=8, seed=3)
    assert batch["is_first"][:, 0].all()
    assert not (batch["is_terminal"] & ~batch["is_last"]).any()
    assert (batch["is_last"][:, :-1] == batch["is_first"][:, 1:]).all()
    assert batch["embed"].shape == (4, 32, 8) and batch["action"].dtype == np.int32


def test_cost_flops__handles_dict_list_and_none():
    class Fake:
        def __init__(self, value):
            self.value = value

        def cost_analysis(self):
            return self.value

    assert common.cost_flops(Fake({"flops": 10.0})) == 10.0
    assert common.cost_flops(Fake([{"flops": 3.0}, {"flops": 4.0}])) == 7.0
    assert common.cost_flops(Fake(None)) is None
    assert common.cost_flops(Fake({"bytes accessed": 1.0})) is None


def test_jaxpr_flops__counts_scan_bodies_times_length():
    def f(x, w):
        def body(c, _):
            return jnp.tanh(c @ w), None

        return jax.lax.scan(body, x, None, length=10)[0] @ w

    x = jnp.ones((4, 8))
    w = jnp.ones((8, 8))
    one = 2 * 4 * 8 * 8
    assert common.jaxpr_flops(jax.make_jaxpr(jax.jit(f))(x, w)) == 11 * one


def test_record__derives_throughput_and_peak_fraction():
    line = common.record(
        "x", {"a": 1}, {"median_s": 2.0, "iqr_s": 0.1, "flops": 8.0}, items=4, unit="u/s", peak=2.0
    )
    assert line["throughput"] == 2.0
    assert line["achieved_flops_per_s"] == 4.0 and line["peak_fraction"] == 2.0
    assert all(key in line for key in common.REQUIRED_FIELDS)
    assert "| x |" in common.markdown_table([line])


def test_benchmarks__are_never_collected_by_pytest():
    names = [p.name for p in (ROOT / "benchmarks").glob("*.py")]
    assert names and not [n for n in names if n.startswith("test_") or n.endswith("_test.py")]


def _curve(*points):
    """Curve records from (collision rate, paper reward) pairs, one every 10 updates."""
    return [
        {"updates": 10.0 * (i + 1), "step": 100 * (i + 1), "wall_s": 7.0 * (i + 1),
         "collision_rate": cr, "reward_paper": reward}
        for i, (cr, reward) in enumerate(points)
    ]  # fmt: skip


def test_time_to_floor__needs_the_next_evaluation_to_meet_the_bar_too():
    from hanoiworld_jax.floors import FloorBar, time_to_floor

    bar = FloorBar("t", "p", reward_paper=80.0)  # collision rate <= 0.05, reward >= 80
    ok, crash, low = (0.0, 90.0), (0.2, 90.0), (0.0, 70.0)
    # Met twice in a row: the first of the two (update 20), not the second.
    held = time_to_floor(_curve(crash, ok, ok, low), bar)
    assert held["reached"] and held["update_to_floor"] == 20
    assert held["env_steps_to_floor"] == 200 and held["wall_s_to_floor"] == 14.0
    assert held["evaluations"] == 4 and held["evaluations_met"] == 2
    # Met once then lost (twice), then held: the held pair's first point, not the first met.
    later = time_to_floor(_curve(ok, crash, ok, low, ok, ok), bar)
    assert later["update_to_floor"] == 50 and later["first_met_update"] == 10
    # Met once then lost: not reached.
    lost = time_to_floor(_curve(low, ok, crash, low), bar)
    assert not lost["reached"] and lost["first_met_update"] == 20
    assert lost["wall_s_to_floor"] is None and lost["env_steps_to_floor"] is None
    # Met at the last evaluation only: nothing confirms it, not reached.
    last = time_to_floor(_curve(crash, low, ok), bar)
    assert not last["reached"] and last["update_to_floor"] is None
    assert last["final_collision_gap"] == 0.0 and last["final_reward_gap"] == 0.0
    # Unordered input is put in update order first.
    assert time_to_floor(_curve(crash, ok, ok, low)[::-1], bar)["update_to_floor"] == 20


def test_time_to_floor__never_met_reports_how_far():
    from hanoiworld_jax.floors import FloorBar, time_to_floor

    bar = FloorBar("t", "p", reward_paper=80.0)
    out = time_to_floor(_curve((0.6, 50.0), (0.2, 75.0), (0.4, 85.0), (None, 99.0)), bar)
    assert not out["reached"] and out["evaluations_met"] == 0 and out["first_met_update"] is None
    assert out["wall_s_to_floor"] is None and out["update_to_floor"] is None
    # Last point: no collision rate recorded (never meets), paper reward above the bar.
    assert out["final_update"] == 40 and out["final_collision_gap"] is None
    assert out["final_reward_gap"] == 0.0
    # Closest to the bar: the lowest collision rate (update 20), 0.15 above it, 5 below in reward.
    assert out["best_update"] == 20 and out["best_wall_s"] == 14.0
    assert out["best_collision_gap"] == pytest.approx(0.15)
    assert out["best_reward_gap"] == pytest.approx(5.0)
    empty = time_to_floor([], bar)
    assert not empty["reached"] and empty["evaluations"] == 0 and empty["final_update"] is None


def test_bench_time_to_floor__summarize_splits_the_wall_time(tmp_path):
    from benchmarks import bench_time_to_floor as bench
    from hanoiworld_jax.floors import floor_bar

    bar = floor_bar("highway-fast")
    out = tmp_path / "highway-fast_seed0"
    run_dir = out / bench.RUN_DIR
    (run_dir / "eval").mkdir(parents=True)
    start = 1000.0
    state = {"train_start": start, "train_end": start + 100.0, "encoder_s": 30.0,
             "encoder_source": "trained", "bundle": "b", "config": {}}  # fmt: skip
    (out / bench.STATE_FILE).write_text(json.dumps(state))

    def seconds(collect, train, ev):
        return {"seconds/collect": collect, "seconds/train": train, "seconds/sample": 1.0,
                "seconds/checkpoint": 0.5, "seconds/eval": ev}  # fmt: skip

    good = {"collision_rate": 0.0, "reward_paper": bar.reward_paper + 1.0}
    records = [
        {"kind": "train", "step": 1, "time": start + 5.0},
        {"kind": "eval", "step": 300, "time": start + 40.0, "updates": 10.0,
         "collision_rate": 0.2, "reward_paper": 10.0, **seconds(10.0, 20.0, 2.0)},
        {"kind": "eval", "step": 400, "time": start + 60.0, "updates": 20.0,
         **good, **seconds(15.0, 30.0, 4.0)},
        {"kind": "eval", "step": 500, "time": start + 80.0, "updates": 30.0,
         **good, **seconds(20.0, 40.0, 6.0)},
        {"kind": "timing", "step": 30, "time": start + 85.0, **seconds(21.0, 41.0, 6.0)},
    ]  # fmt: skip
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (run_dir / "timings.json").write_text(json.dumps({"env_steps": 500, "updates": 30}))
    summary = {"episodes": 50, "collision_rate": {"mean": 0.02, "std": 0.1},
               "reward_paper": {"mean": 85.0, "std": 3.0}}  # fmt: skip
    (run_dir / "eval" / "summary.json").write_text(json.dumps(summary))

    line = bench.summarize(out, bar)
    assert line["update_to_floor"] == 20 and line["env_steps_to_floor"] == 400
    assert line["wall_s_to_floor"] == pytest.approx(30.0 + 60.0)  # encoder + train until then
    assert line["wall_s_to_floor_without_eval"] == pytest.approx(86.0)
    at = line["at_floor"]
    assert (at["encoder_s"], at["collect_s"], at["train_s"], at["eval_s"]) == (30, 15, 30, 4)
    assert at["idle_s"] == pytest.approx(90.0 - 30 - 15 - 30 - 1.0 - 0.5 - 4)
    assert line["wall_s"] == pytest.approx(130.0) and line["final_eval_s"] == pytest.approx(15.0)
    parts = ("encoder", "collect", "train", "sample", "checkpoint", "eval", "final_eval", "idle")
    assert sum(line[f"{p}_s"] for p in parts) == pytest.approx(line["wall_s"])
    assert line["final_eval_reward_paper"] == 85.0 and line["final_eval_episodes"] == 50
    assert line["bar"] == {
        "policy": "slower",
        "collision_rate": 0.05,
        "reward_paper": bar.reward_paper,
    }
    # --async-eval: the record lands after its evaluation; the driver existed at the snapshot.
    records[2] = {**records[2], "time": start + 75.0, "snapshot_time": start + 55.0}
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    assert bench.summarize(out, bar)["wall_s_to_floor"] == pytest.approx(30.0 + 55.0)


def test_bench_time_to_floor__overlap_split_counts_the_learners_waits_not_the_thread():
    from benchmarks.bench_time_to_floor import split

    # Serial: the loop's collect seconds are on the learner's path.
    serial = split(100.0, 10.0, {"collect": 30.0, "train": 40.0, "eval": 5.0})
    assert serial["collect_s"] == 30.0 and serial["idle_s"] == pytest.approx(15.0)
    # --overlap --async-eval: the thread collected 60 s beside 50 s of training; the learner
    # waited 4 s for data and 3 s for an evaluation. The phases then sum to the wall time.
    seconds = {"collect": 60.0, "train": 50.0, "sample": 2.0, "checkpoint": 1.0, "eval": 1.0,
               "eval_wait": 3.0, "learner_wait": 4.0, "collector_wait": 25.0}  # fmt: skip
    fast = split(80.0, 10.0, seconds)
    assert fast["collect_s"] == 4.0 and fast["eval_wait_s"] == 3.0
    assert fast["collect_thread_s"] == 60.0 and fast["collector_wait_s"] == 25.0
    assert fast["idle_s"] == pytest.approx(80.0 - 10 - 4 - 50 - 2 - 1 - 1 - 3)
    on_path = sum(v for k, v in fast.items() if k not in ("collect_thread_s", "collector_wait_s"))
    assert on_path == pytest.approx(80.0)


def test_bench_time_to_floor__overlap_and_async_eval_name_their_root_and_config():
    from benchmarks import bench_time_to_floor as bench

    serial = bench.parse_args(["--tasks", "merge-fast"])
    fast = bench.parse_args(["--tasks", "merge-fast", "--overlap", "--async-eval"])
    assert serial.root.name == "hanoiworld_quick_every125"
    assert fast.root.name == "hanoiworld_quick_every125_overlap_async"
    # A finished serial run is not taken for an overlapped one (run_config is compared).
    config = bench.run_config(vars(fast), "merge-fast", 0)
    assert config["overlap"] is True and config["async_eval"] is True
    assert bench.run_config(vars(serial), "merge-fast", 0) != config
