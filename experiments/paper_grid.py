"""The paper's experiment: agents x tasks x seeds, then its tables and learning curves.

    python experiments/paper_grid.py --budget cpu --out runs/grid_cpu --jobs 2
    python experiments/paper_grid.py --budget cpu --out runs/grid_cpu --report-only
    python experiments/paper_grid.py --budget paper --out /shared/grid --backend ray \
        --ray-address auto


Budgets (hanoiworld_jax.grid.BUDGETS): ``cpu`` (highway-fast, merge-fast, roundabout-fast;
quick sizes; 1500 env steps (300 random) and train ratio 32 for every agent; 3 seeds; 34 evaluation
episodes per seed),
``quick`` (the same tasks; the quick preset's own schedule, 4000 env steps at train ratio 128;
3 seeds; 50 evaluation episodes per seed), ``long`` (the long preset's: 8000 env steps at train
ratio 256, world model lr 3e-4; 3 seeds; 50 episodes), ``paper`` (highway, merge, roundabout;
paper sizes; 100k env steps for DreamerV3 and VQ-VAE, 5000 for HanoiWorld; 100 evaluation
episodes; meant for a GPU), ``smoke`` (a minute).
The encoder ablation (HanoiWorld on the trained encoder, a random one, the trained backbone
with a random head and the predictive head; DreamerV3 on pixels; the kinematics control):

    python experiments/paper_grid.py --budget quick --agents ablation --out runs/grid_ablation

``--archive DEST`` copies each finished run's records (no weights, replay or video) to DEST as
it lands, with the report: commit DEST, and ``--report-only --out DEST`` rebuilds the tables.
``--tasks`` and ``--seeds`` run part of a budget into the same directories (e.g. ``--tasks
highway-fast --seeds 0`` first, the rest later with the same --out).
Finished runs are skipped and interrupted ones resumed, so the command can be rerun after a
kill. Writes <out>/results.md, results.json, learning_curves.png and runs/<agent>_<task>_seed<s>/.
``--backend ray`` runs each (agent, task, seed) as a Ray task (the optional extra ``.[ray]``) on a
local cluster or the one at ``--ray-address``; on several nodes, --out must be on a file system
that every node mounts at the same path (hanoiworld_jax.distributed.grid).
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
from pathlib import Path

from hanoiworld_jax import archive, grid


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--budget", choices=sorted(grid.BUDGETS), default="cpu")
    parser.add_argument("--out", type=Path, default=None, help="default runs/grid_<budget>")
    parser.add_argument(
        "--agents",
        default=",".join(grid.AGENTS),
        help="comma-separated rows of hanoiworld_jax.grid.VARIANTS (the paper's agents, and "
        "hanoiworld-random, hanoiworld-random-head, hanoiworld-next, kinematics), or "
        "'ablation' for the encoder ablation's rows: " + ",".join(grid.ABLATION),
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=2,
        help="runs at a time (process backend; Ray runs as many as the cluster's resources allow)",
    )
    parser.add_argument(
        "--backend",
        choices=grid.BACKENDS,
        default="process",
        help="process: a process pool on this machine; ray: one Ray task per run",
    )
    parser.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="join the Ray cluster at ADDR (what `ray start --head` prints, or auto); default: "
        "start a local one (--backend ray)",
    )
    parser.add_argument(
        "--cpus-per-run",
        type=int,
        default=1,
        metavar="N",
        help="CPUs each Ray task declares (--backend ray; 1, the default, also makes its XLA "
        "single-threaded)",
    )
    parser.add_argument(
        "--tasks",
        default=None,
        help="comma-separated subset of the budget's tasks (default: all of them)",
    )
    parser.add_argument(
        "--seeds",
        default=None,
        help="comma-separated subset of seeds, e.g. 0 or 0,1 (default: the budget's)",
    )
    parser.add_argument(
        "--archive",
        type=Path,
        default=None,
        metavar="DEST",
        help="also copy each finished run's records (no checkpoints, replay or video) to "
        "DEST/runs/ as it finishes, and write the report there too: small enough to commit, "
        "and --report-only --out DEST rebuilds the tables (hanoiworld_jax.archive)",
    )
    parser.add_argument("--report-only", action="store_true", help="tables from finished runs")
    parser.add_argument("--floors", type=Path, default=Path("docs/floors/floors.json"))
    args = parser.parse_args(argv)
    agents = [a for a in args.agents.split(",") if a]
    if agents == ["ablation"]:
        agents = list(grid.ABLATION)
    unknown = [a for a in agents if a not in grid.VARIANTS]
    if unknown:
        parser.error(f"unknown agents {unknown}; choose from {list(grid.VARIANTS)} or ablation")
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    if args.cpus_per_run < 1:
        parser.error("--cpus-per-run must be >= 1")
    if args.backend != "ray" and (args.ray_address is not None or args.cpus_per_run != 1):
        parser.error("--ray-address and --cpus-per-run need --backend ray")
    try:
        budget = grid.subset(
            grid.BUDGETS[args.budget],
            tasks=[t for t in args.tasks.split(",") if t] if args.tasks is not None else None,
            seeds=[int(s) for s in args.seeds.split(",") if s] if args.seeds is not None else None,
        )
    except ValueError as error:  # also a seed that is not an integer
        parser.error(f"--tasks/--seeds: {error}")
    out = args.out or Path("runs") / f"grid_{args.budget}"
    if args.report_only and not out.is_dir():
        parser.error(f"--report-only: no grid directory {out} (pass the --out of a grid run)")
    if args.archive is not None and args.archive.resolve() == out.resolve():
        parser.error(f"--archive {args.archive} is the grid's own --out: choose another folder")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")

    def archive_finished(record: dict) -> None:
        spec = grid.RunSpec(record["agent"], record["task"], record["seed"])
        if record["ok"] and grid.is_done(spec, out):
            archive.archive_run(spec.run_dir(out), spec.run_dir(args.archive))

    failed = 0
    if not args.report_only:
        records = grid.run_grid(
            budget,
            out,
            agents=agents,
            jobs=args.jobs,
            backend=args.backend,
            ray_address=args.ray_address,
            cpus_per_run=args.cpus_per_run,
            after_run=archive_finished if args.archive and args.backend == "process" else None,
        )
        failed = sum(not r["ok"] for r in records)
    command = "python experiments/paper_grid.py " + " ".join(map(shlex.quote, argv or sys.argv[1:]))
    path = grid.write_report(
        args.budget,
        out,
        agents=agents,
        floors_path=args.floors,
        command=command.strip(),
        budget=budget,
    )
    if args.archive is not None:
        archived = archive.archive_grid(out, args.archive)
        grid.write_report(
            args.budget,
            args.archive,
            agents=agents,
            floors_path=args.floors,
            command=command.strip(),
            budget=budget,
        )
        print(f"archived {len(archived)} finished run(s) and the report to {args.archive}")
    print(path.read_text())
    if failed:
        print(f"{failed} run(s) failed; see <run>/error.txt", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
