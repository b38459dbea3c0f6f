"""Reproduce Arie et al. (2007): a CTRNN actor-critic learns the pendulum swing-up from the angle alone.

Each update (Sec. 2.4, 3): every learner collects 6 s trials with exploration
noise (``trials_per_update`` of them, 16 in the default preset, 1 in the
paper's) -> the failure penalty rewrites the last five rewards of an
over-rotation -> each trial is offered to the learner's consolidation database
(stored if its total beats a fraction of the best) -> the CTRNN is trained by
BPTT on stored trials with the TD-shaped teaching signals of Eqs. 12-13 -> its
network runs once without noise from rest (the *learned balance* test) -> log.
Many seeds (and settings, ``--sweep``) run as one batch; every learner computes
what it would alone.

    python recipes/pendulum_swingup.py --seed 0 --until-balanced --out runs/seed0
    python recipes/pendulum_swingup.py --seeds 0-19 --max-trials 3200 --out runs/seeds
    python recipes/pendulum_swingup.py --seeds 0-3 --sweep phi=20,50 --out runs/sweep

A run killed at any moment resumes from its last checkpoint when started again
with the same command and ``--out`` (only ``--max-trials`` and ``--until-*``
may change). Per learner it writes ``metrics.json``, the paper's figures,
``policy.pt`` (the best noise-free network; ``ctrnn_torchrl.load_policy``
reads it), ``final_policy.pt``, ``swingup.gif`` and the logs; ``summary.md``
over the learners.
"""
from __future__ import annotations

import argparse
import ast
import itertools
import sys
from pathlib import Path

import torch

from ctrnn_torchrl.learners import PER_LEARNER, PRESETS, CheckpointError, LearnerConfig, RunMismatch, SwingUpRun
from ctrnn_torchrl.learners.run import LOGGERS, check_logger


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,3,7"`` -> [0, 3, 7]; duplicates and bad ranges raise ``ValueError``."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            first, last = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise ValueError(f"not a seed or a range of seeds: {part!r} (expected e.g. 0-4 or 0,2,5)") from None
        if first < 0 or last < first:
            raise ValueError(f"a seed range goes from a seed >= 0 up: {part!r}")
        seeds.extend(range(first, last + 1))
    duplicates = sorted({s for s in seeds if seeds.count(s) > 1})
    if duplicates:
        raise ValueError(f"seed(s) {duplicates} given twice: two learners would be one")
    return seeds


def split_assignment(item: str) -> tuple[str, str]:
    """``"phi=20"`` -> ("phi", "20")."""
    name, sep, value = item.partition("=")
    if not sep or not name:
        raise ValueError(f"expected NAME=VALUE, got {item!r}")
    return name, value


def _value(text: str):
    """A Python literal (``0.5``, ``None``, ``True``, ``[5, 1]``), else the text itself (``recent``)."""
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text
    return list(value) if isinstance(value, tuple) else value


def _values(text: str) -> list:
    """``"20,50"`` -> [20, 50]; ``"[5,1,1,5,5,5],5"`` -> [[5, 1, 1, 5, 5, 5], 5]; ``"best,recent"`` -> the words."""
    if not text.strip():
        raise ValueError("no values")
    try:
        values = list(ast.literal_eval(f"[{text}]"))
    except (ValueError, SyntaxError):
        values = [_value(v) for v in text.split(",")]
    if any(v == "" for v in values):
        raise ValueError(f"an empty value in {text!r}")
    return values


