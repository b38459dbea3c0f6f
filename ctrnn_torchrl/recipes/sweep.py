"""Sweeps of seeds x settings on Ray Tune: one Tune trial (one CPU) per setting, its seeds as one batch.

The same flags as ``ctrnn-swingup`` say what to train (``--preset``,
``--seed(s)``, ``--set``, ``--sweep NAME=V1,V2``, the budget); each setting of
the ``--sweep`` grid is a Tune trial that trains the ``--seeds`` as one batch,
exactly as the swing-up recipe would (the same numbers, bit for bit), reports
to Tune after every update and writes the recipe's per-learner outputs in its
Tune trial folder, ``<out>/tune/<setting>/``. At the end ``<out>/summary.md``
holds every learner, with a row per setting.

    ctrnn-sweep --seeds 0-7 --sweep phi=20,50,200 --out runs/phi            # a local Ray, all cores
    ctrnn-sweep --seeds 0-15 --sweep tau_feedback=1.0,5.0 sigma_end=0.02,0.05 \\
        --address HEAD:6379 --out /shared/runs/grid                                        # a Ray cluster

A sweep stopped at any moment resumes when run again with the same command and
``--out`` (Tune restores the experiment, each trial resumes from its own
checkpoint; only ``--max-trials`` and ``--until-*`` may change; one driver at
a time per ``--out``, ``sweep.lock``). On a cluster ``--out`` must be a folder
every machine sees at the same path, and every machine needs this package and Ray.
"""
from __future__ import annotations

import importlib.util
import sys

from ..learners import CheckpointError, RunMismatch
from ..learners.cli import (
    CommandParser, add_arguments, add_output_arguments, check_out, check_output_arguments, parse_learners, resume_command,
)
from ..learners.run import FolderInUse, check_logger
from ..learners.sweep import RaySweep, SweepError, SweepInterrupted


def build_parser() -> CommandParser:
    """The sweep's flags: the swing-up recipe's, and Ray's."""
    parser = CommandParser(description=__doc__)
    add_arguments(parser, out="runs/sweep")
    parser.add_argument("--address", default=None,
                        help="join the Ray cluster at this address (HOST:6379, or auto for the one on this machine); "
                             "default: start a local Ray")
    parser.add_argument("--num-cpus", type=int, default=None,
                        help="CPUs of the local Ray (default: this machine's cores); one trial takes --threads of them")
    parser.add_argument("--max-failures", type=int, default=2,
                        help="restarts of a failed trial (a lost worker or node) from its checkpoint (default 2)")
    add_output_arguments(parser)
    return parser


def build(argv: list[str] | None = None):
    """Parses and checks the command line; every error is an argparse error (exit 2) before any folder is made."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.num_cpus is not None and args.num_cpus < 1:
        parser.error(f"--num-cpus must be >= 1, got {args.num_cpus}")
    if args.num_cpus is not None and args.address is not None:
        parser.error(f"--num-cpus {args.num_cpus} is for a local Ray: a cluster's CPUs are set by `ray start --num-cpus` "
                     f"on each machine (--address {args.address})")
    if args.address is not None and not args.address.strip():
        parser.error("--address: empty (HOST:PORT, or auto)")
    if args.max_failures < 0:
        parser.error(f"--max-failures must be >= 0, got {args.max_failures}")
    check_output_arguments(parser, args)
    config, seeds, overrides, names, settings = parse_learners(parser, args)
    try:
        check_logger(args.logger, len(seeds) // len(settings))  # the learners of one trial
    except (ImportError, ValueError) as err:
        parser.error(f"--logger {args.logger}: {err}")
    if importlib.util.find_spec("ray") is None:
        parser.error('Ray Tune is not installed: pip install -e ".[ray]" (or pip install "ray[tune]")')
    check_out(parser, args.out)
    sweep = RaySweep(
        args.out, config, seeds, overrides, names, max_trials=args.max_trials, until_balanced=args.until_balanced,
        until_hold=args.until_hold, logger=args.logger, checkpoint_every=args.checkpoint_every,
        write_figures=not args.no_figures, gifs=not args.no_gif, threads=args.threads, max_failures=args.max_failures,
    )
    return args, sweep


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args, sweep = build(argv)
    try:
        resumed = sweep.check_resumable()
    except (CheckpointError, RunMismatch) as err:
        print(f"sweep.py: error: {err}", file=sys.stderr)
        return 2
    if resumed:
        print(f"resuming the sweep in {args.out}", file=sys.stderr)
    try:
        text = sweep.fit(address=args.address, num_cpus=args.num_cpus)
    except KeyboardInterrupt:  # before Tune took the signal over, or a second Ctrl-C
        print(f"sweep.py: interrupted at once (each trial keeps its last checkpoint; no summary written): resume "
              f"with {resume_command(sys.argv[0], argv)}", file=sys.stderr)
        return 130
    except ConnectionError as err:
        print(f"sweep.py: error: {err}", file=sys.stderr)
        return 1
    except (FolderInUse, CheckpointError, RunMismatch) as err:  # the latter two: the folder changed meanwhile
        print(f"sweep.py: error: {err}", file=sys.stderr)
        return 2
    except SweepInterrupted as err:
        print(f"sweep.py: {err}: resume with {resume_command(sys.argv[0], argv)}", file=sys.stderr)
        return 128 + err.signum
    except SweepError as err:
        print(f"sweep.py: error: {err}", file=sys.stderr)
        return 1
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
