"""Where memory matters: PPO with each core on a suite of partially observable tasks, scored as the field reports.

Cores x tasks x seeds, each run a ``ctrnn-ppo`` run on the agents' harness
(resumable: run the same command again to go on where it stopped), the cores
at one parameter budget (the recurrent ones at a GRU's of ``--units`` units;
the MLP, the memoryless floor, at ``--units``). A task's score is its final
noise-free return normalised between a random policy's (0) and the same agent
fully observed, run here with the same frames and seeds (1: the MLP on the full,
noise-free observation); over the suite, the interquartile mean with a 95%
stratified-bootstrap interval and performance profiles (rliable: the extra
``suite``)::

    python benchmarks/pomdp_suite.py --quick --out runs/suite_quick        # a subset, minutes
    python benchmarks/pomdp_suite.py --seeds 0-4 --out runs/suite          # every task, 5 seeds
    python benchmarks/pomdp_suite.py --report runs/suite                    # the table and figures again

It writes ``OUT/<task>/<core>/seed<N>/`` per run, ``OUT/<task>/reference/...``,
``OUT/suite.json`` (every score), ``OUT/suite.md`` (the tables), and
``OUT/profiles.png``, ``OUT/tasks.png``.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from ctrnn_torchrl.agents import plan  # noqa: E402
from ctrnn_torchrl.analysis.aggregate import aggregate, normalise, plot_profiles, plot_task_bars  # noqa: E402
from ctrnn_torchrl.lifecycle import read_json, write_json  # noqa: E402
from ctrnn_torchrl.lifecycle.cli import parse_seeds  # noqa: E402
from ctrnn_torchrl.modules.cores import core_names, core_parameters, get_core, make_core, units_for_budget  # noqa: E402
from ctrnn_torchrl.recipes.ppo_pomdp import PPOAgent  # noqa: E402

#: The suite: name -> the ctrnn-ppo flags of the task (the reference: the same, fully observed and noise-free).
TASKS = {
    "pendulum": ["--env-id", "Pendulum-v1"],                       # theta_dot hidden
    "cartpole": ["--env-id", "CartPole-v1"],                       # both velocities hidden
    "mountaincar": ["--env-id", "MountainCarContinuous-v0"],       # the velocity hidden
    "acrobot": ["--env-id", "Acrobot-v1"],                         # both angular velocities hidden
    "lunarlander": ["--env-id", "LunarLanderContinuous-v3"],       # the x, y and angular velocities hidden
    "pendulum-noisy": ["--env-id", "Pendulum-v1", "--obs-noise", "0.1"],
    "cartpole-noisy": ["--env-id", "CartPole-v1", "--obs-noise", "0.1"],
    "cue10": ["--env", "cue10"],                                   # a cue held 10 steps
    "cue50": ["--env", "cue50"],                                   # a cue held 50 steps
    "frozenlake": ["--env-id", "FrozenLake-v1"],                   # Discrete(16), one-hot
    "blackjack": ["--env-id", "Blackjack-v1"],                     # Tuple(Discrete...), flattened
    "swingup": ["--env", "swingup"],                               # the paper's task, the angle alone
}
#: The quick subset: a velocity task, a noisy one, a long-memory one.
QUICK = {"tasks": ["cartpole", "pendulum-noisy", "cue10"], "seeds": "0-1", "frames": 30_000}
#: The cores, in the table's order.
CORES = ("ctrnn", "gru", "lstm", "cfc", "mlp")


def reference_flags(flags: list[str]) -> list[str]:
    """The task's flags fully observed and noise-free."""
    out, skip = [], False
    for i, f in enumerate(flags):
        if skip:
            skip = False
            continue
        if f == "--obs-noise":
            skip = True
            continue
        out.append(f)
    return out + ["--full-observation"]


def units(core: str, task_flags: list[str], budget_units: int) -> int:
    """The core's units at the GRU's parameters at ``budget_units`` on the task's observation (the MLP: the units)."""
    if not get_core(core).recurrent:
        return budget_units
    p = plan(PPOAgent, [*task_flags, "--core", core, "--out", "/tmp/ctrnn-torchrl-never"])
    size = p.task.make_env(1, 0).observation_spec_unbatched["observation"].shape[-1]
    target = core_parameters([make_core("gru", size, budget_units, prefix="b")])
    return units_for_budget(core, size, target)  # (a core's parameters do not depend on its settings' values)


