"""Sweeps of seeds x settings on Ray Tune: one Tune trial per setting, its seeds trained as one batch.

A sweep of ``S`` settings x ``N`` seeds is ``S`` Tune trials of one CPU each
(:func:`train_setting`, a Tune function trainable). A trial trains its setting's
``N`` seeds as one :class:`~ctrnn_torchrl.learners.SwingUpRun` (one
:class:`~ctrnn_torchrl.learners.BatchedLearners`) in the Tune trial's folder,
reports to Tune after every update (``tune.report``: trials so far, best return,
learned-balance and hold counts, ...) and writes there what
``recipes/pendulum_swingup.py`` writes for those seeds. :class:`RaySweep` runs
the trials on a local Ray or on a cluster (``address``) and writes one
``summary.md`` over all the learners, with a row per setting. Layout::

    <out>/sweep.json                    what the sweep trains (checked on a resume)
    <out>/sweep.lock                    held by the sweep's driver while it runs (one driver per folder)
    <out>/summary.md                    every learner, a row per setting
    <out>/tune/                         the Tune experiment (Tuner.restore resumes it)
    <out>/tune/<setting>/               one Tune trial: Tune's result.json, progress.csv, and
                                        the SwingUpRun: checkpoint.pt, run.lock, logs/, seed<N>_<setting>/...

Resuming: a sweep stopped at any moment (Ctrl-C, a killed driver, a lost node)
continues when run again with the same ``out``: Tune restores the experiment
(``Tuner.restore``: finished trials are kept, the others run again) and each
trial resumes from its own ``checkpoint.pt``, as the swing-up recipe does, so
every learner's trials are counted once. As there, only the trial budget and
the stopping rule may change on a resume (a larger budget continues the
finished trials too). Tune's own ``result.json`` and ``progress.csv`` are what
Tune was told: after a kill they may lack the last updates (Tune writes them on
the driver and syncs them now and then) or repeat those redone (the updates
after a trial's last checkpoint, ``--checkpoint-every``), each row with its
``trials``; the learners' logs and metrics hold every update once.

On a cluster the trials write into ``out`` from whichever machine runs them, so
``out`` must be one folder that every machine sees at the same path (NFS), and
every machine needs this package and Ray installed (``docs/sweeps.md``).

Ray is imported only when a sweep runs: the package imports without it.
"""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import statistics
import threading
from pathlib import Path
from typing import Sequence

import torch

from .._io import save_atomically
from ..analysis.report import LearnerRecord, write_summary
from ..lifecycle import FolderLock, load_file
from .config import LearnerConfig
from .run import CHECKPOINT_TYPES, CheckpointError, RunMismatch, SwingUpRun, _differences, check_logger, run_spec

__all__ = ["RaySweep", "SweepError", "SweepInterrupted", "SweepTrial", "plan_trials", "train_setting", "SWEEP_FORMAT",
           "EXPERIMENT"]

#: The ``"format"`` entry of ``sweep.json``.
SWEEP_FORMAT = "ctrnn_torchrl.sweep/1"
#: The Tune experiment's folder name under the sweep's ``out``.
EXPERIMENT = "tune"
#: The records of a finished trial (after its final noise-free runs), in the trial's folder.
RECORDS = "records.pt"
#: The lock file the sweep's driver holds in the sweep's folder.
LOCK_FILE = "sweep.lock"
#: Seconds a trial waits for its folder's lock: a trial restarted (a lost worker, a resumed sweep)
#: while the process that ran it before still winds down waits for that one to end.
TRIAL_LOCK_WAIT = 120.0


class SweepError(RuntimeError):
    """A sweep whose trials did not all finish (Tune's errors, named per trial)."""


