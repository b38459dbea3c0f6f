"""One batched run of swing-up learners as the recipes run it: train, evaluate, log, checkpoint, resume, write.

:class:`SwingUpRun` is what ``recipes/pendulum_swingup.py`` (and the Ray sweep)
drive: ``N`` learners as one :class:`BatchedLearners`, a noise-free trial of
every network after every update (the *learned balance* test), per-learner
records and TorchRL logs, checkpoints a killed run resumes from, and at the end
the outputs of ``docs/readings.md`` ("What a run writes"): per learner
``metrics.json``, the paper's figures, ``policy.pt`` (the first balanced
network; for a learner that never balanced, its best noise-free one: the file's
``metadata["balanced"]`` says which) and ``final_policy.pt``, and one ``summary.md``.

Resuming is strict: a checkpoint written with other seeds, names, settings
or another logger is refused, naming each difference, before anything in the
folder changes; only the trial budget and the stopping rule may differ. The
logs are part of the checkpoint: on resume the CSV files are rewritten from it,
so every update is in them once, whatever moment the previous process was
killed at. The checkpoint holds no path: a folder moved or copied resumes into
itself. One process at a time runs in a folder (``run.lock``, see
:class:`~ctrnn_torchrl.lifecycle.FolderLock`).
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import torch

from .._io import save_atomically
from ..analysis.metrics import ROBUST_LAST, ROBUST_STEPS
from ..analysis.report import LEARNER_OUTPUTS, LearnerRecord, write_learner_outputs, write_summary
from ..lifecycle import FolderInUse, FolderLock, load_file
from ..lifecycle.run import (
    LOGGER_PACKAGES, LOGGERS, CheckpointError, CheckpointWriteError, RunInterrupted, RunMismatch, catch_stop_signals,
    check_logger, close_logger, differences, logger_state, make_logger,
)
from ..modules.policy import load_policy, save_policy
from .batched import BatchedLearners
from .config import LearnerConfig

__all__ = ["SwingUpRun", "RunMismatch", "RunInterrupted", "CheckpointError", "CheckpointWriteError", "FolderInUse",
           "RUN_FORMAT", "LOCK_FILE", "LOGGERS", "LOGGER_PACKAGES", "CHECKPOINT_TYPES", "check_logger"]

#: The ``"format"`` entry of a run checkpoint.
RUN_FORMAT = "ctrnn_torchrl.run/2"
#: The lock file a run holds in its folder while it runs (one process per folder).
LOCK_FILE = "run.lock"
#: The classes of this package a run checkpoint holds (loaded with ``weights_only=True``, nothing else allowed).
CHECKPOINT_TYPES = (LearnerRecord, LearnerConfig)

_UNREAD = object()

def _stamp(path: Path):
    """What tells a rewritten file from the one read before: inode, size, mtime."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


def run_spec(seeds: Sequence[int], names: Sequence[str], config: LearnerConfig, overrides: Sequence[dict]) -> dict:
    """What identifies a run: its learners (seeds, names, per-learner settings) and every shared setting."""
    return {
        "seeds": [int(s) for s in seeds],
        "names": list(names),
        "overrides": [dict(o) for o in overrides],
        "config": dataclasses.asdict(config),
    }


_differences = differences  # the name of earlier versions


def read_checkpoint(path: Path) -> dict:
    """A run checkpoint, or :class:`CheckpointError` naming the file, what is wrong and what to do."""
    advice = f"move {path} aside (or pick another --out) to start the run anew"
    try:
        state = load_file(path, what="checkpoint", allow=CHECKPOINT_TYPES, advice=advice)
    except ValueError as err:  # unreadable, or refused (it would run code): nothing of it ran
        raise CheckpointError(str(err).rstrip(".") + ".") from None
    if not isinstance(state, dict) or state.get("format") != RUN_FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path}: not a run checkpoint of this version (format {found!r}, "
                              f"expected {RUN_FORMAT!r}); {advice}.")
    missing = [k for k in ("spec", "learners", "records", "wall_s", "loggers") if k not in state]
    if missing:
        raise CheckpointError(f"{path}: checkpoint without {', '.join(missing)}; {advice}.")
    return state


