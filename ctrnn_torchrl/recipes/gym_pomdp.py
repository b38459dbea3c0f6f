"""Train the CTRNN actor-critic on a Gymnasium task with part of the observation hidden.

The learner is the library's own :class:`~ctrnn_torchrl.learners.BatchedLearners`
(the same CTRNN module, loss and consolidation buffer as the swing-up recipe);
only the environment changes. By default it is Gymnasium's ``Pendulum-v1``
(observation ``[cos theta, sin theta, theta_dot]``, reward in
``[-16.2736, 0]``, random start, 200 steps) with ``theta_dot`` hidden: the task
of rl-zoo's ``PendulumNoVel-v1``. :func:`~ctrnn_torchrl.envs.make_gym_env` builds the batch of
``n`` tasks that the learners need (``unit_range=True``: observation and
reward mapped to ``[0, 1]``).

Each learner's task is seeded with the learner's seed, so a run repeats and a
learner sees the same episodes whatever batch it runs in. Each trial: every
learner runs one episode with exploration noise -> offers it to its database ->
trains (``BatchedLearners.update``). At the end, every learner's network
runs noise-free from ``--eval-starts`` fixed starts, as does a constant
mid-range action (no torque) for reference. ``metrics.json`` and
``summary.md`` report returns on Gymnasium's own reward scale (the reward map
undone) and the environment steps used; ``logs/`` holds one CSV log per learner.

    ctrnn-gym --seeds 0-2 --max-trials 300 --out runs/gym_pomdp
    ctrnn-gym --seeds 0 --max-trials 50 --set epochs=10 lr=0.005 --out runs/try

One process at a time runs in a folder (``run.lock``); a run started again in a
folder of a run with other settings is refused, naming them; the same
command runs it again from the start (this recipe keeps no checkpoint), its
logs rewritten, never appended to. Ctrl-C or SIGTERM stops it after the
trial under way, writing nothing more (exit 130 / 143).

Another task needs a box observation whose visible entries have finite bounds,
a one-dimensional box action and ``--reward-range=LOW,HIGH`` of its per-step
reward. The learners treat a terminated episode as a failure (the paper's
over-rotation penalty); for a task that terminates on success, pass
``--set failure_penalty_steps=0``.
"""
from __future__ import annotations

import dataclasses
import functools
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Sequence

import torch
from tqdm import tqdm

from torchrl.data import Bounded
from torchrl.envs import RewardScaling, TransformedEnv

from ..analysis.metrics import trial_mask
from ..envs import REWARD_RANGES, check_hide, gym_spec, make_gym_env
from ..learners import BatchedLearners, LearnerConfig
from ..learners.cli import CPU_ONLY, SET_HELP, config_changes
from ..lifecycle import FolderInUse, FolderLock, RunMismatch, catch_stop_signals, differences, read_json, write_json
from ..lifecycle.cli import CommandParser, add_run_arguments, check_out, check_run_arguments, run_seeds, signed_ints
from ..lifecycle.run import close_logger, make_logger

#: The published recurrent baseline on the same task (rl-baselines3-zoo, benchmark.md).
ANCHOR = {
    "algorithm": "sb3-contrib RecurrentPPO (ppo_lstm), rl-zoo PendulumNoVel-v1",
    "return_mean": -217.933,
    "return_std": 140.094,
    "env_steps": 100_000,
    "source": "rl-baselines3-zoo benchmark.md",
}

#: Settings for Pendulum-v1 (200-step episodes): the swing-up's V and U units without
#: leak, noise decaying to 0.02 and the learning rate to 1e-3, with the schedules fitted
#: to a few hundred trials; one trial per update (its Gymnasium envs are batched
#: (num_envs,) only) and 30 epochs. The swing-up's balance tests (keep_balance) need
#: its true angle, which a Gymnasium task does not give.
DEFAULT_CONFIG = LearnerConfig(
    max_steps=200, trials_per_update=1, tau_feedback=1.0, sigma_end=0.02, sigma_decay_trials=300,
    lr_end=1e-3, lr_decay_trials=1000,
)

