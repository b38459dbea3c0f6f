"""The agents' one command line: ``ctrnn-ppo`` and ``ctrnn-sac`` (and an agent of yours) are :func:`main` of their agent.

The flags: what to train on (``--env``, ``--env-id``, ``--hide``,
``--full-observation``, ``--radians``, ``--last-action``), which memories
(``--core``, a registered core's name each; ``--set NAME=VALUE``: their
settings, checked against the ones each core registers), one ``--flag`` per
field of the agent's config (its task's value unless given), and the run flags
every script shares (:func:`~ctrnn_torchrl.lifecycle.cli.add_run_arguments`).
Every ``--core`` x ``--seeds`` is one :class:`~ctrnn_torchrl.agents.AgentRun`
in ``OUT/<core>/seed<N>/``, in turn; the same command resumes where a run
stopped; at the end ``OUT/summary.md`` and ``OUT/learning_curve.png`` report every
run in ``OUT``. Every error is one line before any folder is made.
"""
from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
from pathlib import Path

import torch

from ..analysis.agents import report
from ..envs import check_hide, gym_spec
from ..envs.memory import CUE_TASKS
from ..envs.pomdp import DEFAULT_HIDE, SWINGUP
from ..envs.transforms import LastAction
from ..lifecycle import FolderInUse
from ..lifecycle.cli import CommandParser, add_run_arguments, check_out, check_run_arguments, resume_command, run_seeds
from ..lifecycle.cli import signed_ints
from ..lifecycle.run import CheckpointError, RunInterrupted, RunMismatch
from ..modules.cores import SET_HELP, core_names, get_core, parse_core_settings
from .base import Agent, Task, config_fields
from .run import AgentRun

__all__ = ["EPILOG", "Plan", "build_parser", "main", "plan"]

#: What every agent's ``--help`` ends with: what a run writes and how it resumes.
EPILOG = """\
Each --core x --seeds is a run of its own, in OUT/<core>/seed<N>/: policy.pt (the noise-free actor:
ctrnn_torchrl.load_policy, ctrnn-play), metrics.json (written last), logs/, checkpoint.pt. The same command
resumes a run killed or stopped (Ctrl-C, SIGTERM: a checkpoint, exit 130 / 143) and skips a finished one;
other settings, another --logger or a second process on a run's folder are refused. OUT/summary.md and
OUT/learning_curve.png report every run in OUT (--report OUT rebuilds them)."""


@dataclasses.dataclass
class Plan:
    """What a command line asks for: the runs (one per core and seed) and how they run."""

    agent_class: type
    config: object
    task: Task
    cores: list[str]
    settings: dict[str, dict]
    units: dict[str, int]
    seeds: list[int]
    args: argparse.Namespace
    prog: str = ""

    def runs(self):
        """One :class:`AgentRun` per core and seed, in ``OUT/<core>/seed<N>``."""
        a = self.args
        for core in self.cores:
            for seed in self.seeds:
                yield AgentRun(self.agent_class, self.config, self.task, core, self.settings[core], self.units[core],
                               seed, a.out / core / f"seed{seed}", logger=a.logger,
                               checkpoint_every=a.checkpoint_every, progress=not a.no_progress, device=a.device)