class SwingUpRun:
    """A batched run of swing-up learners with its records, logs, checkpoints and outputs.

    Args:
        out: the run's folder (its checkpoint is ``out/checkpoint.pt``).
        seeds: one seed per learner (distinct names required).
        config: the shared settings.
        overrides: per-learner settings (see :class:`BatchedLearners`).
        names: one name per learner (its output folder); default ``seed<N>``.

    Keyword Args:
        logger: a TorchRL logger backend of :data:`LOGGERS` (default ``"csv"``;
            wandb runs offline, one run per learner; mlflow logs to a local
            ``file:`` store and one learner only; see :func:`check_logger`).
        checkpoint_every: seconds between checkpoints (and at the end, and on
            SIGINT / SIGTERM). A killed run resumes from the last one and redoes
            the updates after it, to the same numbers.
        write_figures: draw the paper's figures per learner at the end.
        gifs: also render each learner's best policy as ``swingup.gif``.
        robust_steps: the length of the final noise-free run for the robust balance.
        native: passed to :class:`BatchedLearners`.

    Examples:
        >>> import tempfile
        >>> from ctrnn_torchrl.learners import LearnerConfig, SwingUpRun
        >>> run = SwingUpRun(tempfile.mkdtemp(), [0, 1], LearnerConfig(epochs=1, trials_per_update=2),
        ...                  write_figures=False, progress=False)
        >>> run.open()
        >>> run.run(max_trials=4)
        >>> len(run.records[0].returns), len(run.records[0].evals)  # trials, and one noise-free trial an update
        (4, 2)
        >>> summary = run.finish()
        >>> "Learned balance" in summary
        True
    """

    def __init__(
        self,
        out: str | os.PathLike,
        seeds: Sequence[int],
        config: LearnerConfig,
        overrides: Sequence[dict] | None = None,
        names: Sequence[str] | None = None,
        *,
        logger: str = "csv",
        checkpoint_every: float = 60.0,
        write_figures: bool = True,
        gifs: bool = False,
        robust_steps: int = ROBUST_STEPS,
        progress: bool = True,
        native: bool = True,
    ) -> None:
        seeds = [int(s) for s in seeds]
        overrides = [dict(o) for o in overrides] if overrides is not None else [{} for _ in seeds]
        names = list(names) if names is not None else [f"seed{s}" for s in seeds]
        if len(names) != len(seeds) or len(overrides) != len(seeds):
            raise ValueError(f"need one name and one override per seed ({len(seeds)}), got {len(names)} and "
                             f"{len(overrides)}.")
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"two learners would write to one folder and one log: duplicate names {dup}.")
        check_logger(logger, len(seeds))
        if not checkpoint_every >= 0:
            raise ValueError(f"checkpoint_every must be >= 0 seconds, got {checkpoint_every}.")
        self.out = Path(out)
        self.seeds, self.names, self.overrides, self.config = seeds, names, overrides, config
        self.spec = run_spec(seeds, names, config, overrides)
        self.logger_type = logger
        self.checkpoint_every = float(checkpoint_every)
        self.write_figures, self.gifs = write_figures, gifs
        self.robust_steps = int(robust_steps)
        self.progress = progress
        self.native = native
        self.learners: BatchedLearners | None = None
        self.records: list[LearnerRecord] = []
        self.loggers: list = []
        self._open_loggers: list = []
        self._start = 0.0
        self._last_save = 0.0
        self._stop: int | None = None
        #: The signal (``signal.SIGINT`` / ``SIGTERM``) that ended the last :meth:`run` early, else ``None``.
        self.stopped_by: int | None = None
        #: The trials per learner in the checkpoint this process last wrote or resumed from.
        self.saved_trial: int | None = None
        self._state = _UNREAD
        self._checked = None  # the checkpoint's _stamp when check_resumable read it
        self._lock = FolderLock(self.out, LOCK_FILE)

    @property
    def checkpoint(self) -> Path:
        return self.out / "checkpoint.pt"

    # ------------------------------------------------------------------ start / resume
    def check_resumable(self) -> dict | None:
        """The checkpoint this run would resume from (``None`` if there is none), checked against this run's spec.

        Raises :class:`CheckpointError` or :class:`RunMismatch` without changing anything in the folder.
        The logger is part of a run's identity: a resume with another one is refused.
        """
        self._checked = _stamp(self.checkpoint)
        if self._checked is None:
            self._state = None
            return None
        state = read_checkpoint(self.checkpoint)
        diff = _differences(state["spec"], self.spec)
        saved_logger = state.get("logger_type", "csv")
        if saved_logger != self.logger_type:
            diff.append(f"logger: checkpoint {saved_logger!r}, command {self.logger_type!r}")
        if diff:
            raise RunMismatch(
                f"{self.checkpoint} holds a run with other settings ({'; '.join(diff)}); only --max-trials and the "
                f"--until-* flags may change on a resume: start a new --out for other settings."
            )
        self._state = state
        return state

    def open(self, *, wait: float = 0.0) -> None:
        """Takes the folder's lock, builds the learners, then resumes from the checkpoint (checked first) or starts afresh.

        Raises :class:`FolderInUse` (naming the holder's pid) if another process runs in the
        folder, after ``wait`` seconds of trying; the lock is held until :meth:`close`
        (:meth:`finish` closes) or the process ends.
        """
        self._lock.acquire(wait=wait)
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        fresh = self._state is not _UNREAD and _stamp(self.checkpoint) == self._checked  # unchanged since checked
        state = self._state if fresh else self.check_resumable()
        self._state = _UNREAD  # the learners hold it from here
        self.learners = BatchedLearners(self.seeds, self.config, self.overrides, native=self.native,
                                        evaluate_every_update=True)
        self.records = [LearnerRecord(n, s, self.learners.configs[k]) for k, (n, s) in enumerate(zip(self.names, self.seeds))]
        wall0 = 0.0
        logs = self.out / "logs"
        if state is None:
            if logs.exists():  # a fresh run: logs of an earlier one (whose checkpoint is gone) must not mix in
                shutil.rmtree(logs)
            logger_states = [None] * len(self.names)
        else:
            try:
                self.learners.load_state_dict(state["learners"])
            except Exception as err:  # noqa: BLE001
                raise CheckpointError(f"{self.checkpoint}: its learners do not load ({err}); move it aside to start "
                                      f"the run anew.") from None
            self.records = state["records"]
            wall0 = float(state["wall_s"])
            self.saved_trial = self.learners.trial
            logger_states = state["loggers"]
        self.out.mkdir(parents=True, exist_ok=True)
        self.loggers = [self._make_logger(name, s) for name, s in zip(self.names, logger_states)]
        self._open_loggers = list(self.loggers)
        if state is None:  # a run's settings, once: each learner's whole config and its seed
            for lg, cfg, seed in zip(self.loggers, self.learners.configs, self.seeds):
                lg.log_hparams(hparams(cfg, seed))
        self._start = time.perf_counter() - wall0
        self._last_save = time.perf_counter()

    def _make_logger(self, name: str, state: dict | None):
        # the logs of this folder, wherever the checkpoint was written (a moved or copied folder)
        return make_logger(self.logger_type, self.out / "logs", name, state)

    @property
    def wall(self) -> float:
        return time.perf_counter() - self._start

    @property
    def trial(self) -> int:
        return self.learners.trial

    # ------------------------------------------------------------------ training
    def step(self) -> dict:
        """One update of every learner, its noise-free evaluation, the records and the logs."""
        learners = self.learners
        trial = learners.trial
        sigma, lr = learners.sigma(trial), learners.optimizer.param_groups[0]["lr"]  # this update's
        result = learners.update()  # with its noise-free evaluation (evaluate_every_update)
        self._check_divergence(result)
        evaluation, eval_s = result["evaluation"], result["eval_s"]
        wall = self.wall
        balanced = []
        robust = result.get("robust")
        for _, target, source in result.get("exploits", ()):
            self.records[target].record_exploit(learners.trial, self.names[source])
        for k, rec in enumerate(self.records):
            if rec.diverged is not None:  # its records stop where it diverged
                balanced.append(False)
                continue
            rec.record(trial, result, k, wall, collect_s=result["collect_s"], train_s=result["train_s"])
            balanced.append(rec.record_eval(learners.trial, evaluation[k], learners.params[k], wall, eval_s,
                                            robust=None if robust is None else bool(robust[k])))
        extra = update_scalars(result, sigma, lr, learners.schedules.tau_value)
        for lg, rec, more in zip(self.loggers, self.records, extra):
            if rec.diverged is not None:  # its log stops where it diverged, as its records do
                continue
            for key, value in {**rec.scalars(), **more}.items():
                lg.log_scalar(key, value, step=learners.trial)
        result["balanced"] = balanced
        return result

    def _check_divergence(self, result: dict) -> None:
        """Marks each learner whose loss or weights turned non-finite (or beyond bound) in this update, and says so."""
        for k, why in enumerate(self.learners.divergence(result.get("losses"))):
            rec = self.records[k]
            if why is None or getattr(rec, "diverged", None) is not None:
                continue
            rec.diverged = {"trial": self.learners.trial, "cause": why}
            live = sum(getattr(r, "diverged", None) is None for r in self.records)
            rest = f"the other {live} go on" if live else "no learner is left: the run stops"
            _say(f"learner {rec.name} diverged at trial {self.learners.trial} ({why}); its records stop there, no "
                 f"policy file holds these weights; {rest}", self.progress)

    def live(self) -> list[LearnerRecord]:
        """The learners that have not diverged."""
        return [r for r in self.records if getattr(r, "diverged", None) is None]

    def done(self, max_trials: int, *, until_balanced: bool = False, until_hold: bool = False) -> bool:
        live = self.live()
        if self.learners.trial >= max_trials or not live:
            return True
        if until_balanced and all(r.learned_balance for r in live):
            return True
        return until_hold and all(r.success for r in live)

    def run(self, max_trials: int, *, until_balanced: bool = False, until_hold: bool = False,
            on_update: Callable[[dict], None] | None = None) -> None:
        """Updates until ``max_trials`` trials per learner (or every learner balanced / held), checkpointing as it goes.

        Whole updates are run: a learner of ``trials_per_update`` K stops at the first
        multiple of K at or beyond ``max_trials``. SIGINT and SIGTERM end the run at the
        next update boundary, after a checkpoint, and set :attr:`stopped_by` (a second
        signal raises ``KeyboardInterrupt`` at once, the update under way not saved);
        handlers are installed from the main thread only. ``on_update(result)``, if
        given, is called after each update with :meth:`step`'s result, once the
        checkpoint (every ``checkpoint_every`` seconds and after the last update) is
        written; ``result["saved"]`` says whether it holds this update. The run ends
        with a checkpoint of its last update, unless it failed inside an update or a
        checkpoint.
        """
        if not isinstance(max_trials, int) or max_trials < 1:
            raise ValueError(f"max_trials must be a positive int, got {max_trials!r}.")
        bar, redirect = None, contextlib.nullcontext()
        if self.progress:
            from tqdm import tqdm
            from tqdm.contrib.logging import logging_redirect_tqdm

            bar = tqdm(initial=min(self.learners.trial, max_trials), total=max_trials, desc="trials per learner")
            redirect = logging_redirect_tqdm(loggers=[logging.getLogger("torchrl")])  # its INFO lines above the bar
        self._stop = self.stopped_by = None
        if not self.done(max_trials, until_balanced=until_balanced, until_hold=until_hold):
            self._clear_outputs()  # outputs of an earlier end (a smaller budget) must not look current meanwhile
        restore = self._catch_signals()
        redirect.__enter__()
        saved, whole = False, True  # whole: the state is of whole updates, safe to save
        try:
            while self._stop is None and not self.done(max_trials, until_balanced=until_balanced, until_hold=until_hold):
                t0 = time.perf_counter()
                before = self.learners.trial
                whole = False
                result = self.step()
                whole = True
                saved = (time.perf_counter() - self._last_save >= self.checkpoint_every
                         or self.done(max_trials, until_balanced=until_balanced, until_hold=until_hold))
                if saved:
                    whole = False
                    self.save()
                    whole = True
                result["saved"] = saved
                if on_update is not None:
                    on_update(result)
                if bar is not None:
                    bar.update(min(self.learners.trial, max_trials) - min(before, max_trials))
                    best = max(r.best_eval_return for r in self.records)
                    bar.set_postfix(balanced_now=sum(result["balanced"]),
                                    learned=sum(r.learned_balance for r in self.records),
                                    holds=sum(r.success for r in self.records), best_eval=f"{best:.1f}",
                                    s_per_update=f"{time.perf_counter() - t0:.3f}")
            self.stopped_by = self._stop
        finally:
            restore()
            redirect.__exit__(None, None, None)
            if bar is not None:
                bar.close()
            if whole and not saved:  # stopped before the last update's checkpoint, or nothing to do
                self.save()

    def _clear_outputs(self) -> None:
        """Removes what :meth:`finish` writes (``summary.md`` first), so that a run training on shows no earlier end."""
        (self.out / "summary.md").unlink(missing_ok=True)
        for rec in self.records:
            target = self.out if len(self.records) == 1 else self.out / rec.name
            for name in LEARNER_OUTPUTS:
                (target / name).unlink(missing_ok=True)

    def _catch_signals(self) -> Callable[[], None]:
        """SIGINT and SIGTERM set ``self._stop`` (a second one raises ``KeyboardInterrupt``); returns the undo."""
        return catch_stop_signals(lambda signum: setattr(self, "_stop", signum))

    def _check_stop(self) -> None:
        if self._stop is not None:
            self.stopped_by = self._stop
            raise RunInterrupted(f"stopped by {signal.Signals(self._stop).name} while writing the outputs",
                                 self._stop)

    # ------------------------------------------------------------------ saving
    def save(self) -> None:
        """Writes the checkpoint atomically (a kill or a full disk during the write leaves the previous one).

        Raises :class:`CheckpointWriteError` naming the file and the cause, with no ``.tmp`` left.
        """
        state = {
            "learners": self.learners.state_dict(),
            "format": RUN_FORMAT,
            "spec": self.spec,
            "records": self.records,
            "wall_s": self.wall,
            "logger_type": self.logger_type,
            # no paths: a resume rebuilds the loggers on its own folder's logs/
            "loggers": [logger_state(lg) for lg in self.loggers],
        }
        save_atomically(state, self.checkpoint, what="checkpoint", error=CheckpointWriteError,
                        advice=": free some space (or mend the cause), then run the same command again to resume")
        self._last_save = time.perf_counter()
        self.saved_trial = self.learners.trial

    def finish(self) -> str:
        """The final noise-free runs (robust balance), then every output; returns ``summary.md``'s text.

        ``summary.md`` is written last. SIGINT or SIGTERM meanwhile stop it after the learner under way
        with :class:`RunInterrupted` (its outputs and those before it written, no ``summary.md``; the
        checkpoint holds the whole run, so calling it again writes them all).
        """
        self._stop = None
        restore = self._catch_signals()
        try:
            text = self._finish()
        finally:
            restore()
        self.close()
        return text

    def _finish(self) -> str:
        learners = self.learners
        if self.robust_steps and (learners.native or learners._default_env):
            long = learners.evaluate(self.robust_steps)
            last = min(ROBUST_LAST, self.robust_steps)
            for k, rec in enumerate(self.records):
                if getattr(rec, "diverged", None) is None:
                    rec.record_robust(long[k], last=last)
        for k, rec in enumerate(self.records):
            self._check_stop()
            target = self.out if len(self.records) == 1 else self.out / rec.name
            write_learner_outputs(rec, target, figures_too=self.write_figures and bool(rec.returns))
            meta = {"name": rec.name, "seed": rec.seed, "config": dataclasses.asdict(rec.config)}
            diverged = getattr(rec, "diverged", None) is not None
            final = learners.policy_of(k)
            if not diverged:  # a diverged learner's weights are in no policy file
                save_policy(final, target / "final_policy.pt",
                            metadata={**meta, "trials": learners.trial, "eval_return": rec.eval_return,
                                      "balanced": rec.kept_balance})
            if rec.best_params is not None or not diverged:
                best = learners.policy_from(rec.best_params) if rec.best_params is not None else final
                save_policy(best, target / "policy.pt",
                            metadata={**meta, "trials": rec.best_params_trial or learners.trial,
                                      "eval_return": _finite_or_none(rec.best_eval_return),
                                      "balanced": rec.learned_balance})
            if self.gifs and (target / "policy.pt").exists():
                from ..analysis.animation import write_swingup_gif

                # the saved file, which carries the learner's name and its env (integrator, observation)
                write_swingup_gif(load_policy(target / "policy.pt"), target / "swingup.gif", seconds=20.0)
        self._check_stop()
        return write_summary(self.records, self.out / "summary.md", config=self.config)

    def close(self) -> None:
        """Closes the loggers and releases the folder's lock (:meth:`finish` does; again a no-op)."""
        loggers, self._open_loggers = self._open_loggers, []
        for lg in loggers:
            close_logger(lg)
        self._lock.release()

    def __enter__(self) -> "SwingUpRun":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _say(message: str, progress: bool) -> None:
    """A line on stderr (above the progress bar, if there is one)."""
    if progress:
        from tqdm import tqdm

        tqdm.write(message, file=sys.stderr)
    else:
        print(message, file=sys.stderr, flush=True)


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def hparams(config: LearnerConfig, seed: int) -> dict:
    """A learner's settings for a logger's ``log_hparams``: every ``LearnerConfig`` field (lists as text) and its seed."""
    out = {"seed": int(seed)}
    for name, value in dataclasses.asdict(config).items():
        out[name] = value if isinstance(value, (bool, int, float, str)) else str(value)
    return out


