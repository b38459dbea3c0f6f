"""Reproduce Arie et al. (2007): a CTRNN actor-critic learns the pendulum swing-up from the angle alone.

Each update (Sec. 2.4, 3): every learner collects 6 s trials with exploration
noise (``trials_per_update`` of them, 8 in the default preset, 1 in the
paper's) -> the failure penalty rewrites the last five rewards of an
over-rotation -> each trial is offered to the learner's consolidation database
(stored if its total beats a fraction of the best) -> the CTRNN is trained by
BPTT on stored trials with the TD-shaped teaching signals of Eqs. 12-13 -> its
network runs once without noise from rest (the *learned balance* test) -> log.
Many seeds (and settings, ``--sweep``) run as one batch; every learner computes
what it would alone.

    ctrnn-swingup --seed 0 --until-balanced --out runs/seed0
    ctrnn-swingup --seeds 0-19 --max-trials 3200 --out runs/seeds
    ctrnn-swingup --seeds 0-3 --sweep phi=20,50 --out runs/sweep

A run killed at any moment resumes from its last checkpoint when started again
with the same command and ``--out`` (only ``--max-trials`` and ``--until-*``
may change); a folder moved or copied resumes into itself. One process at a
time runs in a folder (``run.lock``): a second one is refused, naming the first
one's pid. Ctrl-C (SIGINT) or SIGTERM stops the run after the update under way,
with a checkpoint, a line saying where it stopped and how to resume, no
outputs, and exit status 130 / 143. Per learner it writes ``metrics.json``, the
paper's figures, ``policy.pt`` (the first balanced network, else the best noise-free one;
``ctrnn_torchrl.load_policy`` reads it), ``final_policy.pt``, ``swingup.gif``
and the logs; ``summary.md`` over the learners.
"""
from __future__ import annotations

import signal
import sys

import torch

from ..learners import CheckpointError, RunMismatch, SwingUpRun
from ..learners.cli import (
    CommandParser, add_arguments, add_output_arguments, check_out, check_output_arguments, parse_learners, resume_command,
)
from ..learners.run import FolderInUse, RunInterrupted, check_logger

PROG = "pendulum_swingup.py"


def build_parser() -> CommandParser:
    """The recipe's flags (the shared run flags, what to train, what to draw)."""
    parser = CommandParser(description=__doc__)
    add_arguments(parser, out="runs/swingup")
    add_output_arguments(parser)
    return parser


def build(argv: list[str] | None = None):
    """Parses and checks the command line; every error is an argparse error (exit 2) before any folder is made."""
    parser = build_parser()
    args = parser.parse_args(argv)
    check_output_arguments(parser, args)
    config, seeds, overrides, names, _ = parse_learners(parser, args)
    try:
        check_logger(args.logger, len(seeds))
    except (ImportError, ValueError) as err:
        parser.error(f"--logger {args.logger}: {err}")
    check_out(parser, args.out)
    run = SwingUpRun(
        args.out, seeds, config, overrides, names, logger=args.logger,
        checkpoint_every=args.checkpoint_every, write_figures=not args.no_figures, gifs=not args.no_gif,
        progress=not args.no_progress,
    )
    return args, run


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args, run = build(argv)
    torch.set_num_threads(args.threads)
    try:
        resumed = run.check_resumable()
    except (CheckpointError, RunMismatch) as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    resume = f"resume with {resume_command(sys.argv[0], argv)}"
    try:
        run.open()
        if resumed is not None:
            print(f"resuming {args.out} at trial {run.trial}", file=sys.stderr)
        run.run(args.max_trials, until_balanced=args.until_balanced, until_hold=args.until_hold)
        if run.stopped_by is not None:  # SIGINT / SIGTERM: a checkpoint, no outputs
            print(f"{PROG}: stopped by {signal.Signals(run.stopped_by).name} at trial {run.trial} of "
                  f"{args.max_trials} per learner (checkpoint {run.checkpoint}; no outputs written): {resume}",
                  file=sys.stderr)
            return 128 + run.stopped_by
        print(run.finish())
        return 0
    except (FolderInUse, CheckpointError, RunMismatch) as err:  # the latter two: a checkpoint changed meanwhile
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    except RunInterrupted as err:  # the run is whole in its checkpoint; summary.md (written last) is not there
        print(f"{PROG}: {err} (the checkpoint holds all {run.trial} trials per learner; summary.md not written): "
              f"run the same command again to write them", file=sys.stderr)
        return 128 + err.signum
    except KeyboardInterrupt:  # a second Ctrl-C, or one before the run began: out at once
        held = (f"the checkpoint holds trial {run.saved_trial} of {args.max_trials}" if run.saved_trial is not None
                else "no checkpoint written by this process")
        print(f"{PROG}: interrupted at once ({held}; no outputs written): {resume}", file=sys.stderr)
        return 128 + signal.SIGINT
    except OSError as err:  # a full disk, a folder gone: the last checkpoint is intact
        print(f"{PROG}: error: {_os_error(err)}", file=sys.stderr)
        return 1
    finally:
        run.close()


def _os_error(err: OSError) -> str:
    """An OS error in one line: the file and the cause."""
    if err.filename is not None and err.strerror:
        return f"{err.filename}: {err.strerror}"
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


if __name__ == "__main__":
    raise SystemExit(main())
