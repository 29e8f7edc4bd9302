"""The agent-level encoder ablation's bundles, from a finished ``pretrain-encoder`` run.

Writes ``bundle_random/`` (random backbone, random head) and ``bundle_random_head/`` (the run's
trained backbone, random head) beside the run's ``bundle/``, each with embedding statistics of
its own embeddings of the run's training frames (:mod:`hanoiworld_jax.encoder.ablation`). Train
HanoiWorld on each with ``hanoiworld train --agent hanoiworld --encoder RUN/bundle_random ...``.

Run: ``python experiments/ablation_bundles.py --run RUN`` with RUN a run directory such as
``runs/encoders/highway-fast_quick_clip2_std_seed0`` (``--seed N`` draws another random
encoder, ``--out DIR`` writes elsewhere).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from hanoiworld_jax.encoder.ablation import write_ablation_bundles


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a pretrain-encoder out_dir")
    parser.add_argument("--seed", type=int, default=None, help="default: the run's seed")
    parser.add_argument("--out", type=Path, default=None, help="default: the run directory")
    args = parser.parse_args(argv)
    for variant, path in write_ablation_bundles(args.run, args.seed, args.out).items():
        print(f"{variant}: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