def update_scalars(result: dict, sigma: torch.Tensor, lr: float, tau_value: torch.Tensor) -> list[dict[str, float]]:
    """Per learner, what an update did beside its outcomes: the loss terms, the TD error, the schedules, the seconds.

    The loss terms are the last epoch's (each learner's own where the native
    kernels trained it, else the batch's); the TD error ``r_hat`` (Eq. 5) is
    over the update's collected trials with the values the network output as it
    acted; ``sigma`` the exploration std (output units), ``lr`` Adam's rate;
    ``seconds_*`` the wall time of the update's collection, training and
    noise-free evaluation (shared by the batch, and, unlike the rest, not
    reproducible between runs).
    """
    from ..objectives.td import continuous_td_error

    rollout, losses = result["rollout"], result["losses"]
    mask = rollout.get("mask")
    td = continuous_td_error(rollout.get("state_value").squeeze(-1), rollout.get(("next", "reward")).squeeze(-1), mask,
                             tau_value=tau_value.reshape((-1,) + (1,) * (mask.ndim - 1)).to(torch.float32))
    per = losses.get("per_learner")
    out = []
    for k in range(mask.shape[0]):
        errors = td[k][mask[k]].double()
        row = {name: float(per[name][k]) if per is not None else float(losses[name])
               for name in ("loss_prediction", "loss_value", "loss_action")}
        row.update(td_error_mean=float(errors.mean()), td_error_std=float(errors.std(unbiased=False)),
                   sigma=float(sigma[k]), lr=float(lr), seconds_collect=float(result["collect_s"]),
                   seconds_train=float(result["train_s"]), seconds_eval=float(result.get("eval_s", 0.0)))
        out.append(row)
    return out
