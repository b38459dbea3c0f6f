"""Cost of a control step: make_swingup_env() against TorchRL's PendulumEnv.

Both envs run random-action rollouts of 120 steps (one 6 s trial) behind the
same transforms (StepCounter, InitTracker, RewardSum; ours adds
AngleOnlyObservation), measured in the same run, at batch 1 and batch 256.
"Batch 1" is the unbatched env of each (``make_swingup_env()`` and
``PendulumEnv()``), the way a single trial is collected; at batch 256 PendulumEnv
(stateless, not batch-locked) gets its batch from a BatchSizeTransform.

    python benchmarks/env_step.py [--repeats 5] [--batch 1 256]
"""
from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import (
    BatchSizeTransform,
    Compose,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.custom import PendulumEnv

from ctrnn_torchrl.envs import make_swingup_env

STEPS = 120


def _ours(batch: int):
    env = make_swingup_env(None if batch == 1 else batch)

    def rollout():
        return env.rollout(STEPS, break_when_any_done=False)

    return rollout


def _torchrl(batch: int):
    # PendulumEnv is not batch-locked: BatchSizeTransform gives it a batch of
    # ``batch`` pendulums (the same random start state, expanded).
    batching = [] if batch == 1 else [BatchSizeTransform(batch_size=[batch])]
    env = TransformedEnv(
        PendulumEnv(),
        Compose(*batching, StepCounter(STEPS), InitTracker(), RewardSum()),
    )

    def rollout():
        return env.rollout(STEPS, break_when_any_done=False)

    return rollout


def _us_per_step(rollout, repeats: int) -> float:
    """Best-of-``repeats`` wall time of one rollout, in microseconds per control step."""
    rollout()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        data = rollout()
        best = min(best, time.perf_counter() - start)
    return best / data.shape[-1] * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 256])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"us per control step, best of {args.repeats} rollouts of {STEPS} steps")
    print(f"{'batch':>6} {'ours':>10} {'PendulumEnv':>12} {'ratio':>7}")
    for batch in args.batch:
        ours = _us_per_step(_ours(batch), args.repeats)
        theirs = _us_per_step(_torchrl(batch), args.repeats)
        print(f"{batch:>6} {ours:>10.1f} {theirs:>12.1f} {ours / theirs:>7.2f}")
    print("ratio = ours / PendulumEnv (target <= 1.0 at batch 1)")


if __name__ == "__main__":
    main()
