"""Wall time per update of N learners run as one batch, against N = 1 measured in the same run.

    python benchmarks/learners.py [--trials 4] [--sizes 1 4 16 64] [--per-update 1 16] [--threads 1]

Each size builds ``BatchedLearners(range(N))`` on the default preset with
``trials_per_update`` K for each ``--per-update`` value, warms up with one
update, then times ``--trials`` updates (collection of K trials per learner +
database + 30 epochs of BPTT). Target (issue 7): N = 16 costs <= 2x the wall
time of N = 1. The last column is the cost of one learner's trial: K > 1
spreads one update over K trials.
"""
from __future__ import annotations

import argparse
import time

import torch

from ctrnn_torchrl.learners import PRESETS, BatchedLearners


def time_per_update(n: int, k: int, trials: int) -> tuple[float, float, float]:
    learners = BatchedLearners(list(range(n)), PRESETS["default"].replace(trials_per_update=k))
    learners.run_trial()
    wall = collect = train = 0.0
    for _ in range(trials):
        t0 = time.perf_counter()
        result = learners.run_trial()
        wall += time.perf_counter() - t0
        collect += result["collect_s"]
        train += result["train_s"]
    return wall / trials, collect / trials, train / trials


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--sizes", type=int, nargs="*", default=[1, 4, 16, 64])
    parser.add_argument("--per-update", type=int, nargs="*", default=[1, 16], help="trials_per_update values")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"{'N':>4} {'K':>3} {'s/update':>9} {'collect s':>10} {'train s':>9} {'ratio vs first':>15} "
          f"{'s/learner-trial':>16}")
    base = None
    for k in args.per_update:
        for n in args.sizes:
            wall, collect, train = time_per_update(n, k, args.trials)
            base = base or wall
            print(f"{n:>4} {k:>3} {wall:>9.3f} {collect:>10.3f} {train:>9.3f} {wall / base:>15.2f} "
                  f"{wall / (n * k):>16.4f}")


if __name__ == "__main__":
    main()
