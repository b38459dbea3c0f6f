"""Wall time per update of N learners run as one batch, against N = 1 and against the floor, measured in one run.

    python benchmarks/learners.py [--updates 5] [--sizes 1 16] [--per-update K] [--epochs E] [--threads 1]
    python benchmarks/learners.py --per-update 16 --epochs 30   # the setting of issue 13's targets

Each size builds ``BatchedLearners(range(N))`` on the default preset with
``trials_per_update`` K, runs updates until every database holds its
``train_trials`` trials (a full training batch), then times ``--updates``
updates (collection of K trials per learner + database + ``--epochs`` epochs of
BPTT + the noise-free evaluation). Beside each figure it prints the **floor**:
the same collection and the same epochs as the bare native kernels on inputs
built beforehand (one ``rollout`` call, one ``train_epochs`` call: no TorchRL,
no per-op dispatch, no Python between steps), and the ratio ours / floor.

Targets (issue 13): one learner's update at K = 16 <= 0.05 s (collection <= 15
ms, training <= 35 ms); N = 16 <= 2x the wall time of N = 1; ours / floor <=
1.5. The native kernels' first build (a C compile, cached across runs under
``~/.cache/ctrnn_torchrl``) is timed separately in a fresh cache.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import torch

from ctrnn_torchrl import _native
from ctrnn_torchrl.learners import PRESETS, BatchedLearners
from ctrnn_torchrl.envs.native import cell_weights, rollout_kernel_args, rollout_layout
from ctrnn_torchrl.objectives.native_train import native_train_epochs


def build_time() -> float:
    """Seconds to compile and load the native kernels in an empty cache (a fresh process)."""
    with tempfile.TemporaryDirectory() as cache:
        code = "import time; t = time.perf_counter(); from ctrnn_torchrl import _native; " \
               "assert _native.available(); print(time.perf_counter() - t)"
        out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "CTRNN_TORCHRL_CACHE": cache},
                             capture_output=True, text=True, check=True)
        return float(out.stdout.split()[-1])


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def measure(n: int, k: int, epochs: int, updates: int) -> dict:
    config = PRESETS["default"].replace(trials_per_update=k, epochs=epochs)
    learners = BatchedLearners(list(range(n)), config, evaluate_every_update=True)
    while min(len(b) for b in learners.buffers) < config.train_trials:
        learners.update()
    wall = collect = train = evaluate = 0.0
    for _ in range(updates):
        t0 = time.perf_counter()
        result = learners.update()
        wall += time.perf_counter() - t0
        collect += result["collect_s"]
        train += result["train_s"]
        evaluate += result["eval_s"]
    out = {"wall": wall / updates, "collect": collect / updates, "train": train / updates, "eval": evaluate / updates}
    # The floor: the bare kernels on inputs prepared beforehand.
    cell = learners.module.cell
    with learners.params.to_module(cell):
        weights = cell_weights(cell)
        low, high = learners.action_range
        _, indices = rollout_layout(learners.module, learners.policy[1])
        indices.pop("prediction_index")
        # alive: the buffers that the pointers in args point into
        args, *alive = rollout_kernel_args(learners._kernel_env, cell, config.max_steps, learners.noise.noise.clone(),
                                           action_low=low, action_high=high, **indices)
    lib = _native.library()
    # the rollout kernel alone, its arguments and output buffers allocated beforehand (no tensordict assembly)
    out["collect_floor"] = _best(lambda: lib.rollout(*args), 5)
    batch = learners._training_batch()
    params = [learners.params.get(name).detach().clone() for name in learners._WEIGHTS]
    optimizer = torch.optim.Adam(params, lr=config.lr)
    out["train_floor"] = _best(lambda: native_train_epochs(learners.loss, params, weights[5:], batch, optimizer, epochs),
                               3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="*", default=[1, 16])
    parser.add_argument("--per-update", type=int, default=None, help="trials_per_update K (default: the preset's)")
    parser.add_argument("--epochs", type=int, default=None, help="BPTT epochs per update (default: the preset's)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--no-build", action="store_true", help="skip timing the kernels' first build")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if not _native.available():
        raise SystemExit("the native kernels are not built (no C compiler?): nothing to compare with a floor.")
    epochs = args.epochs or PRESETS["default"].epochs
    args.per_update = args.per_update or PRESETS["default"].trials_per_update
    if not args.no_build:
        print(f"native kernels' first build (fresh cache, C compile + load): {build_time():.2f} s")
    print(f"K = {args.per_update} trials per update, {epochs} epochs; seconds per update (best of "
          f"{args.updates} averaged; floors: the bare kernels)")
    print(f"{'N':>4} {'update':>8} {'vs N=1':>7} {'collect':>8} {'floor':>7} {'ratio':>6} {'train':>8} {'floor':>7} "
          f"{'ratio':>6} {'eval':>7} {'eval/upd':>8}")
    base = None
    for n in args.sizes:
        m = measure(n, args.per_update, epochs, args.updates)
        base = base or m["wall"]
        print(f"{n:>4} {m['wall']:>8.4f} {m['wall'] / base:>7.2f} {m['collect']:>8.4f} {m['collect_floor']:>7.4f} "
              f"{m['collect'] / m['collect_floor']:>6.2f} {m['train']:>8.4f} {m['train_floor']:>7.4f} "
              f"{m['train'] / m['train_floor']:>6.2f} {m['eval']:>7.4f} {m['eval'] / m['wall']:>8.1%}")


if __name__ == "__main__":
    main()
