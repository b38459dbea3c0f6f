"""The command line of the swing-up recipes (``ctrnn-swingup``, ``ctrnn-sweep``) and of ``ctrnn-gym``'s learners.

:func:`add_arguments` adds the flags that say *what* to train (``--preset``,
the ablations, ``--sweep``, the budget) beside the run flags every script
shares (:func:`~ctrnn_torchrl.lifecycle.cli.add_run_arguments`: ``--seed(s)``,
``--out``, ``--threads``, ``--device``, ``--logger``, ``--checkpoint-every``,
``--no-progress``, ``--set``: here ``LearnerConfig`` fields), and
:func:`parse_learners` turns them into a checked ``(config, seeds, overrides,
names)``: every bad value is an argparse error (exit 2, one line naming the
flag and the value) before anything is written.
"""
from __future__ import annotations

import argparse
import ast
import itertools
import sys

from ..lifecycle.cli import (
    CommandParser, add_run_arguments, check_out, check_run_arguments, literal, out_problem, parse_assignments,
    parse_ints, parse_seeds, resume_command, run_seeds,
)
from .config import PER_LEARNER, PRESETS, LearnerConfig

__all__ = ["CommandParser", "add_arguments", "add_output_arguments", "check_out", "config_changes", "out_problem",
           "parse_ints", "parse_learners", "parse_seeds", "resume_command"]

#: The help of ``--set`` in the learners' scripts.
SET_HELP = "LearnerConfig fields, e.g. epochs=10 lr=0.005 train_on=recent tau=[5,1,1,5,5,5]"
#: Why the learners' scripts run on the CPU alone (``--device``).
CPU_ONLY = "the swing-up learners run on the CPU (their native kernels and batched matmuls): use --device cpu"


def split_assignment(item: str) -> tuple[str, str]:
    """``"phi=20"`` -> ("phi", "20")."""
    name, sep, value = item.partition("=")
    if not sep or not name:
        raise ValueError(f"expected NAME=VALUE, got {item!r}")
    return name, value


_value = literal  # the name of earlier versions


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


def add_arguments(parser: argparse.ArgumentParser, *, out: str) -> None:
    """The flags of what to train (preset, sweep, ablations, the trial budget) and the shared run flags."""
    add_run_arguments(parser, out=out, set_help=SET_HELP)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default", help="settings (default: the best found)")
    parser.add_argument("--max-trials", type=int, default=3200, help="trials per learner (default 3200)")
    parser.add_argument("--until-balanced", action="store_true",
                        help="stop once every learner's network has balanced the pendulum noise-free")
    parser.add_argument("--until-hold", action="store_true", help="stop once every learner has had a noisy hold")
    parser.add_argument("--no-context", action="store_true", help="ablation: no context units")
    parser.add_argument("--full-observation", action="store_true", help="ablation: observe theta_dot too")
    parser.add_argument("--sweep", nargs="*", default=[], metavar="NAME=V1,V2",
                        help=f"grid over per-learner settings {PER_LEARNER}, crossed with the seeds")


def add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of what a swing-up run draws: ``--no-gif``, ``--no-figures``."""
    parser.add_argument("--no-gif", action="store_true", help="do not render each learner's swingup.gif")
    parser.add_argument("--no-figures", action="store_true", help="do not draw the paper's figures per learner")


def check_output_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Argparse errors (exit 2) for the shared run flags (:func:`~ctrnn_torchrl.lifecycle.cli.check_run_arguments`)."""
    check_run_arguments(parser, args, cpu_only=CPU_ONLY)


def config_changes(items, base: LearnerConfig) -> LearnerConfig:
    """``base`` with ``--set``'s ``NAME=VALUE`` items applied; ``ValueError`` naming the item or the field."""
    changes = {name: _coerce(name, value) for name, value in parse_assignments(items).items()}
    return base.replace(**changes)


def parse_learners(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """``(config, learner_seeds, overrides, names, settings)`` from :func:`add_arguments`'s flags.

    ``settings`` lists the sweep's combinations (``[{}]`` without a sweep);
    each learner is one seed of one setting, named ``seed<N>[_<name><value>...]``.
    """
    if args.max_trials < 1:
        parser.error(f"--max-trials must be >= 1, got {args.max_trials}")
    seeds = run_seeds(parser, args)
    ablations = {}
    if args.no_context:
        ablations["context_size"] = 0
    if args.full_observation:
        ablations["full_observation"] = True
    try:
        config = config_changes(args.set, PRESETS[args.preset]).replace(**ablations)
    except (ValueError, TypeError) as err:
        parser.error(f"--set {' '.join(args.set)}: {err}")
    k = config.trials_per_update
    if args.max_trials < k:
        parser.error(f"--max-trials {args.max_trials}: less than one update, which runs trials_per_update={k} "
                     f"trials per learner: ask for at least {k}")
    if args.max_trials % k:
        whole = -(-args.max_trials // k) * k
        print(f"note: --max-trials {args.max_trials} is not a whole number of updates of {k} trials: each learner "
              f"runs {whole}", file=sys.stderr)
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
    size = config.population_size
    if size > 1 and len(settings) > 1 and len(seeds) % size:
        parser.error(f"--sweep with population_size={size}: populations are {size} consecutive learners, and "
                     f"{len(seeds)} seeds per setting would put two settings in one population: give a multiple "
                     f"of {size} seeds (or --set population_size=1)")
    learner_seeds = [s for _ in settings for s in seeds]
    from ..lifecycle.limits import check_memory
    from .batched import database_bytes

    try:  # the databases are allocated whole at the first trial: refuse a size that cannot be, up front
        check_memory(database_bytes(config, len(learner_seeds), 2 if config.full_observation else 1),
                     f"capacity={config.capacity} ({len(learner_seeds)} learners' databases of {config.max_steps}-step trials)")
    except MemoryError as err:
        parser.error(f"--set: {err}")
    overrides = [o for o in settings for _ in seeds]
    names = [f"seed{s}" + "".join(f"_{k}{_label(v)}" for k, v in o.items()) for s, o in zip(learner_seeds, overrides)]
    if len(set(names)) != len(names):
        parser.error(f"--sweep {' '.join(args.sweep)}: two settings give one learner name")
    return config, learner_seeds, overrides, names, settings