class SweepInterrupted(SweepError):
    """A sweep stopped by SIGINT or SIGTERM (``signum``): each trial keeps its checkpoint, no summary is written."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.signum = signum


@dataclasses.dataclass(frozen=True)
class SweepTrial:
    """One Tune trial of a sweep: one setting (its per-learner ``overrides``) for a batch of seeds.

    ``label`` names the trial's folder and the setting's row in ``summary.md``:
    the learners' names without their seed (``phi50.0``), ``seeds`` without a sweep.
    """

    label: str
    seeds: tuple[int, ...]
    names: tuple[str, ...]
    overrides: tuple[dict, ...]


def plan_trials(seeds: Sequence[int], overrides: Sequence[dict], names: Sequence[str]) -> list[SweepTrial]:
    """The learners of :func:`~ctrnn_torchrl.learners.cli.parse_learners` grouped by setting: one trial each.

    Examples:
        >>> trials = plan_trials([0, 1, 0, 1], [{"phi": 20.0}, {"phi": 20.0}, {"phi": 50.0}, {"phi": 50.0}],
        ...                      ["seed0_phi20.0", "seed1_phi20.0", "seed0_phi50.0", "seed1_phi50.0"])
        >>> [(t.label, t.seeds) for t in trials]
        [('phi20.0', (0, 1)), ('phi50.0', (0, 1))]
        >>> plan_trials([3], [{}], ["seed3"])[0].label
        'seeds'
    """
    if not len(seeds) == len(overrides) == len(names):
        raise ValueError(f"need one override and one name per seed ({len(seeds)}), got {len(overrides)} and {len(names)}.")
    groups: dict[str, list[tuple[int, str, dict]]] = {}
    settings: dict[str, dict] = {}
    for seed, override, name in zip(seeds, overrides, names):
        prefix = f"seed{int(seed)}"
        label = (name[len(prefix):] if name.startswith(prefix) else name).lstrip("_") or "seeds"
        label = label.replace(os.sep, "-")
        if settings.setdefault(label, dict(override)) != dict(override):
            raise ValueError(f"learners named {label!r} have different settings: {settings[label]} and {override}.")
        groups.setdefault(label, []).append((int(seed), name, dict(override)))
    return [SweepTrial(label, tuple(s for s, _, _ in g), tuple(n for _, n, _ in g), tuple(o for _, _, o in g))
            for label, g in groups.items()]


def _jsonable(obj):
    """As JSON reads it back (tuples as lists): the form ``sweep.json`` is compared in."""
    return json.loads(json.dumps(obj))


def progress_metrics(run: SwingUpRun, result: dict) -> dict:
    """What a trial reports to Tune after an update: its progress and its learners' best so far."""
    records = run.records
    best = [r.best_return for r in records]
    return {
        "trials": run.trial,
        "updates": run.trial // run.learners.trials_per_update,
        "learners": len(records),
        "best_return": max(best),
        "best_return_median": statistics.median(best),
        "best_eval_return": max(r.best_eval_return for r in records),
        "balanced_now": int(sum(result["balanced"])),
        "learned_balance": sum(r.learned_balance for r in records),
        "holds": sum(r.success for r in records),
        "run_wall_s": run.wall,
    }


def _trial_label(trial) -> str:
    """Tune's ``trial_dirname_creator`` and ``trial_name_creator``: the setting's label names the trial and its folder."""
    return trial.config["setting"]


