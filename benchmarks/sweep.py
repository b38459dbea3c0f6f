"""A sweep on Ray Tune against the same work as swing-up recipe processes side by side, measured in one run.

    python benchmarks/sweep.py [--seeds 0-7] [--sweep phi=20,50] [--max-trials 1600] [--rounds 2] [--out runs/bench_sweep]

The same learners are trained twice, from the command line as a user would:
``recipes/sweep.py`` (a local Ray with one CPU per setting: one Tune trial per
setting, its seeds as one batch) and one ``recipes/pendulum_swingup.py``
process per setting, all started at once, each process started in its own
session as from its own terminal. Each wall time runs from the start
of the processes to their end (for the sweep: Ray's start and stop included)
and both write every output (figures, policies, summary; no GIFs). The two
alternate (sweep, processes, then processes, sweep, ...: ``--rounds``) so that a
machine whose load drifts charges both alike; the ratio is of the total times.
Target (issue 15): the sweep costs <= 1.1x the processes' wall time. The CPU
seconds (every process of each side, Ray's daemons and workers included, polled
from /proc) are printed too: on a machine shared with other work the kernel's
split of the cores can move the wall times either way, the CPU seconds show
what Ray itself costs. The learners' metrics must come out identical (every
learner computes what it would alone).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _launch(args: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    # each in its own session, as if started from its own terminal (Linux schedules sessions as groups)
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def _wait(procs: list[subprocess.Popen], logs: list[Path]) -> None:
    for proc, log in zip(procs, logs):
        if proc.wait():
            raise SystemExit(f"{proc.args} exited {proc.returncode}; see {log}")


class TreeCPU(threading.Thread):
    """CPU seconds (user + system) of some processes and all their descendants, polled from ``/proc`` (Linux).

    Ray's daemons and workers are the driver's descendants but not waited for by it, so
    ``RUSAGE_CHILDREN`` misses them; a process is followed once seen, even when orphaned.
    A process's last ``interval`` before it exits is not counted (either side alike).
    """

    def __init__(self, roots: list[int], interval: float = 0.2) -> None:
        super().__init__(daemon=True)
        self.roots, self.interval = set(roots), interval
        self.cpu: dict[tuple[int, int], int] = {}  # (pid, start time) -> clock ticks
        self.done = threading.Event()

    def poll(self) -> None:
        stats = {}
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    fields = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()
                except OSError:
                    continue
                stats[int(entry)] = (int(fields[1]), int(fields[11]) + int(fields[12]), int(fields[19]))
        members = set(self.roots) | {pid for pid, _ in self.cpu}
        children: dict[int, list[int]] = {}
        for pid, (ppid, _, _) in stats.items():
            children.setdefault(ppid, []).append(pid)
        todo = list(members)
        while todo:
            for child in children.get(todo.pop(), []):
                if child not in members:
                    members.add(child)
                    todo.append(child)
        for pid in members & stats.keys():
            self.cpu[(pid, stats[pid][2])] = stats[pid][1]

    def run(self) -> None:
        while not self.done.wait(self.interval):
            self.poll()

    def stop(self) -> float:
        self.poll()
        self.done.set()
        return sum(self.cpu.values()) / os.sysconf("SC_CLK_TCK")


def _measure(procs: list[subprocess.Popen], logs: list[Path]) -> tuple[float, float]:
    """Waits for the processes: (wall s from now, CPU s of them and their descendants)."""
    t0 = time.perf_counter()
    tree = TreeCPU([p.pid for p in procs])
    tree.start()
    _wait(procs, logs)
    return time.perf_counter() - t0, tree.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0-7")
    parser.add_argument("--sweep", default="phi=20,50", help="one per-learner setting NAME=V1,V2,...: one process each")
    parser.add_argument("--max-trials", type=int, default=1600, help="trials per learner (default 1600: 100 updates)")
    parser.add_argument("--rounds", type=int, default=2, help="measurements of each, alternating (default 2)")
    parser.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_sweep")
    args = parser.parse_args()
    name, _, values = args.sweep.partition("=")
    values = values.split(",")
    common = ["--seeds", args.seeds, "--max-trials", str(args.max_trials), "--no-gif",
              *(["--set", *args.set] if args.set else [])]
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)

    def sweep() -> tuple[float, float]:
        """One Tune trial per setting on a local Ray of one CPU per setting: (wall s, CPU s)."""
        shutil.rmtree(args.out / "sweep", ignore_errors=True)
        log = args.out / "sweep.log"
        return _measure([_launch([str(ROOT / "recipes" / "sweep.py"), *common, "--sweep", args.sweep, "--num-cpus",
                                  str(len(values)), "--out", str(args.out / "sweep")], log)], [log])

    def alone() -> tuple[float, float]:
        """The same work as one swing-up recipe process per setting, side by side: (wall s, CPU s)."""
        logs = [args.out / f"alone_{v}.log" for v in values]
        for v in values:
            shutil.rmtree(args.out / f"alone_{v}", ignore_errors=True)
        return _measure([_launch([str(ROOT / "recipes" / "pendulum_swingup.py"), *common, "--sweep", f"{name}={v}",
                                  "--out", str(args.out / f"alone_{v}")], log) for v, log in zip(values, logs)], logs)

    times = {"sweep": [], "alone": []}
    for r in range(args.rounds):
        for kind in (("sweep", "alone") if r % 2 == 0 else ("alone", "sweep")):
            times[kind].append(sweep() if kind == "sweep" else alone())
            wall, cpu = times[kind][-1]
            print(f"round {r + 1}: {kind:5s} {wall:7.1f} s wall, {cpu:7.1f} CPU s", flush=True)
    sweep_s, alone_s = (sum(w for w, _ in times[k]) for k in ("sweep", "alone"))
    sweep_cpu, alone_cpu = (sum(c for _, c in times[k]) for k in ("sweep", "alone"))

    same = True
    learners = 0
    for v in values:
        for folder in sorted((args.out / f"alone_{v}").glob("seed*")):
            a = json.loads((folder / "metrics.json").read_text())
            matches = list((args.out / "sweep" / "tune").glob(f"*/{folder.name}/metrics.json"))
            b = json.loads(matches[0].read_text()) if len(matches) == 1 else {}
            same &= all(a[k] == b.get(k) for k in ("returns", "stored", "eval_returns", "best_return"))
            learners += 1
    print(f"{len(values)} settings x {args.seeds} seeds ({learners} learners), {args.max_trials} trials each")
    each = lambda ts: " + ".join(f"{w:.1f}" for w, _ in ts)  # noqa: E731
    print(f"Ray Tune sweep (recipes/sweep.py, {len(values)} CPUs): {sweep_s:7.1f} s wall ({each(times['sweep'])}), "
          f"{sweep_cpu:.1f} CPU s")
    print(f"{len(values)} swing-up recipe processes side by side: {alone_s:7.1f} s wall ({each(times['alone'])}), "
          f"{alone_cpu:.1f} CPU s")
    print(f"ratio sweep / processes: {sweep_s / alone_s:.3f} wall (target <= 1.1), {sweep_cpu / alone_cpu:.3f} CPU")
    print(f"learners identical: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
