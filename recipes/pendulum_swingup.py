"""Reproduce Arie et al. (2007): a CTRNN actor-critic learns the pendulum swing-up from the angle alone.

Each update (Sec. 2.4, 3): every learner collects 6 s trials with exploration
noise on its action (``trials_per_update`` of them, 16 in the default preset,
1 in the paper's) -> the failure penalty rewrites the last five rewards of an
over-rotation -> each trial is offered to the learner's consolidation database
(stored if its total beats a fraction of the best) -> the CTRNN is trained by
BPTT on stored trials with the TD-shaped teaching signals of Eqs. 12-13 -> log
-> checkpoint. Many seeds (and settings, ``--sweep``) run as one batch.

    python recipes/pendulum_swingup.py --seed 0 --out runs/seed0
    python recipes/pendulum_swingup.py --seeds 0-4 --max-trials 12800 --out runs/seeds
    python recipes/pendulum_swingup.py --seeds 0-3 --sweep phi=20,50 --out runs/sweep

A run killed at any moment resumes from its last completed trial when started
again with the same ``--out``.
"""
from __future__ import annotations

import argparse
import ast
import itertools
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from torchrl.record.loggers import CSVLogger

from ctrnn_torchrl.analysis.report import LearnerRecord, write_learner_outputs, write_summary
from ctrnn_torchrl.learners import PER_LEARNER, PRESETS, BatchedLearners


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,3,7"`` -> [0, 3, 7]."""
    seeds = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        seeds.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
    return seeds


def split_assignment(item: str) -> tuple[str, str]:
    """``"phi=20"`` -> ("phi", "20")."""
    name, sep, value = item.partition("=")
    if not sep:
        raise SystemExit(f"expected NAME=VALUE, got {item!r}")
    return name, value


def _value(text: str):
    """A Python literal (``0.5``, ``None``, ``True``), else the text itself (``recent``)."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _values(text: str) -> list:
    """``"20,50"`` -> [20, 50]; ``"[5,1,1,5,5,5],5"`` -> [[5, 1, 1, 5, 5, 5], 5]; ``"best,recent"`` -> the words."""
    try:
        return list(ast.literal_eval(f"[{text}]"))
    except (ValueError, SyntaxError):
        return [_value(v) for v in text.split(",")]


def _label(value) -> str:
    """A setting as a folder-name part: ``50.0`` -> ``50.0``, ``[5, 1]`` -> ``5-1``."""
    return "-".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default", help="settings (default: the best found)")
    parser.add_argument("--seed", type=int, default=0, help="one seed (ignored with --seeds)")
    parser.add_argument("--seeds", type=str, default=None, help="several seeds as one batch, e.g. 0-4 or 0,2,5")
    parser.add_argument("--max-trials", type=int, default=8000,
                        help="trials per learner (default 8000: 500 updates of the default preset)")
    parser.add_argument("--until-hold", action="store_true", help="stop once every learner has held the pendulum")
    parser.add_argument("--out", type=Path, default=Path("runs/swingup"), help="output folder (resumed if it holds a run)")
    parser.add_argument("--no-context", action="store_true", help="ablation: no context units")
    parser.add_argument("--full-observation", action="store_true", help="ablation: observe theta_dot too")
    parser.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help="override config fields")
    parser.add_argument("--sweep", nargs="*", default=[], metavar="NAME=V1,V2",
                        help=f"grid over per-learner settings {PER_LEARNER}, crossed with the seeds")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1: the ops are tiny, more threads only contend)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    # --set tau=[5,1,1,5,5,5] takes one value; --sweep phi=20,50 a comma-separated list (tau=[5,1,1,5,5,5],5 too).
    changes = {name: _value(value) for name, value in map(split_assignment, args.set)}
    if args.no_context:
        changes["context_size"] = 0
    if args.full_observation:
        changes["full_observation"] = True
    config = PRESETS[args.preset].replace(**changes)
    grid = {name: _values(value) for name, value in map(split_assignment, args.sweep)}
    settings = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())] or [{}]
    seeds = parse_seeds(args.seeds) if args.seeds else [args.seed]
    learner_seeds = [s for _ in settings for s in seeds]
    overrides = [o for o in settings for _ in seeds]
    names = [
        f"seed{s}" + "".join(f"_{k}{_label(v)}" for k, v in o.items()) for s, o in zip(learner_seeds, overrides)
    ]

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    learners = BatchedLearners(learner_seeds, config, overrides)
    records = [LearnerRecord(name, seed, learners.configs[k]) for k, (name, seed) in enumerate(zip(names, learner_seeds))]
    ckpt = out / "checkpoint.pt"
    wall0 = 0.0
    if ckpt.exists():
        state = torch.load(ckpt, weights_only=False)
        learners.load_state_dict(state["learners"])
        records = state["records"]
        wall0 = state["wall_s"]
        print(f"resuming {out} at trial {learners.trial}", file=sys.stderr)
    loggers = [CSVLogger(exp_name=name, log_dir=str(out / "logs")) for name in names]

    start = time.perf_counter() - wall0
    # One update a step: trials_per_update trials per learner (the last update may pass --max-trials).
    bar = tqdm(initial=learners.trial, total=args.max_trials, desc="trial")
    while learners.trial < args.max_trials:
        if args.until_hold and all(r.success_trial_total is not None for r in records):
            break
        t0 = time.perf_counter()
        trial = learners.trial
        result = learners.run_trial()
        wall = time.perf_counter() - start
        for k, rec in enumerate(records):
            rec.record(trial, result, k, wall, collect_s=result["collect_s"], train_s=result["train_s"])
        learners.save(ckpt, {"records": records, "wall_s": wall})
        for k, (logger, rec) in enumerate(zip(loggers, records)):
            for key, value in rec.scalars().items():
                logger.log_scalar(key, value, step=learners.trial - 1)
        best = max(records, key=lambda r: r.best_return)
        bar.update(learners.trial - trial)
        bar.set_postfix(ret=f"{float(result['returns'].max()):.1f}", stored=records[0].trials_stored,
                        best=f"{best.best_return:.1f}", holds=sum(r.success for r in records),
                        s_per_update=f"{time.perf_counter() - t0:.2f}")
    bar.close()

    evaluation = learners.evaluate()
    for k, rec in enumerate(records):
        rec.evaluate(evaluation[k])
        target = out if len(records) == 1 else out / rec.name
        write_learner_outputs(rec, target)
    write_summary(records, out / "summary.md", config=config)
    print((out / "summary.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
