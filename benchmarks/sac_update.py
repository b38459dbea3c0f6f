"""Where recurrent SAC's time goes: one update and one collected step, per core and head size, on one thread.

Builds the recipe's agent (``SACAgent`` of ``ctrnn_torchrl/recipes/sac_pomdp.py``: its networks,
loss, optimisers and replay; ``sample``, ``step``) on the swing-up, fills the replay
with random trials, then times ``--updates`` updates (sampling included) and a
trial of collection per configuration, and prints each one's milliseconds, the
steps per second it gives at ``--utd`` updates per step, and its ratio to the
first configuration, measured in the same run::

    python benchmarks/sac_update.py                       # ctrnn, gru, lstm, mlp at the recipe's 256-unit heads
    python benchmarks/sac_update.py --configs ctrnn:256 ctrnn:128 ctrnn:64 --utd 1 0.5

A ``--config NAME FLAGS`` is any ``ctrnn-sac`` command line (quoted; its own
``--utd`` and ``--num-envs`` count): its row adds the steps per second at its own
update-to-data ratio, so a chosen setting is priced beside today's in one run::

    python benchmarks/sac_update.py --config today "--core ctrnn" \
        --config fast "--core ctrnn --head 64 --num-envs 4 --frames-per-batch 480 --utd 0.25"
"""
from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl.collectors import Collector  # noqa: E402

from ctrnn_torchrl.agents import plan  # noqa: E402
from ctrnn_torchrl.recipes import sac_pomdp as sac  # noqa: E402


def measure(argv: list[str], updates: int) -> dict:
    """Milliseconds per update (sampling included) and per collected step of one ``ctrnn-sac`` command line."""
    p = plan(sac.SACAgent, ["--env", "swingup", *argv, "--out", "/tmp/ctrnn-torchrl-never"])
    if len(p.cores) != 1:
        raise SystemExit(f"a configuration names one core, not {p.cores}: {' '.join(argv)}")
    kind = p.cores[0]
    torch.manual_seed(0)
    agent = sac.SACAgent(p.config, p.task, kind, p.settings[kind], p.units[kind], 0, torch.device("cpu"))
    buffer = agent.buffer
    fpb = agent.frames_per_batch
    collector = Collector(agent.collector.env, agent.policy, frames_per_batch=fpb, total_frames=10 * fpb)
    t0, steps = time.perf_counter(), 0
    for i, batch in enumerate(collector):
        if i == 1:  # the first trial builds the collector: time the other nine
            t0, steps = time.perf_counter(), 0
        buffer.extend(batch.reshape(-1))
        steps += batch.numel()
    collect_ms = 1e3 * (time.perf_counter() - t0) / steps
    collector.shutdown()
    for _ in range(3):  # warm-up
        agent.step(agent.sample())
    t0 = time.perf_counter()
    for _ in range(updates):
        agent.step(agent.sample())
    return {"update_ms": 1e3 * (time.perf_counter() - t0) / updates, "collect_ms": collect_ms, "utd": p.config.utd}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["ctrnn:256", "gru:256", "lstm:256", "mlp:256"],
                   help="CORE:HEAD_UNITS each (default: the four kinds at the recipe's 256)")
    p.add_argument("--updates", type=int, default=30, help="timed updates per configuration (default 30)")
    p.add_argument("--utd", type=float, nargs="+", default=[1.0], help="updates per step to price (default 1)")
    p.add_argument("--config", nargs=2, action="append", default=[], metavar=("NAME", "FLAGS"),
                   help="a named ctrnn-sac command line, quoted (repeatable; replaces --configs)")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more ctrnn-sac flags, e.g. --slices 2 --slice-len 120")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    configs = args.config or [  # CORE:HEAD as the command line it stands for (the MLP fully observed)
        (c, f"--core {kind} --head {head or 256}" + (" --full-observation" if kind == "mlp" else ""))
        for c in args.configs for kind, _, head in [c.partition(":")]]
    rows = [(name, measure([*shlex.split(flags), *args.extra], args.updates)) for name, flags in configs]
    base = rows[0][1]["update_ms"]
    print("| config | update ms | collect ms/step | steps/s at its utd | "
          + " | ".join(f"at utd {u:g}" for u in args.utd) + f" | update time / {rows[0][0]}'s |")
    print("|---|---|---|---|" + "---|" * len(args.utd) + "---|")
    for name, m in rows:
        rate = lambda u: f"{1e3 / (u * m['update_ms'] + m['collect_ms']):.0f}"  # noqa: E731
        print(f"| {name} | {m['update_ms']:.1f} | {m['collect_ms']:.2f} | {rate(m['utd'])} ({m['utd']:g}) | "
              + " | ".join(rate(u) for u in args.utd) + f" | {m['update_ms'] / base:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