def build_parser(agent_class: type[Agent], *, doc: str | None = None, prog: str | None = None) -> CommandParser:
    """The agent's flags: the task, the cores, one per config field, and the shared run flags."""
    p = CommandParser(prog=prog, description=doc, epilog=EPILOG)
    p.add_argument("--report", type=Path, metavar="OUT", help="only rebuild OUT/summary.md and OUT/learning_curve.png")
    p.add_argument("--core", nargs="+", default=["ctrnn"], help=f"memory: {', '.join(core_names())} (mlp: none)")
    p.add_argument("--env", choices=("gym", SWINGUP, *CUE_TASKS), default="gym",
                   help="gym: a Gymnasium id (--env-id); swingup: the paper's task from the angle alone; cue10, cue50: "
                        "a cue seen at the first step and asked for 10 or 50 steps later")
    p.add_argument("--env-id", default="Pendulum-v1", help="Gymnasium id, or module:EnvId (default Pendulum-v1)")
    p.add_argument("--hide", type=signed_ints, default=None,
                   help="observation entries to hide, e.g. 2 or 1,3 or -1 (default: the velocities of Pendulum, "
                        "CartPole, MountainCarContinuous)")
    p.add_argument("--full-observation", action="store_true",
                   help="the swing-up with theta_dot observed, a Gymnasium task with nothing hidden (the fully observed bar)")
    p.add_argument("--radians", action=argparse.BooleanOptionalAction, default=None,
                   help="the swing-up's observation in rad (and rad/s), centred; --no-radians: the paper's [0, 1] "
                        "(default: the task's)")
    p.add_argument("--obs-noise", type=float, default=0.0, metavar="SIGMA",
                   help="Gaussian noise of std SIGMA on what is seen (default 0: none)")
    p.add_argument("--last-action", action=argparse.BooleanOptionalAction, default=False,
                   help="each core reads the previous action beside the observation (zero at a reset); torchrl >= 0.15")
    add_run_arguments(p, out=f"runs/{agent_class.name}_pomdp", set_help=SET_HELP)
    for f, kind in config_fields(agent_class.config_class):
        flag = "--" + f.name.replace("_", "-")
        text = f"{f.metadata.get('help', '')} (default: the task's, else {f.default})"
        if kind is bool:
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            p.add_argument(flag, type=kind, default=None, choices=f.metadata.get("choices"), help=text)
    return p


def _task(parser, args) -> Task:
    if not (args.obs_noise >= 0 and args.obs_noise < float("inf")):
        parser.error(f"--obs-noise must be a finite number >= 0, got {args.obs_noise}")
    if args.env != "gym":
        if args.hide:
            parser.error(f"--hide: {args.env} hides nothing itself; --hide is for --env gym")
        if args.radians and args.env != SWINGUP:
            parser.error("--radians is the swing-up's (--env swingup)")
        return Task(args.env, (), full_observation=args.full_observation, noise=args.obs_noise)
    if args.radians:
        parser.error("--radians is the swing-up's (--env swingup)")
    if args.full_observation and args.hide:
        parser.error("--full-observation hides nothing: drop --hide")
    try:
        name = gym_spec(args.env_id).id
        hide = [] if args.full_observation else (DEFAULT_HIDE.get(name, []) if args.hide is None else args.hide)
        hide = check_hide(name, hide)
    except ValueError as err:
        parser.error(f"--{'hide' if str(err).startswith('hide') else 'env-id'}: {' '.join(str(err).split())}")
    return Task(name, tuple(hide), full_observation=args.full_observation, noise=args.obs_noise)


def plan(agent_class: type[Agent], argv: list[str] | None = None, *, doc: str | None = None) -> Plan:
    """Parses and checks the command line; every error is an argparse error (exit 2) before any folder is made."""
    parser = build_parser(agent_class, doc=doc)
    args = parser.parse_args(argv)
    if args.report is not None:
        parser.error("--report takes one folder and no other flag: --report OUT")
    check_run_arguments(parser, args)
    known = core_names()
    bad = [c for c in args.core if c not in known]
    if bad or len(set(args.core)) != len(args.core):
        parser.error(f"--core: expected distinct names among {', '.join(known)}, got {' '.join(args.core)}")
    seeds = run_seeds(parser, args)
    task = _task(parser, args)
    defaults = dict(agent_class.task_defaults.get(task.name, {}))
    radians = args.radians if args.radians is not None else bool(defaults.pop("radians", False))
    defaults.pop("radians", None)
    if args.last_action and LastAction is None:
        parser.error("--last-action needs torchrl >= 0.15 (torchrl.envs.transforms.LastAction)")
    task = dataclasses.replace(task, radians=radians and task.swingup, last_action=args.last_action,
                               action="box" if agent_class.actions == "box" else "discrete")
    values = {}
    for f, _ in config_fields(agent_class.config_class):
        given = getattr(args, f.name)
        values[f.name] = given if given is not None else defaults.get(f.name, f.default)
    try:
        config = agent_class.config_class(**values)
        config.check()
    except (ValueError, TypeError) as err:
        name = str(err).split(":")[0]
        parser.error(f"--{name.replace('_', '-')}: {str(err)[len(name) + 2:] or err}")
    if config.keep and not task.swingup:
        parser.error("--keep is the swing-up's (--env swingup): it keeps a policy by the 20 s balance test")
    settings, units = _core_settings(parser, agent_class, task, args, config)
    try:
        agent_class.preflight(config, task, {c: units[c] for c in args.core})
    except (ValueError, MemoryError) as err:
        parser.error(f"--env-id {task.name}: {err}" if isinstance(err, ValueError) else str(err))
    check_out(parser, args.out)
    return Plan(agent_class, config, task, list(args.core), settings, units, seeds, args, parser.prog)