#: Gymnasium seeds of the noise-free evaluation starts (one start per seed, the same for every learner).
EVAL_SEED = 1_000_000


def make_gym_pomdp_env(
    num_envs: int,
    env_id: str = "Pendulum-v1",
    *,
    hide: Sequence[int] = (2,),
    max_steps: int = 200,
    reward_range: tuple[float, float] | None = None,
    seeds: Sequence[int] | None = None,
) -> TransformedEnv:
    """``num_envs`` copies of a Gymnasium task for the learners: :func:`~ctrnn_torchrl.envs.make_gym_env`
    with observation and reward mapped to ``[0, 1]``, checked for the one bounded action the CTRNN drives.

    Examples:
        >>> env = make_gym_pomdp_env(3, seeds=[0, 1, 2])
        >>> env.batch_size, env.observation_spec["observation"].shape  # theta_dot is gone
        (torch.Size([3]), torch.Size([3, 2]))
        >>> bool(env.rollout(200)["next", "reward"].min() >= 0)
        True
    """
    env = make_gym_env(env_id, num_envs, hide=hide, max_steps=max_steps, unit_range=True,
                       reward_range=reward_range, seeds=seeds)
    action = env.action_spec_unbatched
    if not isinstance(action, Bounded) or action.shape != (1,):
        raise ValueError(f"{env_id}: the CTRNN drives one bounded action, got the action spec {action}.")
    return env


