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

    python benchmarks/pomdp_suite.py --quick --out runs/suite_quick        # a subset: ~15 min on two cores
    python benchmarks/pomdp_suite.py --seeds 0-4 --out runs/suite          # every task, 5 seeds
    python benchmarks/pomdp_suite.py --seeds 0-4 --jobs 2 --out runs/suite  # two cells at once (two cores)
    python benchmarks/pomdp_suite.py --report --out runs/suite              # the table and figures again

Each cell (a task and a core, its seeds one after another) is a ``ctrnn-ppo``
process of its own, ``--jobs`` of them at once, its lines prefixed with the
cell. One suite at a time runs in ``OUT`` (``OUT/suite.lock``); a Ctrl-C or
SIGTERM reaches each running cell once: every run under way checkpoints, and
the same command goes on from there. It writes ``OUT/<task>/<core>/seed<N>/``
per run, ``OUT/<task>/reference/...``, ``OUT/suite.json`` (every score),
``OUT/suite.md`` (the tables), and ``OUT/profiles.png``, ``OUT/tasks.png``.
"""
from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from ctrnn_torchrl.agents import plan  # noqa: E402
from ctrnn_torchrl.analysis.aggregate import (  # noqa: E402
    aggregate, normalise, plot_profiles, plot_task_bars, require_rliable)
from ctrnn_torchrl.lifecycle import FolderInUse, FolderLock, catch_stop_signals, read_json, write_json  # noqa: E402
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
#: The quick subset: a velocity task, a noisy one, a long-memory one; the four built-in cores (not ncps' CfC, whose
#: cell runs step by step in Python at 3-10x the others' time), two cells at once where two cores are.
QUICK = {"tasks": ["cartpole", "pendulum-noisy", "cue10"], "seeds": "0-1", "frames": 30_000,
         "cores": ["ctrnn", "gru", "lstm", "mlp"], "jobs": min(2, os.cpu_count() or 1)}
#: The cores, in the table's order.
CORES = ("ctrnn", "gru", "lstm", "cfc", "mlp")
#: Without --quick: every task, every core installed, 5 seeds, each task's budget of 100k frames, one cell at a time.
DEFAULTS = {"tasks": list(TASKS), "cores": None, "seeds": "0-4", "frames": 100_000, "jobs": 1}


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


ROOT = Path(__file__).resolve().parents[1]


def cell_argv(folder: Path, flags: list[str], core: str, seeds: list[int], frames: int, hidden: int,
              extra: list[str]) -> list[str]:
    """The ``ctrnn-ppo`` flags of one cell: every seed of one core on one task, in ``folder/<core>/seed<N>``."""
    return [*flags, "--core", core, "--seeds", ",".join(map(str, seeds)), "--frames", str(frames), "--hidden",
            str(hidden), "--out", str(folder), "--no-progress", *extra]


class Cells:
    """Runs cells as ``ctrnn-ppo`` processes, ``jobs`` at once; a stop signal is passed on to each once."""

    def __init__(self, jobs: int) -> None:
        self.jobs, self.running, self.stopped, self.failed = jobs, {}, None, None
        self.env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))

    def start(self, name: str, argv: list[str], done) -> None:
        """Starts a cell (waiting for a free slot first); ``done()`` is called in this thread once it ends well."""
        while len(self.running) >= self.jobs:
            self._reap()
        if self.stopped is not None or self.failed is not None:
            return
        proc = subprocess.Popen([sys.executable, str(ROOT / "recipes" / "ppo_pomdp.py"), *argv], env=self.env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                start_new_session=True)  # a Ctrl-C at the terminal reaches it once, from here
        reader = threading.Thread(target=self._relay, args=(name, proc.stdout), daemon=True)
        reader.start()
        self.running[proc] = (name, done, reader)
        if self.stopped is not None:  # a signal between the start and this line
            proc.send_signal(self.stopped)

    def wait(self) -> None:
        while self.running:
            self._reap()

    def stop(self, signum: int) -> None:
        self.stopped = signum
        for proc in self.running:
            proc.send_signal(signum)

    @staticmethod
    def _relay(name: str, stream) -> None:
        for line in stream:
            print(f"[{name}] {line}", end="", flush=True)

    def _reap(self) -> None:
        time.sleep(0.2)
        for proc in [p for p in self.running if p.poll() is not None]:
            name, done, reader = self.running.pop(proc)
            reader.join()
            if proc.returncode == 0:
                done()
            elif self.stopped is None and self.failed is None:
                self.failed = (name, proc.returncode)
                for other in self.running:  # one refused or failed cell ends the suite: the others checkpoint
                    other.send_signal(signal.SIGTERM)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The suite's flags, ``--quick``'s subset (or the defaults) filling in whatever is not given."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/suite"))
    p.add_argument("--tasks", nargs="+", choices=list(TASKS), help="default: every task")
    p.add_argument("--cores", nargs="+", help="default: every core installed (ctrnn gru lstm cfc mlp)")
    p.add_argument("--seeds", help="default 0-4 (tuning seeds and fresh ones apart: pick them here)")
    p.add_argument("--frames", type=int, help="per run (default 100000)")
    p.add_argument("--units", type=int, default=64, help="the budget: a GRU's parameters at this many units")
    p.add_argument("--quick", action="store_true", help=f"the subset {QUICK} (a flag given as well wins)")
    p.add_argument("--report", action="store_true", help="only the table and figures of what OUT holds")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--jobs", type=int, help="cells run at once, one process each (default 1; --quick: 2)")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more ctrnn-ppo flags for every run")
    args = p.parse_args(argv)
    for name, value in (QUICK if args.quick else DEFAULTS).items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.cores is None:
        args.cores = [c for c in CORES if c in core_names()]
    if args.jobs < 1:
        p.error(f"--jobs: {args.jobs} must be at least 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    seeds = parse_seeds(args.seeds)
    try:  # the report's aggregation: checked before any cell runs, not after hours of them
        require_rliable()
    except ImportError as err:
        print(f"pomdp_suite: error: {err}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    out = args.out
    lock = FolderLock(out, "suite.lock")
    try:
        lock.acquire()
    except FolderInUse as err:
        print(f"pomdp_suite: error: {err}", file=sys.stderr)
        return 2
    try:
        return _suite(args, seeds, out)
    except KeyboardInterrupt:  # a second Ctrl-C: out now; each cell still checkpoints on its first
        print("pomdp_suite: interrupted at once: the cells under way checkpoint and stop", file=sys.stderr)
        return 128 + signal.SIGINT
    finally:
        lock.release()


def _suite(args, seeds: list[int], out: Path) -> int:
    table = out / "suite.json"
    record = read_json(table, what="suite record") if table.exists() else {"runs": {}, "random": {}}
    t0 = time.perf_counter()
    todo = []  # every cell, its flags checked before any starts (a bad --extra: one argparse line, exit 2)
    for task in args.tasks if not args.report else []:
        flags = TASKS[task]
        if task not in record["random"]:
            task_plan = plan(PPOAgent, [*flags, "--out", "/tmp/ctrnn-torchrl-never"])
            record["random"][task] = statistics.fmean(task_plan.task.random_returns(task_plan.config.eval_episodes))
            write_json(table, record, what="suite record")
        for label, cell_flags, core in [("reference", reference_flags(flags), "mlp")] + [(c, flags, c)
                                                                                         for c in args.cores]:
            hidden = units(core, flags, args.units)
            folder = out / task / "reference" if label == "reference" else out / task
            argv = cell_argv(folder, cell_flags, core, seeds, args.frames, hidden, args.extra)
            plan(PPOAgent, argv)
            todo.append((task, label, core, folder, hidden, argv))

    def recorder(task: str, label: str, core: str, folder: Path, hidden: int):
        def done() -> None:
            for seed in seeds:
                m = read_json(folder / core / f"seed{seed}" / "metrics.json", what="metrics")
                record["runs"][f"{task}/{label}/{seed}"] = {
                    "task": task, "core": label, "seed": seed, "units": hidden, "frames": m["frames"],
                    "return": m["final_eval_return"], "diverged": m["diverged"],
                    "s_per_1k_steps": m["s_per_1k_steps"], "core_parameters": m["core_parameters"]}
            write_json(table, record, what="suite record")
            print(f"{task}: {label} done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
        return done

    cells = Cells(args.jobs)
    restore = catch_stop_signals(cells.stop)
    try:
        for task, label, core, folder, hidden, argv in todo:
            cells.start(f"{task}/{label}", argv, recorder(task, label, core, folder, hidden))
        cells.wait()
    finally:
        restore()
    if cells.stopped is not None:
        print(f"pomdp_suite: stopped (signal {cells.stopped}): every run under way checkpointed; the same command "
              f"goes on", file=sys.stderr)
        return 128 + cells.stopped
    if cells.failed is not None:
        name, code = cells.failed
        print(f"pomdp_suite: error: the cell {name} ended with exit status {code} (its lines above say why)",
              file=sys.stderr)
        return code if code > 0 else 1
    if todo:
        print(f"pomdp_suite: {len(todo)} cells of {len(seeds)} seeds in {time.perf_counter() - t0:.0f} s of wall, "
              f"{args.jobs} at a time", file=sys.stderr, flush=True)
    print(report(out, record, args.tasks, args.cores, args.reps))
    return 0


def scores_of(record: dict, tasks: list[str], cores: list[str]) -> tuple[dict, dict, dict]:
    """``({core: [runs, tasks]}, {task: {core: [scores]}}, {task: (reference, random)})``: the normalised scores
    (runs: the seeds all have), and the tasks left unscored, their reference at or below the random policy."""
    per_task: dict = {}
    unscored: dict = {}
    for task in tasks:
        runs = [r for r in record["runs"].values() if r["task"] == task]
        ref = [r["return"] for r in runs if r["core"] == "reference" and r["return"] is not None]
        if not ref or task not in record["random"]:
            continue
        reference, random = statistics.fmean(ref), record["random"][task]
        if reference <= random:  # no scale to score on: said in the report, the task left out
            unscored[task] = (reference, random)
            continue
        per_task[task] = {c: normalise([r["return"] if r["return"] is not None else random for r in runs
                                        if r["core"] == c], random, reference).tolist() for c in cores}
    import numpy as np

    shared = [t for t in per_task if all(per_task[t][c] for c in cores)]
    n = min((len(per_task[t][c]) for t in shared for c in cores), default=0)
    matrix = {c: np.array([[per_task[t][c][i] for t in shared] for i in range(n)]) for c in cores}
    return matrix, per_task, unscored


def report(out: Path, record: dict, tasks: list[str], cores: list[str], reps: int) -> str:
    """``OUT/suite.md`` and the figures; returns the table."""
    matrix, per_task, unscored = scores_of(record, tasks, cores)
    lines = ["# PPO with each core on the POMDP suite", "",
             "Normalised final noise-free return (0: uniformly random actions, 1: the MLP on the full, noise-free "
             "observation, same frames and seeds); mean over seeds (min-max).", "",
             "| task | " + " | ".join(cores) + " |", "|---|" + "---|" * len(cores)]
    for task, by_core in per_task.items():
        cells = [f"{statistics.fmean(v):.2f} ({min(v):.2f}-{max(v):.2f})" if v else "-" for v in
                 (by_core[c] for c in cores)]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    for task in unscored:
        lines.append(f"| {task} | " + " | ".join("-" for _ in cores) + " |")
    if unscored:
        lines += ["", "Not scored (the reference at or below the random policy: no scale): " + ", ".join(
            f"{task} (reference {ref:.3g}, random {rnd:.3g})" for task, (ref, rnd) in unscored.items()) + "."]
    partial = {t: [c for c in cores if not by_core[c]] for t, by_core in per_task.items() if not all(by_core.values())}
    if partial:
        lines += ["", "Left out of the aggregate (a core without runs there): " + ", ".join(
            f"{task} ({', '.join(missing)})" for task, missing in partial.items()) + "."]
    if matrix and next(iter(matrix.values())).size:
        agg = aggregate(matrix, reps=reps)
        lines += ["", f"Over {next(iter(matrix.values())).shape[1]} tasks x {next(iter(matrix.values())).shape[0]} "
                  f"seeds: IQM [95% stratified-bootstrap interval], median, mean.", "",
                  "| core | IQM | interval | median | mean |", "|---|---|---|---|---|"]
        for core, a in agg.items():
            lines.append(f"| {core} | {a['iqm']:.3f} | [{a['low']:.3f}, {a['high']:.3f}] | {a['median']:.3f} | "
                         f"{a['mean']:.3f} |")
        plot_profiles(matrix, out / "profiles.png", reps=reps)
    if per_task:
        plot_task_bars(per_task, out / "tasks.png")
    speed = {}
    for r in record["runs"].values():
        speed.setdefault(r["task"], {}).setdefault(r["core"], []).append(r["s_per_1k_steps"])
    lines += ["", "Seconds per 1k steps (collection and training, mean over seeds):", "",
              "| task | " + " | ".join(cores) + " |", "|---|" + "---|" * len(cores)]
    for task in [*per_task, *unscored]:
        lines.append(f"| {task} | " + " | ".join(f"{statistics.fmean(speed[task][c]):.2f}" if speed[task].get(c) else "-"
                                               for c in cores) + " |")
    text = "\n".join(lines) + "\n"
    (out / "suite.md").write_text(text)
    return text


if __name__ == "__main__":
    raise SystemExit(main())