def run_cell(folder: Path, flags: list[str], core: str, seeds: list[int], frames: int, hidden: int,
             extra: list[str]) -> list[dict]:
    """Every seed of one core on one task, in ``folder/<core>/seed<N>`` (resumed where a run stopped); their metrics."""
    argv = [*flags, "--core", core, "--seeds", ",".join(map(str, seeds)), "--frames", str(frames), "--hidden",
            str(hidden), "--out", str(folder), "--no-progress", *extra]
    p = plan(PPOAgent, argv)
    return [run.execute() for run in p.runs()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/suite"))
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    p.add_argument("--cores", nargs="+", default=[c for c in CORES if c in core_names()])
    p.add_argument("--seeds", default="0-4", help="e.g. 0-4 (tuning seeds and fresh ones apart: pick them here)")
    p.add_argument("--frames", type=int, default=100_000)
    p.add_argument("--units", type=int, default=64, help="the budget: a GRU's parameters at this many units")
    p.add_argument("--quick", action="store_true", help=f"the subset {QUICK}")
    p.add_argument("--report", action="store_true", help="only the table and figures of what OUT holds")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more ctrnn-ppo flags for every run")
    args = p.parse_args(argv)
    if args.quick:
        args.tasks, args.seeds, args.frames = QUICK["tasks"], QUICK["seeds"], QUICK["frames"]
    seeds = parse_seeds(args.seeds)
    torch.set_num_threads(1)
    out = args.out
    table = out / "suite.json"
    record = read_json(table, what="suite record") if table.exists() else {"runs": {}, "random": {}}
    t0 = time.perf_counter()
    for task in args.tasks:
        flags = TASKS[task]
        if task not in record["random"] and not args.report:
            task_plan = plan(PPOAgent, [*flags, "--out", "/tmp/ctrnn-torchrl-never"])
            record["random"][task] = statistics.fmean(task_plan.task.random_returns(task_plan.config.eval_episodes))
        cells = [("reference", reference_flags(flags), "mlp")] + [(c, flags, c) for c in args.cores]
        for label, cell_flags, core in cells:
            if args.report:
                continue
            hidden = units(core, flags, args.units)
            folder = out / task / "reference" if label == "reference" else out / task
            for m in run_cell(folder, cell_flags, core, seeds, args.frames, hidden, args.extra):
                record["runs"][f"{task}/{label}/{m['seed']}"] = {
                    "task": task, "core": label, "seed": m["seed"], "units": hidden, "frames": m["frames"],
                    "return": m["final_eval_return"], "diverged": m["diverged"], "s_per_1k_steps": m["s_per_1k_steps"],
                    "core_parameters": m["core_parameters"]}
                write_json(table, record, what="suite record")
            print(f"{task}: {label} done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    print(report(out, record, args.tasks, args.cores, args.reps))
    return 0


def scores_of(record: dict, tasks: list[str], cores: list[str]) -> tuple[dict, dict]:
    """``({core: [runs, tasks]}, {task: {core: [scores]}})``: the normalised scores (runs: the seeds all have)."""
    per_task: dict = {}
    for task in tasks:
        runs = [r for r in record["runs"].values() if r["task"] == task]
        ref = [r["return"] for r in runs if r["core"] == "reference" and r["return"] is not None]
        if not ref or task not in record["random"]:
            continue
        reference, random = statistics.fmean(ref), record["random"][task]
        per_task[task] = {c: normalise([r["return"] if r["return"] is not None else random for r in runs
                                        if r["core"] == c], random, reference).tolist() for c in cores}
    import numpy as np

    shared = [t for t in per_task if all(per_task[t][c] for c in cores)]
    n = min((len(per_task[t][c]) for t in shared for c in cores), default=0)
    matrix = {c: np.array([[per_task[t][c][i] for t in shared] for i in range(n)]) for c in cores}
    return matrix, per_task


def report(out: Path, record: dict, tasks: list[str], cores: list[str], reps: int) -> str:
    """``OUT/suite.md`` and the figures; returns the table."""
    matrix, per_task = scores_of(record, tasks, cores)
    lines = ["# PPO with each core on the POMDP suite", "",
             "Normalised final noise-free return (0: uniformly random actions, 1: the MLP on the full, noise-free "
             "observation, same frames and seeds); mean over seeds (min-max).", "",
             "| task | " + " | ".join(cores) + " |", "|---|" + "---|" * len(cores)]
    for task, by_core in per_task.items():
        cells = [f"{statistics.fmean(v):.2f} ({min(v):.2f}-{max(v):.2f})" if v else "-" for v in
                 (by_core[c] for c in cores)]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    if matrix and next(iter(matrix.values())).size:
        agg = aggregate(matrix, reps=reps)
        lines += ["", f"Over {next(iter(matrix.values())).shape[1]} tasks x {next(iter(matrix.values())).shape[0]} "
                  f"seeds: IQM [95% stratified-bootstrap interval], median, mean.", "",
                  "| core | IQM | interval | median | mean |", "|---|---|---|---|---|"]
        for core, a in agg.items():
            lines.append(f"| {core} | {a['iqm']:.3f} | [{a['low']:.3f}, {a['high']:.3f}] | {a['median']:.3f} | "
                         f"{a['mean']:.3f} |")
        plot_profiles(matrix, out / "profiles.png", reps=reps)
    plot_task_bars(per_task, out / "tasks.png")
    speed = {}
    for r in record["runs"].values():
        speed.setdefault(r["task"], {}).setdefault(r["core"], []).append(r["s_per_1k_steps"])
    lines += ["", "Seconds per 1k steps (collection and training, mean over seeds):", "",
              "| task | " + " | ".join(cores) + " |", "|---|" + "---|" * len(cores)]
    for task in per_task:
        lines.append(f"| {task} | " + " | ".join(f"{statistics.fmean(speed[task][c]):.2f}" if speed[task].get(c) else "-"
                                               for c in cores) + " |")
    text = "\n".join(lines) + "\n"
    (out / "suite.md").write_text(text)
    return text


if __name__ == "__main__":
    raise SystemExit(main())