def gym_returns(env: TransformedEnv, rollout) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-learner episode returns on the task's own reward scale, and the steps they took.

    Undoes ``env``'s :class:`~torchrl.envs.RewardScaling` on the rewards of a
    :meth:`BatchedLearners.collect` rollout ``[n, T]``. Exact for episodes that
    are not terminated; a terminated one carries the library's failure penalty
    on its last steps, which has no counterpart on the task's scale.
    """
    scaling = next((t for t in env.transform if isinstance(t, RewardScaling)), None)
    if scaling is None:
        raise ValueError("gym_returns needs the env's RewardScaling transform (see make_gym_pomdp_env).")
    mask = rollout.get("mask")
    reward = rollout.get(("next", "reward")).squeeze(-1) * scaling.scale + scaling.loc
    return (reward * mask).sum(-1), mask.sum(-1)


def evaluate(learners: BatchedLearners, starts: int) -> torch.Tensor:
    """Noise-free episode returns (task scale) of every learner from ``starts`` fixed starts, ``[n, starts]``.

    Start ``j`` is the first reset after seeding every task with
    ``EVAL_SEED + j``: the same initial state for every learner and every run.
    """
    out = []
    for j in range(starts):
        learners.env.reset(seed=[EVAL_SEED + j] * learners.n)
        out.append(gym_returns(learners.env, learners.evaluate())[0])
    return torch.stack(out, -1)


def constant_action_returns(learners: BatchedLearners, starts: int) -> list[float]:
    """Task-scale returns of the constant mid-range action (Pendulum: no torque) from :func:`evaluate`'s starts.

    The do-nothing reference for the evaluation returns.
    """
    env = learners.env
    action = torch.full(env.action_spec.shape, sum(learners.action_range) / 2)
    out = []
    for j in range(starts):
        env.reset(seed=[EVAL_SEED + j] * learners.n)
        rollout = env.rollout(learners.config.max_steps, lambda td: td.set("action", action), break_when_any_done=False)
        rollout.set("mask", trial_mask(rollout.get(("next", "terminated")).squeeze(-1)))
        out.append(float(gym_returns(env, rollout)[0][0]))
    return out


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    return statistics.fmean(values), statistics.pstdev(values)


def write_summary(metrics: dict, path: Path) -> None:
    """The per-seed table and the anchor, as Markdown."""
    last = metrics["last_episodes"]
    steps = metrics["env_steps_per_learner"]
    lines = [
        f"# CTRNN actor-critic on {metrics['env_id']} with observation entries {metrics['hidden']} hidden",
        "",
        f"{metrics['trials']} trials per learner ({steps} environment steps each), training wall time "
        f"{metrics['wall_s']:.0f} s (all learners batched in one process). Returns on the task's own reward "
        f"scale: mean of the last {last} training episodes (with exploration noise), and of noise-free "
        f"episodes from {metrics['eval_starts']} fixed starts.",
        "",
        f"| seed | last {last} episodes | noise-free eval | best episode | trials stored |",
        "|---|---|---|---|---|",
    ]
    for name, s in metrics["learners"].items():
        ev = "" if s["eval_mean"] is None else f"{s['eval_mean']:.1f}"
        lines.append(f"| {name} | {s['last_mean']:.1f} | {ev} | {s['best']:.1f} | {s['trials_stored']} |")
    agg = metrics["over_seeds"]
    ev = "" if agg["eval_mean"] is None else f"{agg['eval_mean']:.1f} ± {agg['eval_std']:.1f}"
    lines.append(f"| **mean ± std over seeds** | {agg['last_mean']:.1f} ± {agg['last_std']:.1f} | {ev} | | |")
    base = metrics["constant_action"]
    if base["eval_mean"] is not None:
        lines.append(f"| constant mid-range action (reference) | | {base['eval_mean']:.1f} | | |")
    a = metrics["anchor"]
    lines += [
        "",
        f"Anchor: {a['algorithm']}: {a['return_mean']:.0f} ± {a['return_std']:.0f} after "
        f"{a['env_steps']:,} environment steps ({a['source']}).",
        "",
    ]
    path.write_text("\n".join(lines))


def parse_set(items: Sequence[str]) -> dict:
    """``["epochs=10", "train_on=recent", "lr_end=0.001"]`` -> the LearnerConfig changes, checked (the swing-up's
    ``--set`` parser, :func:`~ctrnn_torchrl.learners.cli.config_changes`); a bad item is a ``ValueError`` naming it."""
    config = config_changes(items, LearnerConfig())
    return {k: getattr(config, k) for k in {item.partition("=")[0] for item in items}}


def build_parser() -> CommandParser:
    parser = CommandParser(description=__doc__)
    add_run_arguments(parser, out="runs/gym_pomdp", set_help=SET_HELP, checkpoints=False)
    parser.add_argument("--max-trials", type=int, default=300, help="episodes per learner (default 300)")
    parser.add_argument("--env-id", default="Pendulum-v1", help="a Gymnasium id (default Pendulum-v1)")
    parser.add_argument("--hide", type=signed_ints, default=[2], help="observation entries to hide (default 2: theta_dot)")
    parser.add_argument("--reward-range", type=lambda s: tuple(map(float, s.split(","))), default=None,
                        metavar="LOW,HIGH", help="per-step reward range (default: known for Pendulum-v1)")
    parser.add_argument("--max-steps", type=int, default=None, help="steps per episode (default: the config's, 200)")
    parser.add_argument("--last", type=int, default=10, help="report the mean of the last N episodes (default 10)")
    parser.add_argument("--eval-starts", type=int, default=5, help="noise-free evaluation episodes (default 5)")
    return parser


def parse(argv: list[str] | None = None):
    """``(args, config, reward_range)``; every error is an argparse error (exit 2, one line) before any folder is made."""
    parser = build_parser()
    args = parser.parse_args(argv)
    check_run_arguments(parser, args, cpu_only=CPU_ONLY)
    if args.max_trials < 1 or args.last < 1 or args.eval_starts < 0:
        parser.error("need --max-trials >= 1, --last >= 1 and --eval-starts >= 0.")
    args.seeds = run_seeds(parser, args) if (args.seed is not None or args.seeds is not None) else [0, 1, 2]
    try:
        config = config_changes(args.set, DEFAULT_CONFIG)
        if args.max_steps is not None:
            config = config.replace(max_steps=args.max_steps)
    except (ValueError, TypeError) as err:
        parser.error(f"--set {' '.join(args.set)}: {err}")
    if config.trials_per_update != 1:
        parser.error(f"trials_per_update={config.trials_per_update}: this recipe's Gymnasium envs run one trial "
                     "per learner (batch size (num_envs,)); only 1 is supported here.")
    try:
        spec = gym_spec(args.env_id)
    except ValueError as err:
        parser.error(f"--env-id: {err}")
    try:
        args.hide = check_hide(args.env_id, args.hide)
    except ValueError as err:
        parser.error(f"--hide {','.join(map(str, args.hide))}: {err}")
    reward_range = args.reward_range or REWARD_RANGES.get(spec.id)  # as make_gym_env looks it up
    try:  # one task, built and dropped: what the learners' envs would refuse (bounds, action, steps)
        make_gym_pomdp_env(1, env_id=args.env_id, hide=args.hide, max_steps=config.max_steps,
                           reward_range=reward_range).close()
    except (ValueError, TypeError) as err:
        parser.error(f"--env-id {args.env_id}: {' '.join(str(err).split())}")  # a spec's repr spans lines
    check_out(parser, args.out)
    return args, config, reward_range


def run_spec(args, config: LearnerConfig, reward_range) -> dict:
    """What identifies a run of this recipe (``run.json``): a folder holding another is refused."""
    return {"env_id": args.env_id, "hidden": list(args.hide), "seeds": list(args.seeds), "max_trials": args.max_trials,
            "reward_range": list(reward_range) if reward_range else None, "last": args.last,
            "eval_starts": args.eval_starts, "logger": args.logger, "config": dataclasses.asdict(config)}


def check_folder(out: Path, spec: dict) -> None:
    """:class:`~ctrnn_torchrl.lifecycle.RunMismatch` if ``out`` holds a run of other settings (``run.json``)."""
    path = out / "run.json"
    if not path.exists():
        return
    saved = read_json(path, what="run file")
    diff = differences(saved, spec, top=tuple(k for k in spec if k != "config"))
    if diff:
        raise RunMismatch(f"{out} holds a run with other settings ({'; '.join(diff)}): pick another --out.")


def train(learners: BatchedLearners, loggers: list, max_trials: int, progress: bool, stop: list) -> dict:
    """``max_trials`` updates of every learner, logged; ``stop`` (a signal number put there) ends it after a trial."""
    n = learners.n
    record = {"returns": [[] for _ in range(n)], "stored": [0] * n, "env_steps": [0] * n}
    bar = tqdm(range(max_trials), desc="trial", disable=not progress)
    for trial in bar:
        if stop:
            break
        result = learners.update()
        episode, steps = gym_returns(learners.env, result["rollout"])
        for k, logger in enumerate(loggers):
            record["returns"][k].append(float(episode[k]))
            record["env_steps"][k] += int(steps[k])
            record["stored"][k] += bool(result["stored"][k])
            for key, value in (("return", float(episode[k])), ("return_mapped", float(result["returns"][k])),
                               ("stored", float(result["stored"][k])), ("trials_stored", float(record["stored"][k]))):
                logger.log_scalar(key, value, step=trial)
        bar.set_postfix(ret=f"{float(episode.mean()):.0f}", best=f"{max(max(r) for r in record['returns']):.0f}")
    bar.close()
    return record


def metrics_of(args, config, reward_range, learners, record: dict, wall: float) -> dict:
    """The run's ``metrics.json``: per learner its returns and noise-free evaluation, the over-seeds means, the anchor."""
    evals = evaluate(learners, args.eval_starts) if args.eval_starts > 0 else None
    reference = constant_action_returns(learners, args.eval_starts) if args.eval_starts > 0 else None
    returns, stored, env_steps = record["returns"], record["stored"], record["env_steps"]
    per_learner = {}
    for k, seed in enumerate(args.seeds):
        per_learner[f"seed{seed}"] = {
            "seed": seed, "returns": returns[k], "last_mean": statistics.fmean(returns[k][-args.last:]),
            "best": max(returns[k]), "trials_stored": stored[k], "env_steps": env_steps[k],
            "eval_returns": None if evals is None else evals[k].tolist(),
            "eval_mean": None if evals is None else float(evals[k].mean()),
        }
    last_mean, last_std = _mean_std([s["last_mean"] for s in per_learner.values()])
    eval_mean, eval_std = (None, None) if evals is None else _mean_std([s["eval_mean"] for s in per_learner.values()])
    return {
        "env_id": args.env_id, "hidden": args.hide, "reward_range": list(reward_range), "trials": args.max_trials,
        "env_steps_per_learner": max(env_steps), "env_steps_all_learners": sum(env_steps), "wall_s": wall,
        "last_episodes": args.last, "eval_starts": args.eval_starts, "config": dataclasses.asdict(config),
        "learners": per_learner,
        "over_seeds": {"last_mean": last_mean, "last_std": last_std, "eval_mean": eval_mean, "eval_std": eval_std},
        "constant_action": {"eval_returns": reference,
                            "eval_mean": None if reference is None else statistics.fmean(reference)},
        "anchor": ANCHOR,
    }


