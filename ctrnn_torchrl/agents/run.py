"""One agent run in its folder, with the guarantees of the swing-up learners' run: resumable, refused when changed, alone.

:class:`AgentRun` trains one agent (:class:`~ctrnn_torchrl.agents.Agent`) of
one core with one seed on one task in ``out``::

    out/checkpoint.pt   the whole state at a batch boundary: networks, optimisers, normalisers, the replay
                        buffer, every RNG, the collector's position, the records and the logs
    out/logs/           the TorchRL log (csv, tensorboard, wandb or mlflow)
    out/run.lock        held while a process runs here (one at a time)
    out/policy.pt       the trained controller (``ctrnn_torchrl.load_policy``), at the end
    out/metrics.json    the run's record (strict JSON), written last: a folder with one is finished

Each batch: the agent trains on it -> its loss and weights are checked (a
non-finite one, or a weight beyond :data:`DIVERGENCE_BOUND`, ends the run as
*diverged*: ``metrics.json`` says where and why, no ``policy.pt``) -> the
scalars are logged -> on the swing-up the noise-free balance check (and with
``keep`` the 20 s test) -> at ``evals`` points over the budget the noise-free
evaluation (:mod:`ctrnn_torchrl.analysis.evaluation`) -> a checkpoint every
``checkpoint_every`` seconds, at the end, and on SIGINT / SIGTERM, which end
the run at that boundary (:class:`~ctrnn_torchrl.lifecycle.RunInterrupted`).

The same command resumes a run from its checkpoint: on the swing-up to the
same numbers as a run never interrupted (the env's state is restored with
the collector's); on a Gymnasium task, whose env state cannot be saved, with
new episodes from there (seeded by the frames done), every log row once. A
checkpoint of other settings, another task, core, seed or logger is refused
in one line naming each difference; a finished run is not run again (its
outputs are rewritten from its checkpoint if they are missing).
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import logging
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

import torch

from .._io import save_atomically
from ..analysis.evaluation import summarize_returns
from ..lifecycle import FolderLock, load_file, non_finite, rng_state, set_rng_state, write_json
from ..lifecycle.run import (
    CheckpointError, CheckpointWriteError, RunInterrupted, RunMismatch, catch_stop_signals, check_logger,
    close_logger, differences, logger_state, make_logger,
)
from ..modules.cores import core_parameters, get_core
from ..modules.policy import save_agent_policy
from .base import Agent, AgentConfig, Task

__all__ = ["AgentRun", "DIVERGENCE_BOUND", "RUN_FORMAT"]

#: The ``"format"`` entry of an agent run's checkpoint.
RUN_FORMAT = "ctrnn_torchrl.agent_run/1"
#: A run diverged when a loss or a weight is non-finite, or a weight's magnitude exceeds this
#: (PPO at ``--lr 1e6`` scores exactly -1168.26 at every evaluation, its weights far beyond it).
DIVERGENCE_BOUND = 1e6
#: What a finished run writes (``metrics.json`` last).
OUTPUTS = ("policy.pt", "metrics.json")


def _jsonable(obj):
    return json.loads(json.dumps(obj))


class AgentRun:
    """One run of ``agent_class`` with core ``core`` and ``seed`` on ``task``, in the folder ``out``.

    Args:
        agent_class: an :class:`~ctrnn_torchrl.agents.Agent` subclass.
        config: its config (an instance of ``agent_class.config_class``).
        task: what it trains on.
        core: a registered core's name; ``settings``: its settings; ``units``: its units.
        seed: seeds torch before the agent is built, and the task's envs.
        out: the run's folder.

    Keyword Args:
        logger: a TorchRL logger backend (``csv``, ``tensorboard``, ``wandb``, ``mlflow``).
        checkpoint_every: seconds between checkpoints (also at the end and on SIGINT / SIGTERM).
        progress: a tqdm bar over the frames.
        device: where the networks train (``cpu``; ``cuda`` the TorchRL way: the envs on the CPU).
        say: where progress lines go (default: stderr, above the bar).

    Examples:
        >>> import tempfile
        >>> from ctrnn_torchrl.agents import Task
        >>> from ctrnn_torchrl.recipes.ppo_pomdp import PPOAgent, PPOConfig
        >>> config = PPOConfig(**{**PPOAgent.task_defaults["swingup"], "frames": 1920, "evals": 1, "eval_episodes": 1,
        ...                       "epochs": 1})
        >>> run = AgentRun(PPOAgent, config, Task("swingup"), "gru", {}, 8, 0, tempfile.mkdtemp(), progress=False,
        ...                say=lambda line: None)
        >>> metrics = run.execute()
        >>> metrics["frames"], metrics["first_balance_trials"], (run.out / "policy.pt").exists()
        (1920, None, True)
    """

    def __init__(self, agent_class: type[Agent], config: AgentConfig, task: Task, core: str, settings: dict,
                 units: int, seed: int, out: str | os.PathLike, *, logger: str = "csv",
                 checkpoint_every: float = 60.0, progress: bool = True, device: str | torch.device = "cpu",
                 say: Callable[[str], None] | None = None) -> None:
        check_logger(logger)
        if not checkpoint_every >= 0:
            raise ValueError(f"checkpoint_every must be >= 0 seconds, got {checkpoint_every}.")
        get_core(core)
        self.agent_class, self.config, self.task = agent_class, config, task
        self.core, self.settings, self.units, self.seed = core, dict(settings), int(units), int(seed)
        self.out = Path(out)
        self.logger_type, self.checkpoint_every, self.progress = logger, float(checkpoint_every), progress
        self.device = torch.device(device)
        self.say = say or _stderr
        self.spec = _jsonable({"agent": agent_class.name, "task": dataclasses.asdict(task), "core": core,
                               "settings": self.settings, "units": self.units, "seed": self.seed,
                               "config": dataclasses.asdict(config)})
        self._lock = FolderLock(self.out, "run.lock")
        self._stop: int | None = None
        self.agent: Agent | None = None
        self.logger = None

    @property
    def checkpoint(self) -> Path:
        return self.out / "checkpoint.pt"

    @property
    def label(self) -> str:
        return f"{self.core} seed {self.seed}"

    # ------------------------------------------------------------------ identity
    def check_resumable(self) -> dict | None:
        """The checkpoint this run would resume from (``None``: none), checked against this run; changes nothing.

        Raises :class:`~ctrnn_torchrl.lifecycle.CheckpointError` (unreadable, or loading it would run code)
        or :class:`~ctrnn_torchrl.lifecycle.RunMismatch` (naming each difference).
        """
        if not self.checkpoint.exists():
            return None
        advice = f"move {self.checkpoint} aside (or pick another --out) to start the run anew"
        try:
            state = load_file(self.checkpoint, what="checkpoint", advice=advice)
        except ValueError as err:
            raise CheckpointError(str(err).rstrip(".") + ".") from None
        if not isinstance(state, dict) or state.get("format") != RUN_FORMAT or "spec" not in state:
            found = state.get("format") if isinstance(state, dict) else type(state).__name__
            raise CheckpointError(f"{self.checkpoint}: not an agent run's checkpoint of this version (format "
                                  f"{found!r}, expected {RUN_FORMAT!r}); {advice}.")
        saved, mine = state["spec"].get("agent"), self.spec["agent"]
        if saved != mine:  # another agent's run: its settings are another dataclass's, not a diff of this one's
            raise RunMismatch(f"{self.checkpoint} holds a {saved} run (ctrnn-{saved}), not a {mine} one: give "
                              f"ctrnn-{mine} another --out, or resume it with ctrnn-{saved}.")
        diff = differences(state["spec"], self.spec, top=("task", "core", "settings", "units", "seed"))
        if state.get("logger_type") != self.logger_type:
            diff.append(f"logger: checkpoint {state.get('logger_type')!r}, command {self.logger_type!r}")
        if diff:
            raise RunMismatch(f"{self.checkpoint} holds a run with other settings ({'; '.join(diff)}): start a new "
                              f"--out for other settings, or run the command that made it.")
        return state

    # ------------------------------------------------------------------ the run
    def execute(self) -> dict:
        """Trains (or resumes, or finds finished) the run; returns its ``metrics.json``.

        Raises :class:`~ctrnn_torchrl.lifecycle.FolderInUse` (another process runs here),
        :class:`~ctrnn_torchrl.lifecycle.RunInterrupted` (SIGINT / SIGTERM: checkpointed, no outputs),
        the two errors of :meth:`check_resumable`, and
        :class:`~ctrnn_torchrl.lifecycle.CheckpointWriteError` (a checkpoint not written: the last one is whole).
        A diverged run returns its metrics (``"diverged"``) and writes no ``policy.pt``.
        """
        self._lock.acquire()
        try:
            state = self.check_resumable()
            if state is not None and state.get("finished"):
                return self._write_outputs(state["final"])
            for name in OUTPUTS:  # a run training on shows no earlier end
                (self.out / name).unlink(missing_ok=True)
            return self._train(state)
        finally:
            if self.logger is not None:
                close_logger(self.logger)
                self.logger = None
            self._lock.release()

    def _build(self, state: dict | None) -> tuple[Agent, dict]:
        torch.manual_seed(self.seed)
        agent = self.agent_class(self.config, self.task, self.core, self.settings, self.units, self.seed, self.device)
        self.agent = agent
        logs = self.out / "logs"
        if state is None:
            if logs.exists():  # logs of an earlier run whose checkpoint is gone must not mix in
                shutil.rmtree(logs)
            records = {"frames": 0, "batches": 0, "evals": [], "balances": [], "first_balance": None,
                       "first_balance_wall_s": None, "kept": None, "clock": {"collect": 0.0, "train": 0.0, "eval": 0.0},
                       "wall_s": 0.0}
            self.logger = make_logger(self.logger_type, logs, self.agent_class.name)
            self.logger.log_hparams({k: v if isinstance(v, (bool, int, float, str)) else str(v)
                                     for k, v in {**self.spec["config"], "core": self.core, "seed": self.seed,
                                                  "task": self.task.name}.items()})
            return agent, records
        try:
            agent.load_state_dict(state["agent"])
            self._load_collector(agent, state["collector"], state["records"]["frames"])
        except Exception as err:  # noqa: BLE001
            raise CheckpointError(f"{self.checkpoint}: its agent does not load ({type(err).__name__}: "
                                  f"{str(err).splitlines()[0][:160] if str(err) else ''}); move it aside to start "
                                  f"the run anew.") from None
        self.logger = make_logger(self.logger_type, logs, self.agent_class.name, state.get("logger"))
        set_rng_state(state["rng"])
        return agent, state["records"]

    def _collector_state(self, agent: Agent) -> dict:
        collector = agent.collector
        out = {"collector": collector.state_dict()}
        if self.task.swingup:  # a batched torch env whose whole state can be saved: resumes to the same numbers
            out["carrier"] = collector._carrier.clone()
            out["env"] = collector.env.base_env.state_dict()
        return out

    def _load_collector(self, agent: Agent, saved: dict, frames: int) -> None:
        collector = agent.collector
        collector.load_state_dict(saved["collector"])
        if "carrier" in saved:
            collector.env.base_env.load_state_dict(saved["env"])
            collector._carrier.update(saved["carrier"])
        else:  # a Gymnasium env's state is not saved: new episodes, seeded by the frames done
            collector.env.set_seed(1000 * self.seed + frames)
            collector.reset()

    def _train(self, state: dict | None) -> dict:
        agent, rec = self._build(state)
        if state is not None:
            self.say(f"{self.label}: resuming {self.out} at {rec['frames']} frames")
        start = time.perf_counter() - rec["wall_s"]
        cfg = self.config
        batches = -(-cfg.frames // agent.frames_per_batch)
        eval_at = {max(1, round(batches * k / cfg.evals)) for k in range(1, cfg.evals + 1)}
        self._stop, last_save = None, time.perf_counter()
        restore = catch_stop_signals(lambda signum: setattr(self, "_stop", signum))
        bar, redirect = self._bar(rec["frames"], batches * agent.frames_per_batch)
        clock = rec["clock"]
        try:
            iterator = iter(agent.collector)
            t_collect = time.perf_counter()
            while rec["frames"] < cfg.frames and rec.get("diverged") is None:
                try:
                    batch = next(iterator)
                except StopIteration:
                    break
                t0 = time.perf_counter()
                clock["collect"] += t0 - t_collect
                rec["frames"] += batch.numel()
                rec["batches"] += 1
                frames = rec["frames"]
                scalars = agent.update(batch, frames)
                t1 = time.perf_counter()
                clock["train"] += t1 - t0
                why = self._divergence(agent, scalars)
                if why is not None:
                    rec["diverged"] = {"frames": frames, "cause": why}
                    self.say(f"{self.label}: diverged at {frames} frames ({why}): the run stops here, no policy.pt")
                for key, value in scalars.items():
                    self.logger.log_scalar(key, float(value), step=frames)
                done = batch["next", "done"].squeeze(-1)
                if done.any():
                    self.logger.log_scalar("train_episode_return", batch["next", "episode_reward"][done].mean().item(),
                                           step=frames)
                if why is None:
                    self._checks(agent, rec, frames, start, rec["batches"] in eval_at)
                t_collect = time.perf_counter()
                clock["eval"] += t_collect - t1
                rec["wall_s"] = time.perf_counter() - start
                if bar is not None:
                    bar.update(batch.numel())
                if self._stop is not None or time.perf_counter() - last_save >= self.checkpoint_every:
                    self._save(agent, rec)
                    last_save = time.perf_counter()
                if self._stop is not None:
                    raise RunInterrupted(f"{self.label} stopped at {frames} of {cfg.frames} frames", self._stop)
        finally:
            restore()
            redirect.__exit__(None, None, None)
            if bar is not None:
                bar.close()
            agent.collector.shutdown()
        return self._finish(agent, rec, start)

    def _bar(self, initial: int, total: int):
        if not self.progress:
            return None, contextlib.nullcontext()
        from tqdm import tqdm
        from tqdm.contrib.logging import logging_redirect_tqdm

        redirect = logging_redirect_tqdm(loggers=[logging.getLogger("torchrl")])
        redirect.__enter__()
        return tqdm(initial=initial, total=total, desc=f"{self.agent_class.name} {self.label}", unit="frames",
                    file=sys.stderr), redirect

    def _divergence(self, agent: Agent, scalars: dict) -> str | None:
        bad = [k for k, v in scalars.items() if k.startswith("loss") and not math.isfinite(float(v))]
        if bad:
            return f"{bad[0]} non-finite"
        for i, p in enumerate(agent.parameters()):
            if not bool(torch.isfinite(p).all()):
                return f"weights non-finite (parameter {i})"
            if p.numel() and float(p.detach().abs().max()) > DIVERGENCE_BOUND:
                return f"weights beyond {DIVERGENCE_BOUND:g} (parameter {i}: {float(p.detach().abs().max()):.3g})"
        return None

    def _checks(self, agent: Agent, rec: dict, frames: int, start: float, evaluate: bool) -> None:
        """The swing-up's balance check (and the 20 s test with ``keep``), and an evaluation point."""
        task, cfg = self.task, self.config
        if task.swingup and frames >= agent.learning_starts:
            trial = task.evaluate(agent.policy, primers=agent.primers(), transforms=agent.eval_transforms(),
                                  episodes=1)
            check = {"frames": frames, "return": trial["returns"][0], "balanced": bool(trial["balanced"][0])}
            rec["balances"].append(check)
            self.logger.log_scalar("eval_trial_return", trial["returns"][0], step=frames)
            if check["balanced"] and rec["first_balance"] is None:
                rec["first_balance"], rec["first_balance_wall_s"] = frames, time.perf_counter() - start
                self.say(f"{self.label}: first balance at trial {task.trial(frames)} ({frames} steps, "
                         f"{rec['first_balance_wall_s']:.0f} s)")
            if check["balanced"] and cfg.keep and task.robust(agent.policy, primers=agent.primers(),
                                                               transforms=agent.eval_transforms()):
                rec["kept"] = {"frames": frames, "state": copy.deepcopy(agent.policy.state_dict())}
                check["robust"] = True
        if evaluate:
            returns = task.evaluate(agent.policy, primers=agent.primers(), transforms=agent.eval_transforms(),
                                    episodes=cfg.eval_episodes)["returns"]
            rec["evals"].append(summarize_returns(frames, returns))
            self.logger.log_scalar("eval_return", rec["evals"][-1]["return_mean"], step=frames)
            clock = rec["clock"]
            speed = frames / max(1e-9, clock["collect"] + clock["train"])
            self.say(f"{self.label}: {frames} frames, eval return {rec['evals'][-1]['return_mean']:.1f} "
                     f"± {rec['evals'][-1]['return_std']:.1f} ({speed:.0f} steps/s)")

    # ------------------------------------------------------------------ saving
    def _save(self, agent: Agent, rec: dict, *, final: dict | None = None) -> None:
        state = {"format": RUN_FORMAT, "spec": self.spec, "logger_type": self.logger_type,
                 "logger": logger_state(self.logger), "records": rec, "finished": final is not None}
        if final is None:
            state.update(agent=agent.state_dict(), collector=self._collector_state(agent), rng=rng_state())
        else:
            state["final"] = final
        save_atomically(state, self.checkpoint, what="checkpoint", error=CheckpointWriteError,
                        advice=": free some space (or mend the cause), then run the same command again to resume")

    def _finish(self, agent: Agent, rec: dict, start: float) -> dict:
        """The end: the final 20 s test, the kept policy, the finished checkpoint (without the buffer), the outputs."""
        task, cfg = self.task, self.config
        clock = rec["clock"]
        frames = rec["frames"]
        diverged = rec.get("diverged")
        evals = rec["evals"]
        metrics = {
            "agent": self.agent_class.name, "core": self.core, "seed": self.seed, "task": task.name,
            "hidden": list(task.hide), "frames": frames, "diverged": diverged,
            "full_observation": task.full_observation,
            "final_eval_return": None if diverged or not evals else evals[-1]["return_mean"],
            "final_eval_std": None if diverged or not evals else evals[-1]["return_std"],
            "final_eval_episodes": cfg.eval_episodes, "evals": evals,
            "steps_per_s": frames / max(1e-9, clock["collect"] + clock["train"]),
            "wall_s": time.perf_counter() - start, "collect_s": clock["collect"], "train_s": clock["train"],
            "eval_s": clock["eval"], "s_per_1k_steps": 1000 * (clock["collect"] + clock["train"]) / max(1, frames),
            "core_settings": self.settings, "units": self.units,
            "core_parameters": core_parameters(agent.cores), "parameters": sum(p.numel() for p in agent.parameters()),
            "core_report": [core.describe(m) for m in agent.cores] if (core := get_core(self.core)).describe else None,
            **agent.describe(),
            "settings": {**self.spec["config"], "task": self.spec["task"]},
        }
        policy = None
        if diverged is None:
            frames_kept = frames
            if task.swingup:
                metrics["first_balance_steps"] = rec["first_balance"]
                metrics["first_balance_trials"] = (None if rec["first_balance"] is None
                                                   else task.trial(rec["first_balance"]))
                metrics["first_balance_trial"] = metrics["first_balance_trials"]
                metrics["first_balance_wall_s"] = rec["first_balance_wall_s"]
                final_robust = task.robust(agent.policy, primers=agent.primers(), transforms=agent.eval_transforms())
                metrics["final_robust_balance"] = final_robust
                if rec["kept"] is not None and not final_robust:  # policy.pt: the last policy that held 20 s
                    agent.policy.load_state_dict(rec["kept"]["state"])
                    frames_kept = rec["kept"]["frames"]
                metrics["kept_trial"] = task.trial(frames_kept)
                metrics["robust_balance"] = final_robust or rec["kept"] is not None
                metrics["balance_checks"] = rec["balances"]
            spec, module = agent.playback()
            label = get_core(self.core).label
            policy = {"spec": spec, "weights": {k: v.detach().clone() for k, v in module.state_dict().items()},
                      "metadata": {"agent": f"{self.agent_class.name.upper()}, {label}", "name": f"seed {self.seed}",
                                   "trials": metrics.get("kept_trial"), "task": task.name, "hide": list(task.hide),
                                   "seed": self.seed, "frames": frames_kept, "config": task.env_kwargs(),
                                   "memory_key": spec.get("memory_key")}}
            if non_finite(policy["weights"]):  # (the checks after each update make this all but impossible)
                metrics["diverged"] = {"frames": frames, "cause": "the final policy's weights non-finite"}
                policy = None
        elif task.swingup:
            metrics["first_balance_trials"] = (None if rec["first_balance"] is None
                                               else task.trial(rec["first_balance"]))
            metrics["balance_checks"] = rec["balances"]
        final = {"metrics": metrics, "policy": policy}
        self._save(agent, rec, final=final)
        return self._write_outputs(final)

    def _write_outputs(self, final: dict) -> dict:
        self.out.mkdir(parents=True, exist_ok=True)
        policy = final["policy"]
        if policy is not None:
            save_agent_policy(policy["weights"], policy["spec"], self.out / "policy.pt", metadata=policy["metadata"])
        write_json(self.out / "metrics.json", final["metrics"], what="metrics")
        return final["metrics"]


def _stderr(line: str) -> None:
    from tqdm import tqdm

    tqdm.write(line, file=sys.stderr)
