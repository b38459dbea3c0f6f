"""The command line shared by the swing-up recipes (``recipes/pendulum_swingup.py``, ``recipes/sweep.py``).

:func:`add_arguments` adds the flags that say *what* to train (``--preset``,
``--seed(s)``, ``--set``, ``--sweep``, the ablations, the budget) and
:func:`parse_learners` turns them into a checked ``(config, seeds, overrides,
names)``: every bad value is an argparse error (exit 2, one line naming the
flag and the value) before anything is written.
"""
from __future__ import annotations

import argparse
import ast
import itertools
import os
import re
import shlex
import sys
from pathlib import Path

from .config import PER_LEARNER, PRESETS, LearnerConfig

__all__ = ["add_arguments", "parse_learners", "parse_seeds", "check_out", "out_problem", "resume_command"]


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


def parse_ints(text: str, *, negative: bool = False) -> list[int]:
    """An argparse ``type`` for lists of ints: ``"0-2"`` -> [0, 1, 2]; ``"1,3"`` -> [1, 3]; with
    ``negative``, ``"-1"`` -> [-1] (e.g. an index from the end). A bad item or a descending range is an
    :class:`argparse.ArgumentTypeError` naming it."""
    number = r"-?\d+" if negative else r"\d+"
    out: list[int] = []
    for part in text.split(","):
        match = re.fullmatch(rf"\s*({number})\s*(?:-\s*({number})\s*)?", part)
        if match is None:
            raise argparse.ArgumentTypeError(f"expected ints and ranges such as 0-2,5, got {text!r}")
        lo, hi = match.groups()
        if hi is not None and int(hi) < int(lo):
            raise argparse.ArgumentTypeError(f"empty range {part!r} in {text!r}")
        out.extend(range(int(lo), int(hi) + 1) if hi is not None else [int(lo)])
    return out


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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of what to train: preset, seeds, settings, sweep, ablations and the trial budget."""
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default", help="settings (default: the best found)")
    parser.add_argument("--seed", type=int, default=0, help="one seed (ignored with --seeds)")
    parser.add_argument("--seeds", type=str, default=None, help="several seeds as one batch, e.g. 0-4 or 0,2,5")
    parser.add_argument("--max-trials", type=int, default=3200, help="trials per learner (default 3200)")
    parser.add_argument("--until-balanced", action="store_true",
                        help="stop once every learner's network has balanced the pendulum noise-free")
    parser.add_argument("--until-hold", action="store_true", help="stop once every learner has had a noisy hold")
    parser.add_argument("--no-context", action="store_true", help="ablation: no context units")
    parser.add_argument("--full-observation", action="store_true", help="ablation: observe theta_dot too")
    parser.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help="override config fields")
    parser.add_argument("--sweep", nargs="*", default=[], metavar="NAME=V1,V2",
                        help=f"grid over per-learner settings {PER_LEARNER}, crossed with the seeds")


def add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of what a run writes and shows: ``--logger``, ``--checkpoint-every``, ``--no-gif``, ``--no-figures``, ``--no-progress``."""
    from .run import LOGGERS

    parser.add_argument("--logger", choices=LOGGERS, default="csv",
                        help="TorchRL logger backend (default csv; the others need their package installed, on every "
                             "machine of a cluster; wandb logs offline, mlflow takes one learner per run or setting)")
    parser.add_argument("--checkpoint-every", type=float, default=60.0, metavar="SECONDS",
                        help="seconds between checkpoints (default 60; also at the end and on Ctrl-C)")
    parser.add_argument("--no-gif", action="store_true", help="do not render each learner's swingup.gif")
    parser.add_argument("--no-figures", action="store_true", help="do not draw the paper's figures per learner")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (e.g. for a log file)")


def check_output_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Argparse errors (exit 2) for the flags of :func:`add_output_arguments`."""
    if not args.checkpoint_every >= 0:
        parser.error(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")


def out_problem(path: str | os.PathLike) -> str | None:
    """Why a run could not write its folder ``path``, in a few words (``None``: it can), changing nothing.

    The folder itself if it exists, else its nearest existing parent: it must be a folder, on a
    file system that is not mounted read-only, writable by this user.

    Examples:
        >>> import pathlib, tempfile
        >>> notes = pathlib.Path(tempfile.mkdtemp()) / "notes.txt"
        >>> _ = notes.write_text("")
        >>> out_problem(notes / "run").endswith("notes.txt exists and is not a folder")
        True
        >>> out_problem(notes.parent / "new" / "run") is None
        True
    """
    path = Path(path)
    probe = path.absolute()
    while not probe.exists() and probe != probe.parent:  # the nearest existing folder, to be written in
        probe = probe.parent
    if not probe.is_dir():
        return f"{probe} exists and is not a folder"
    try:
        read_only = bool(os.statvfs(probe).f_flag & os.ST_RDONLY)
    except (AttributeError, OSError):  # no statvfs (Windows)
        read_only = False
    if read_only:
        return f"{probe} is on a read-only file system"
    if not os.access(probe, os.W_OK | os.X_OK):
        return f"{probe} is not writable by this user (permission denied)"
    return None


def check_out(parser: argparse.ArgumentParser, path: str | os.PathLike, flag: str = "--out") -> None:
    """An argparse error (exit 2) if the run's folder ``path`` cannot be written (:func:`out_problem`)."""
    problem = out_problem(path)
    if problem is not None:
        parser.error(f"{flag} {path}: cannot write the run there: {problem}")


def resume_command(script: str | os.PathLike, argv: list[str]) -> str:
    """The command that runs ``script`` again with ``argv``, for a shell.

    A ``.py`` file runs through ``python`` (relative to here if below here); a
    console script (``ctrnn-swingup``, ...) by its name.
    """
    if not str(script).endswith(".py"):
        return shlex.join([Path(script).name, *argv])
    here = Path(script).resolve()
    shown = os.path.relpath(here)
    return shlex.join(["python", shown if not shown.startswith("..") else str(here), *argv])


def parse_learners(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """``(config, learner_seeds, overrides, names, settings)`` from :func:`add_arguments`'s flags.

    ``settings`` lists the sweep's combinations (``[{}]`` without a sweep);
    each learner is one seed of one setting, named ``seed<N>[_<name><value>...]``.
    """
    if args.max_trials < 1:
        parser.error(f"--max-trials must be >= 1, got {args.max_trials}")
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
    overrides = [o for o in settings for _ in seeds]
    names = [f"seed{s}" + "".join(f"_{k}{_label(v)}" for k, v in o.items()) for s, o in zip(learner_seeds, overrides)]
    if len(set(names)) != len(names):
        parser.error(f"--sweep {' '.join(args.sweep)}: two settings give one learner name")
    return config, learner_seeds, overrides, names, settings