def main(argv: list[str] | None = None) -> int:
    """``ctrnn-gym``: the learners on a Gymnasium task; a run in ``--out`` alone, refused if another's settings are there."""
    args, config, reward_range = parse(argv)
    prog = build_parser().prog
    torch.set_num_threads(args.threads)
    spec = run_spec(args, config, reward_range)
    lock = FolderLock(args.out, "run.lock")
    stop: list[int] = []
    loggers: list = []
    try:
        check_folder(args.out, spec)
        lock.acquire()
        for name in ("metrics.json", "summary.md"):  # a run started again shows no earlier end meanwhile
            (args.out / name).unlink(missing_ok=True)
        if (args.out / "logs").exists():  # started anew: its logs are rewritten, never appended to
            shutil.rmtree(args.out / "logs")
        write_json(args.out / "run.json", spec, what="run file")
        factory = functools.partial(make_gym_pomdp_env, env_id=args.env_id, hide=args.hide, max_steps=config.max_steps,
                                    reward_range=reward_range, seeds=args.seeds)
        learners = BatchedLearners(args.seeds, config, env_factory=factory)
        loggers = [make_logger(args.logger, args.out / "logs", f"seed{s}") for s in args.seeds]
        restore = catch_stop_signals(stop.append)
        start = time.perf_counter()
        try:
            record = train(learners, loggers, args.max_trials, not args.no_progress, stop)
        finally:
            restore()
        if stop:
            print(f"{prog}: stopped by signal {stop[0]} after {len(record['returns'][0])} of {args.max_trials} trials "
                  f"(this recipe keeps no checkpoint: the same command runs it again from the start; no outputs "
                  f"written)", file=sys.stderr)
            return 128 + stop[0]
        metrics = metrics_of(args, config, reward_range, learners, record, time.perf_counter() - start)
    except (FolderInUse, RunMismatch, ValueError) as err:
        print(f"{prog}: error: {str(err).strip().splitlines()[0]}", file=sys.stderr)
        return 2
    except MemoryError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted at once (no outputs written): run the same command again", file=sys.stderr)
        return 130
    finally:
        for lg in loggers:
            close_logger(lg)
        lock.release()
    write_json(args.out / "metrics.json", metrics, what="metrics")
    write_summary(metrics, args.out / "summary.md")
    print((args.out / "summary.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