def _core_settings(parser, agent_class, task: Task, args, config) -> tuple[dict, dict]:
    """Each core's settings (its defaults, the task's, ``--set``) and units (``--hidden``, else the task's for it)."""
    given = {}
    for item in args.set:
        name, sep, _ = item.partition("=")
        if not sep or not name:
            parser.error(f"--set: expected NAME=VALUE, got {item!r}")
        if name in given:
            parser.error(f"--set: {name} is set twice: set it once")
        given[name] = item
    owners = {name: [c for c in args.core if name in get_core(c).settings] for name in given}
    orphans = [name for name, cores in owners.items() if not cores]
    if orphans:
        parser.error(f"--set {' '.join(given[n] for n in orphans)}: no setting of the core(s) {', '.join(args.core)} "
                     f"({'; '.join(f'{c}: ' + (', '.join(get_core(c).settings) or 'none') for c in args.core)})")
    settings, units = {}, {}
    for core in args.core:
        base = dict(agent_class.core_defaults.get(task.name, {}).get(core, {}))
        own = base.pop("hidden", config.hidden)
        units[core] = args.hidden if args.hidden is not None else own
        base = {k: v(units[core]) if callable(v) else v for k, v in base.items()}
        mine = [given[n] for n in given if core in owners[n]]
        try:
            settings[core] = parse_core_settings(core, mine, units[core], base)
        except ValueError as err:
            parser.error(f"--set ({core}): {err}")
    return settings, units


def main(agent_class: type[Agent], argv: list[str] | None = None, *, doc: str | None = None,
         title: str | None = None) -> int:
    """The command line of ``agent_class``: train every ``--core`` x ``--seeds`` in turn, or ``--report OUT`` alone.

    Exit 0 when every run finished (a diverged one says so, in its line and its ``metrics.json``), 2 for a
    refused command (bad flags, another process in a run's folder, a checkpoint of other settings), 130 / 143
    after SIGINT / SIGTERM (the run under way checkpointed, no outputs of it written), 1 for a failed write.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    title = title or agent_class.name.upper()
    if argv[:1] == ["--report"]:
        parser = build_parser(agent_class, doc=doc)
        if len(argv) != 2:
            parser.error("--report takes one folder and no other flag: --report OUT")
        try:
            print(report(Path(argv[1]), title=title))
        except (FileNotFoundError, ValueError, KeyError) as err:
            parser.error(f"--report: {str(err).strip().splitlines()[0]}")
        return 0
    p = plan(agent_class, argv, doc=doc)
    prog = p.prog
    torch.set_num_threads(p.args.threads)
    resume = f"resume with {resume_command(sys.argv[0], argv)}"
    run = None
    try:
        for run in p.runs():
            run.execute()
    except RunInterrupted as err:
        print(f"{prog}: {err} (checkpoint {run.checkpoint}; no outputs of it written): {resume}", file=sys.stderr)
        return 128 + err.signum
    except KeyboardInterrupt:  # a second Ctrl-C: out at once, the last checkpoint whole
        print(f"{prog}: interrupted at once (the last checkpoint of {run.label if run else 'the run'} is whole; no "
              f"outputs of it written): {resume}", file=sys.stderr)
        return 128 + signal.SIGINT
    except (FolderInUse, CheckpointError, RunMismatch) as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a full disk, a folder gone: the last checkpoint is whole
        print(f"{prog}: error: {str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__}",
              file=sys.stderr)
        return 1
    print(report(p.args.out, title=title))
    return 0