def train_setting(config: dict, options: dict) -> None:
    """The Tune function trainable: one setting's seeds as one :class:`SwingUpRun` in the Tune trial's folder.

    ``config["setting"]`` is the trial's label; ``options`` (bound with
    ``tune.with_parameters``) holds the plan (``experiment``, ``trials`` by label,
    the ``config``), the ``budget`` (``max_trials``, ``until_balanced``,
    ``until_hold``), the :class:`SwingUpRun` keywords (``run``) and the torch
    ``threads``. Resumes from the trial's ``checkpoint.pt`` if there is one,
    reports after every update, and at the end writes the learners' outputs and
    their records (``records.pt``) for the summary. It reports no Tune
    checkpoint: ``checkpoint.pt`` is the trial's whole state, and Tune restarts
    a failed or resumed trial afresh, which then resumes from it. (A Tune
    checkpoint folder would add nothing and could be lost: a driver killed
    between Tune deleting a trial's older one, ``num_to_keep``, and saving its
    experiment state names a folder no longer there, and Tune's restore of
    that trial fails at every retry.)
    """
    from ray import tune

    label = config["setting"]
    trial: SweepTrial = options["trials"][label]
    budget = options["budget"]
    torch.set_num_threads(int(options["threads"]))
    folder = Path(options["experiment"]) / label
    if _records_budget(folder / RECORDS) == dict(budget):  # finished with this budget: nothing to redo
        return
    run = SwingUpRun(folder, trial.seeds, options["config"], trial.overrides, trial.names, progress=False,
                     **options["run"])
    run.check_resumable()
    run.open(wait=float(options.get("lock_wait", TRIAL_LOCK_WAIT)))  # held to the end of the trial

    def report(result: dict) -> None:
        tune.report(progress_metrics(run, result))

    try:
        run.run(int(budget["max_trials"]), until_balanced=bool(budget["until_balanced"]),
                until_hold=bool(budget["until_hold"]), on_update=report)
        run.finish()
        save_atomically({"format": SWEEP_FORMAT, "budget": dict(budget), "trials": run.trial, "records": run.records},
                        folder / RECORDS, what="trial's records")
    finally:
        run.close()


def _read_records(path: Path) -> dict:
    """A trial's ``records.pt`` (loaded without running code), or :class:`SweepError` naming it."""
    try:
        saved = load_file(path, what="trial's records", allow=CHECKPOINT_TYPES,
                          advice="delete it and run the sweep again to redo the trial's outputs")
    except ValueError as err:
        raise SweepError(str(err)) from None
    if not isinstance(saved, dict) or saved.get("format") != SWEEP_FORMAT:
        raise SweepError(f"{path}: not a trial's records of this version (expected format {SWEEP_FORMAT!r}); "
                         f"delete it and run the sweep again to redo the trial's outputs.")
    return saved


def _records_budget(path: Path) -> dict | None:
    """The budget a trial's ``records.pt`` was written with (``None``: no such file)."""
    return _read_records(path).get("budget") if path.exists() else None


def _probe(address: str, timeout: float = 10.0) -> None:
    """``ConnectionError`` in one line if nothing accepts a connection at ``HOST:PORT`` (Ray would retry for minutes)."""
    import socket

    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or address.startswith(("ray://", "auto")):
        return  # "auto", a client address, ...: Ray resolves those itself
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as err:
        raise ConnectionError(f"no Ray cluster answers at {address} ({err.strerror or type(err).__name__}); start "
                              f"one there with `ray start --head` or check the address") from None


