"""The command line every console script shares: one parser, one set of run flags, one ``--set`` parser.

:class:`CommandParser` is argparse with two guarantees more: a flag given twice
is an error (argparse keeps the last one silently) and no flag is an
abbreviation of another (``--seed`` is its own flag, not ``--seeds`` cut
short). :func:`add_run_arguments` adds the flags of a training run, the same
names and meanings in every script:

=======================  =====================================================
``--seed N``             one seed (default 0)
``--seeds 0-4``          several, e.g. ``0-4`` or ``0,2,5`` (not with ``--seed``)
``--out DIR``            the run's folder (resumed if it holds the same run)
``--threads N``          torch threads (default 1)
``--device cpu``         where the networks run (default cpu)
``--logger csv``         TorchRL's ``get_logger``: csv, tensorboard, wandb, mlflow
``--checkpoint-every S`` seconds between checkpoints (default 60; also at the end and on Ctrl-C)
``--no-progress``        no progress bar
``--set NAME=VALUE ...`` settings by name (each script says whose)
=======================  =====================================================

Every bad value is an argparse error (exit 2, one line naming the flag and the
value) before any folder is made.
"""
from __future__ import annotations

import argparse
import ast
import os
import re
import shlex
from pathlib import Path
from typing import Sequence

__all__ = [
    "CommandParser", "add_run_arguments", "check_out", "check_run_arguments", "literal", "out_problem",
    "parse_assignments", "parse_ints", "parse_seeds", "resume_command", "run_seeds",
]


class CommandParser(argparse.ArgumentParser):
    """An ``argparse.ArgumentParser`` that refuses a flag given twice and abbreviations of flags.

    Examples:
        >>> p = CommandParser(prog="demo")
        >>> _ = p.add_argument("--seeds")
        >>> p.parse_args(["--seeds", "0-1"]).seeds
        '0-1'
        >>> import contextlib, io
        >>> err = io.StringIO()
        >>> with contextlib.redirect_stderr(err):
        ...     try:
        ...         p.parse_args(["--seeds", "0-1", "--seeds", "5"])
        ...     except SystemExit as e:
        ...         print(e.code)
        2
        >>> err.getvalue().splitlines()[-1]
        'demo: error: --seeds is given twice: give it once'
    """

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)

    def parse_known_args(self, args=None, namespace=None):
        import sys

        argv = list(sys.argv[1:] if args is None else args)
        seen: dict[str, str] = {}
        for token in argv:
            if token == "--":
                break
            flag = token.split("=", 1)[0]
            action = self._option_string_actions.get(flag)
            if action is None or isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
                continue
            first = seen.get(action.dest)
            if first == flag:
                self.error(f"{flag} is given twice: give it once")
            if first is not None:
                self.error(f"{first} and {flag} are the same setting: give one of them")
            seen[action.dest] = flag
        return super().parse_known_args(argv, namespace)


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


def signed_ints(text: str) -> list[int]:
    """:func:`parse_ints` with negative ints (an index from the end, as ``--hide -1``)."""
    return parse_ints(text, negative=True)


def literal(text: str):
    """A Python literal (``0.5``, ``None``, ``True``, ``[5, 1]``), else the text itself (``recent``).

    Examples:
        >>> literal("0.5"), literal("[5, 1]"), literal("best"), literal("(1, 2)")
        (0.5, [5, 1], 'best', [1, 2])
    """
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        return text
    return list(value) if isinstance(value, tuple) else value


def parse_assignments(items: Sequence[str], flag: str = "--set") -> dict:
    """``["phi=20", "train_on=recent"]`` -> ``{"phi": 20, "train_on": "recent"}`` (values by :func:`literal`).

    ``ValueError`` (naming the item) for an item without ``=`` or a name given twice.

    Examples:
        >>> parse_assignments(["lr=1e-3", "tau=[1, 2]"])
        {'lr': 0.001, 'tau': [1, 2]}
    """
    out: dict = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"expected NAME=VALUE, got {item!r}")
        if name in out:
            raise ValueError(f"{name} is set twice ({name}={out[name]!r} and {item!r}): set it once")
        out[name] = literal(value)
    return out


def add_run_arguments(parser: argparse.ArgumentParser, *, out: str, set_help: str, seed: bool = True,
                      checkpoints: bool = True, logger: bool = True) -> None:
    """The flags of a training run (the table in this module's docstring), the same in every script."""
    from .run import LOGGERS

    if seed:
        group = parser.add_mutually_exclusive_group()
        group.add_argument("--seed", type=int, default=None, help="one seed (default 0)")
        group.add_argument("--seeds", type=str, default=None, help="several seeds, e.g. 0-4 or 0,2,5")
    parser.add_argument("--out", type=Path, default=Path(out),
                        help=f"the run's folder, resumed if it holds the same run (default {out})")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the ops are small)")
    parser.add_argument("--device", default="cpu", help="where the networks run: cpu (default) or cuda[:N]")
    if logger:
        parser.add_argument("--logger", choices=LOGGERS, default="csv",
                            help="TorchRL logger backend (default csv; the others need their package installed; "
                                 "wandb logs offline, mlflow takes one learner per process)")
    if checkpoints:
        parser.add_argument("--checkpoint-every", type=float, default=60.0, metavar="SECONDS",
                            help="seconds between checkpoints (default 60; also at the end and on Ctrl-C)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (e.g. for a log file)")
    parser.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help=set_help)


def run_seeds(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[int]:
    """The seeds of ``--seed`` / ``--seeds`` (default ``[0]``), or an argparse error naming the flag."""
    if getattr(args, "seeds", None) is not None:
        try:
            return parse_seeds(args.seeds)
        except ValueError as err:
            parser.error(f"--seeds {args.seeds}: {err}")
    seed = 0 if getattr(args, "seed", None) is None else args.seed
    if seed < 0:
        parser.error(f"--seed must be >= 0, got {seed}")
    return [seed]


def check_run_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace, *, cpu_only: str | None = None
                        ) -> None:
    """Argparse errors (exit 2) for :func:`add_run_arguments`' flags; ``cpu_only``: why this script runs on the CPU alone."""
    import torch

    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if hasattr(args, "checkpoint_every") and not args.checkpoint_every >= 0:
        parser.error(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    try:
        device = torch.device(args.device)
    except (RuntimeError, TypeError) as err:
        parser.error(f"--device {args.device}: not a torch device ({str(err).splitlines()[0]})")
    if device.type != "cpu":
        if cpu_only is not None:
            parser.error(f"--device {args.device}: {cpu_only}")
        if device.type != "cuda":
            parser.error(f"--device {args.device}: cpu or cuda[:N]")
        if not torch.cuda.is_available():
            parser.error(f"--device {args.device}: CUDA is not available here (torch {torch.__version__})")
        if device.index is not None and device.index >= torch.cuda.device_count():
            parser.error(f"--device {args.device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    args.device = device
    if hasattr(args, "logger"):
        from .run import check_logger

        try:
            check_logger(args.logger)
        except (ImportError, ValueError) as err:
            parser.error(f"--logger {args.logger}: {err}")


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

    Examples:
        >>> resume_command("/usr/bin/ctrnn-ppo", ["--seeds", "0-4"])
        'ctrnn-ppo --seeds 0-4'
    """
    if not str(script).endswith(".py"):
        return shlex.join([Path(script).name, *argv])
    here = Path(script).resolve()
    shown = os.path.relpath(here)
    return shlex.join(["python", shown if not shown.startswith("..") else str(here), *argv])