def _label(value) -> str:
    """A setting as a folder-name part: ``50.0`` -> ``50.0``, ``[5, 1]`` -> ``5-1``."""
    return "-".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def _coerce(name: str, value):
    """Ints where the field is a float (``phi=20`` -> 20.0), so that the config check sees the number."""
    default = getattr(LearnerConfig(), name, None)
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def build(argv: list[str] | None = None):
    """Parses and checks the command line; every error is an argparse error (exit 2) before any folder is made."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default", help="settings (default: the best found)")
    parser.add_argument("--seed", type=int, default=0, help="one seed (ignored with --seeds)")
    parser.add_argument("--seeds", type=str, default=None, help="several seeds as one batch, e.g. 0-4 or 0,2,5")
    parser.add_argument("--max-trials", type=int, default=3200, help="trials per learner (default 3200)")
    parser.add_argument("--until-balanced", action="store_true",
                        help="stop once every learner's network has balanced the pendulum noise-free")
    parser.add_argument("--until-hold", action="store_true", help="stop once every learner has had a noisy hold")
    parser.add_argument("--out", type=Path, default=Path("runs/swingup"), help="output folder (resumed if it holds a run)")
    parser.add_argument("--no-context", action="store_true", help="ablation: no context units")
    parser.add_argument("--full-observation", action="store_true", help="ablation: observe theta_dot too")
    parser.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help="override config fields")
    parser.add_argument("--sweep", nargs="*", default=[], metavar="NAME=V1,V2",
                        help=f"grid over per-learner settings {PER_LEARNER}, crossed with the seeds")
    parser.add_argument("--logger", choices=LOGGERS, default="csv",
                        help="TorchRL logger backend (default csv; the others need their package installed, wandb "
                             "logs offline, mlflow one learner only)")
    parser.add_argument("--checkpoint-every", type=float, default=60.0, metavar="SECONDS",
                        help="seconds between checkpoints (default 60; also at the end and on Ctrl-C)")
    parser.add_argument("--no-gif", action="store_true", help="do not render each learner's swingup.gif")
    parser.add_argument("--no-figures", action="store_true", help="do not draw the paper's figures per learner")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1: the ops are tiny, more threads only contend)")
    args = parser.parse_args(argv)

    if args.max_trials < 1:
        parser.error(f"--max-trials must be >= 1, got {args.max_trials}")
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if not args.checkpoint_every >= 0:
        parser.error(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    try:
        seeds = parse_seeds(args.seeds) if args.seeds is not None else [args.seed]
    except ValueError as err:
        parser.error(f"--seeds {args.seeds}: {err}")
    if any(s < 0 for s in seeds):
        parser.error(f"--seed must be >= 0, got {args.seed}")
    changes = {}
    for item in args.set:
        try:
            name, text = split_assignment(item)
        except ValueError as err:
            parser.error(f"--set: {err}")
        changes[name] = _coerce(name, _value(text))
    if args.no_context:
        changes["context_size"] = 0
    if args.full_observation:
        changes["full_observation"] = True
    try:
        config = PRESETS[args.preset].replace(**changes)
    except (ValueError, TypeError) as err:
        parser.error(f"--set {' '.join(args.set)}: {err}")
    grid = {}
    for item in args.sweep:
        try:
            name, text = split_assignment(item)
            grid[name] = [_coerce(name, v) for v in _values(text)]
        except ValueError as err:
            parser.error(f"--sweep {item}: {err}")
        if name not in PER_LEARNER:
            parser.error(f"--sweep {item}: only {', '.join(PER_LEARNER)} may differ between learners")
        for v in grid[name]:
            try:
                config.replace(**{name: v})
            except (ValueError, TypeError) as err:
                parser.error(f"--sweep {item}: {err}")
    settings = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())] or [{}]
    learner_seeds = [s for _ in settings for s in seeds]
    overrides = [o for o in settings for _ in seeds]
    names = [f"seed{s}" + "".join(f"_{k}{_label(v)}" for k, v in o.items()) for s, o in zip(learner_seeds, overrides)]
    if len(set(names)) != len(names):
        parser.error(f"--sweep {' '.join(args.sweep)}: two settings give one learner name")
    try:
        check_logger(args.logger, len(learner_seeds))
    except (ImportError, ValueError) as err:
        parser.error(f"--logger {args.logger}: {err}")
    run = SwingUpRun(
        args.out, learner_seeds, config, overrides, names, logger=args.logger,
        checkpoint_every=args.checkpoint_every, write_figures=not args.no_figures, gifs=not args.no_gif,
    )
    return args, run


def main(argv: list[str] | None = None) -> int:
    args, run = build(argv)
    torch.set_num_threads(args.threads)
    try:
        resumed = run.check_resumable()
    except (CheckpointError, RunMismatch) as err:
        print(f"pendulum_swingup.py: error: {err}", file=sys.stderr)
        return 2
    run.open()
    if resumed is not None:
        print(f"resuming {args.out} at trial {run.trial}", file=sys.stderr)
    run.run(args.max_trials, until_balanced=args.until_balanced, until_hold=args.until_hold)
    print(run.finish())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