def _last_line(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return f"{type(err).__name__}: {lines[-1] if lines else ''}"


class RaySweep:
    """A sweep of seeds x settings as Ray Tune trials, one per setting, each a batched :class:`SwingUpRun`.

    Args:
        out: the sweep's folder (``sweep.json``, ``summary.md``, the Tune experiment ``tune/``).
        config: the shared settings.
        seeds, overrides, names: one per learner, as
            :func:`~ctrnn_torchrl.learners.cli.parse_learners` returns them;
            learners of one setting form one trial (:func:`plan_trials`).

    Keyword Args:
        max_trials, until_balanced, until_hold: each trial's budget and stopping
            rule (:meth:`SwingUpRun.run`); the only things a resume may change.
        logger, checkpoint_every, write_figures, gifs: passed to each trial's :class:`SwingUpRun`.
        threads: torch threads per trial, and the CPUs Tune reserves for it (default 1).
        max_failures: how often Tune restarts a failed trial (a worker or node lost)
            before giving up; a restart resumes from the trial's checkpoint.
        verbose: Tune's console output (``RunConfig(verbose=...)``).

    Examples:
        >>> from ctrnn_torchrl.learners import LearnerConfig
        >>> sweep = RaySweep("runs/never", LearnerConfig(), [0, 1, 0, 1], [{"phi": 20.0}] * 2 + [{"phi": 50.0}] * 2,
        ...                  ["seed0_phi20.0", "seed1_phi20.0", "seed0_phi50.0", "seed1_phi50.0"], max_trials=32)
        >>> [str(sweep.trial_folder(t.label).relative_to(sweep.out)) for t in sweep.trials]
        ['tune/phi20.0', 'tune/phi50.0']

        ``sweep.check_resumable()`` then checks the folder (changing nothing) and
        ``sweep.fit()`` runs it on a local Ray, returning ``summary.md``'s text.
    """

    def __init__(
        self,
        out: str | os.PathLike,
        config: LearnerConfig,
        seeds: Sequence[int],
        overrides: Sequence[dict],
        names: Sequence[str],
        *,
        max_trials: int,
        until_balanced: bool = False,
        until_hold: bool = False,
        logger: str = "csv",
        checkpoint_every: float = 60.0,
        write_figures: bool = True,
        gifs: bool = False,
        threads: int = 1,
        max_failures: int = 2,
        verbose: int = 1,
    ) -> None:
        if not isinstance(max_trials, int) or max_trials < 1:
            raise ValueError(f"max_trials must be a positive int, got {max_trials!r}.")
        if not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be a positive int, got {threads!r}.")
        if not isinstance(max_failures, int) or max_failures < 0:
            raise ValueError(f"max_failures must be an int >= 0, got {max_failures!r}.")
        self.out = Path(out).absolute()
        self.config = config
        self.trials = plan_trials(seeds, overrides, names)
        check_logger(logger, max(len(t.seeds) for t in self.trials))  # as each trial's SwingUpRun will
        self.spec = _jsonable(run_spec(seeds, names, config, overrides))
        self.budget = {"max_trials": max_trials, "until_balanced": bool(until_balanced), "until_hold": bool(until_hold)}
        self.run_options = {"logger": logger, "checkpoint_every": float(checkpoint_every),
                            "write_figures": write_figures, "gifs": gifs}
        self.threads, self.max_failures, self.verbose = threads, max_failures, verbose
        self._saved: dict | None = None
        self._lock = FolderLock(self.out, LOCK_FILE)

    @property
    def experiment(self) -> Path:
        """The Tune experiment's folder, ``out/tune``."""
        return self.out / EXPERIMENT

    @property
    def sweep_file(self) -> Path:
        return self.out / "sweep.json"

    def trial_folder(self, label: str) -> Path:
        """The Tune trial's folder of a setting, where its :class:`SwingUpRun` writes."""
        return self.experiment / label

    # ------------------------------------------------------------------ resume
    def check_resumable(self) -> bool:
        """Whether ``out`` holds this sweep to resume (``False``: a new sweep), changing nothing.

        Raises :class:`~ctrnn_torchrl.learners.RunMismatch` for a sweep of other seeds or
        settings (naming each difference) and :class:`~ctrnn_torchrl.learners.CheckpointError`
        for an unreadable ``sweep.json`` or trial checkpoint.
        """
        advice = f"move {self.out} aside (or pick another --out) to start the sweep anew"
        if not self.sweep_file.exists():
            if self.experiment.exists():
                raise CheckpointError(f"{self.experiment}: a Tune experiment without {self.sweep_file.name}; {advice}.")
            return False
        try:
            saved = json.loads(self.sweep_file.read_text())
            ok = saved.get("format") == SWEEP_FORMAT and "spec" in saved and "budget" in saved
        except (OSError, ValueError, AttributeError) as err:
            raise CheckpointError(f"{self.sweep_file}: unreadable ({type(err).__name__}); {advice}.") from None
        if not ok:
            raise CheckpointError(f"{self.sweep_file}: not a sweep of this version (expected format "
                                  f"{SWEEP_FORMAT!r}); {advice}.")
        diff = _differences(saved["spec"], self.spec)
        if "logger" in saved and saved["logger"] != self.run_options["logger"]:
            diff.append(f"logger: checkpoint {saved['logger']!r}, command {self.run_options['logger']!r}")
        if diff:
            raise RunMismatch(
                f"{self.out} holds a sweep with other settings ({'; '.join(diff)}); only --max-trials and the "
                f"--until-* flags may change on a resume: start a new --out for other settings."
            )
        for t in self.trials:  # each trial's checkpoint, as its SwingUpRun will check it
            SwingUpRun(self.trial_folder(t.label), t.seeds, self.config, t.overrides, t.names,
                       logger=self.run_options["logger"], progress=False).check_resumable()
        self._saved = saved
        return True

    # ------------------------------------------------------------------ running
    def _options(self) -> dict:
        return {"experiment": str(self.experiment), "trials": {t.label: t for t in self.trials}, "config": self.config,
                "budget": dict(self.budget), "run": dict(self.run_options), "threads": self.threads}

    def _write_sweep_file(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        tmp = self.sweep_file.with_name(self.sweep_file.name + ".tmp")
        tmp.write_text(json.dumps({"format": SWEEP_FORMAT, "spec": self.spec, "budget": self.budget,
                                   "logger": self.run_options["logger"]}, indent=1))
        os.replace(tmp, self.sweep_file)

    def fit(self, *, address: str | None = None, num_cpus: int | None = None) -> str:
        """Runs (or resumes) every trial on Ray Tune, then writes ``summary.md``; returns its text.

        Joins the Ray cluster at ``address`` (``ray start --head`` prints it; ``"auto"``: the one on
        this machine), else starts a local Ray with ``num_cpus`` (default: this machine's cores) and
        stops it at the end. A Ray already initialised in this process is used as it is.
        Raises :class:`SweepError` if a trial did not finish (run again to resume it),
        :class:`SweepInterrupted` if SIGINT or SIGTERM stopped the sweep (Tune's graceful stop: each
        trial keeps its checkpoint; a second signal ends the driver at once), and
        :class:`~ctrnn_torchrl.lifecycle.FolderInUse` if another driver runs in ``out``.
        """
        import ray

        self._lock.check_free()  # a second driver is refused before Ray is asked
        started = self._connect(ray, address, num_cpus)  # before the lock is taken: a cluster not reached leaves no file
        try:
            self._lock.acquire()
            try:
                return self._fit()
            finally:
                self._lock.release()
        finally:
            if started:
                ray.shutdown()

    @staticmethod
    def _connect(ray, address: str | None, num_cpus: int | None) -> bool:
        """Starts a local Ray or joins the cluster at ``address``; whether it started one (to shut it down).

        Raises ``ConnectionError`` in one line if no cluster answers at ``address``.
        """
        if ray.is_initialized():
            return False
        if address is None:
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False)  # a new one, not a running one
            return True
        _probe(address)
        try:
            ray.init(address=address)
        except Exception as err:  # noqa: BLE001 - Ray's own text (about tokens, GCS, ...) says little here
            if ray.is_initialized():
                ray.shutdown()
            raise ConnectionError(f"no Ray cluster answers at {address} ({type(err).__name__}); start one there "
                                  f"with `ray start --head` or check the address") from None
        return True

    def _fit(self) -> str:
        if self._saved is None and self.sweep_file.exists():
            self.check_resumable()
        from ray import tune

        os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
        received: list[int] = []

        def on_sigterm(signum, frame):  # as Tune stops on SIGINT: its handler of SIGUSR1 is the same
            if received:  # a second one: at once
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                os.kill(os.getpid(), signal.SIGTERM)
                return
            received.append(signum)
            os.kill(os.getpid(), signal.SIGUSR1)

        previous = False
        if threading.current_thread() is threading.main_thread() and hasattr(signal, "SIGUSR1"):
            previous = signal.signal(signal.SIGTERM, on_sigterm)  # after ray.init, whose core sets its own
        try:
            restore = self._saved is not None and tune.Tuner.can_restore(self.experiment)
            # a finished trial runs again where its records are not this budget's: a larger budget, or
            # records.pt deleted (the trial then resumes from its checkpoint and writes them again)
            redo = self._saved is not None and (self._saved["budget"] != self.budget
                                                or not all(self._finished(t.label) for t in self.trials))
            self._write_sweep_file()
            trainable = tune.with_resources(tune.with_parameters(train_setting, options=self._options()),
                                            {"cpu": self.threads})
            if restore:
                kind = tune.ResumeConfig.ResumeType
                # a trial has no Tune checkpoint: resumed, Tune runs train_setting again, which resumes from checkpoint.pt
                resume = tune.ResumeConfig(finished=kind.RESUME if redo else kind.SKIP,
                                           unfinished=kind.RESUME, errored=kind.RESUME)
                tuner = tune.Tuner.restore(str(self.experiment), trainable, _resume_config=resume)
            else:
                tuner = tune.Tuner(
                    trainable,
                    param_space={"setting": tune.grid_search([t.label for t in self.trials])},
                    tune_config=tune.TuneConfig(trial_dirname_creator=_trial_label, trial_name_creator=_trial_label),
                    run_config=tune.RunConfig(
                        name=EXPERIMENT, storage_path=str(self.out), verbose=self.verbose,
                        failure_config=tune.FailureConfig(max_failures=self.max_failures),
                    ),
                )
            results = tuner.fit()
        finally:
            if previous is not False:  # None: a handler not set from Python (Ray's core): the default
                signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
        errors = [f"{r.path}: {_last_line(r.error)}" for r in results if r.error is not None]
        if errors:
            raise SweepError(f"{len(errors)} of {len(self.trials)} trials failed (run the same command again to "
                             f"resume them): " + "; ".join(errors))
        unfinished = [t.label for t in self.trials if not self._finished(t.label)]
        if unfinished:  # no error, yet not done: Tune was stopped (SIGINT, or SIGTERM above)
            reached = {r.config.get("setting"): (r.metrics or {}).get("trials") for r in results}
            where = ", ".join(f"{label} at trial {reached.get(label, 0) or 0}" for label in unfinished)
            signum = received[0] if received else signal.SIGINT
            raise SweepInterrupted(
                f"stopped by {signal.Signals(signum).name}: {len(self.trials) - len(unfinished)} of {len(self.trials)} "
                f"settings finished ({where}, of {self.budget['max_trials']} per learner; each resumes from its last "
                f"checkpoint); no summary written", signum)
        return self.summary()

    def _finished(self, label: str) -> bool:
        """Whether the trial of ``label`` finished with this sweep's budget (its records written for it)."""
        return _records_budget(self.trial_folder(label) / RECORDS) == self.budget

    # ------------------------------------------------------------------ outputs
    def records(self) -> list[LearnerRecord]:
        """Every learner's record, trial after trial (as each finished trial saved them)."""
        records = []
        for t in self.trials:
            path = self.trial_folder(t.label) / RECORDS
            if not path.exists():
                raise SweepError(f"{path}: missing; the trial {t.label!r} has not finished (run the sweep again).")
            saved = _read_records(path)
            if saved.get("budget") != self.budget:
                raise SweepError(f"{path}: the trial {t.label!r} finished with the budget {saved.get('budget')}, not "
                                 f"{self.budget} (run the sweep again to continue it).")
            records.extend(saved["records"])
        return records

    def summary(self) -> str:
        """Writes ``out/summary.md`` over every learner of every trial (a row per setting) and returns it."""
        return write_summary(self.records(), self.out / "summary.md", config=self.config)
