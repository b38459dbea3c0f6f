"""What every run of the package shares between its start and its end: its identity, its signals, its logs, its RNG.

A run (the swing-up learners' :class:`~ctrnn_torchrl.learners.SwingUpRun`, an
agent's :class:`~ctrnn_torchrl.agents.AgentRun`) lives in a folder: one process
at a time (:class:`~ctrnn_torchrl.lifecycle.FolderLock`), a checkpoint written
atomically, read back without running code
(:func:`~ctrnn_torchrl.lifecycle.load_file`) and refused, naming each
difference (:func:`differences`), when the command asks for other settings.
SIGINT and SIGTERM ask it to stop at the next boundary (:func:`catch_stop_signals`);
its TorchRL logs are part of its state (:func:`logger_state`,
:func:`make_logger`), rewritten from the checkpoint on a resume so that every
step is in them once; and every RNG it draws from is saved with it
(:func:`rng_state`).
"""
from __future__ import annotations

import importlib.util
import os
import random
import signal
import sys
from pathlib import Path
from typing import Callable

import torch

from .._io import WriteError

__all__ = [
    "CheckpointError", "CheckpointWriteError", "LOGGERS", "LOGGER_PACKAGES", "RunInterrupted", "RunMismatch",
    "catch_stop_signals", "check_logger", "close_logger", "differences", "logger_state", "make_logger",
    "rewrite_csv", "rng_state", "set_rng_state",
]

#: The TorchRL logger backends a run writes to (``torchrl.record.loggers.get_logger``).
LOGGERS = ("csv", "tensorboard", "wandb", "mlflow")
#: The package each backend needs beyond torchrl (mlflow: ``mlflow`` or ``mlflow-skinny``).
LOGGER_PACKAGES = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


class RunMismatch(ValueError):
    """A checkpoint holds a run of other seeds or settings than the ones asked for."""


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read as a run of this package."""


class CheckpointWriteError(WriteError):
    """A checkpoint that could not be written (a full disk, ...): the previous one is left as it was, no ``.tmp``."""


class RunInterrupted(Exception):
    """SIGINT or SIGTERM (``signum``) stopped a run between two of its outputs."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.signum = signum


def differences(saved: dict, asked: dict, *, top: tuple = ("seeds", "names", "overrides")) -> list[str]:
    """Each field where two run specs differ, as ``name: checkpoint X, command Y``.

    ``top`` are compared whole; the ``"config"`` mappings field by field (a
    field the command no longer has is named once, as a checkpoint of an earlier version).

    Examples:
        >>> differences({"seeds": [0], "config": {"lr": 0.1}}, {"seeds": [0], "config": {"lr": 0.2}})
        ['lr: checkpoint 0.1, command 0.2']
    """
    out = []
    for key in top:
        if saved.get(key) != asked.get(key):
            out.append(f"{key}: checkpoint {saved.get(key)}, command {asked.get(key)}")
    a, b = saved.get("config", {}), asked.get("config", {})
    gone = sorted(set(a) - set(b))
    if gone:  # a checkpoint of an earlier version, with settings this one no longer has
        out.append(f"settings this version of ctrnn-torchrl no longer has: {', '.join(gone)} (the checkpoint was "
                   f"written by an earlier version; resume it with that one)")
    for field in sorted(set(b) | (set(a) - set(gone))):
        if a.get(field, "<absent>") != b.get(field, "<absent>"):
            out.append(f"{field}: checkpoint {a.get(field, '<absent>')!r}, command {b.get(field, '<absent>')!r}")
    return out


def catch_stop_signals(stop: Callable[[int], None]) -> Callable[[], None]:
    """SIGINT and SIGTERM call ``stop(signum)``; a second one raises ``KeyboardInterrupt``. Returns the undo.

    Only from the main thread (elsewhere, e.g. in a Ray worker, nothing is installed).
    """
    received: list[int] = []

    def handler(signum, frame):
        if received:  # a second signal: out now
            raise KeyboardInterrupt
        received.append(signum)
        stop(signum)

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread
            pass

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, signal.SIG_DFL if old is None else old)  # None: one set outside Python

    return restore


# ----------------------------------------------------------------------------- loggers


def check_logger(logger: str, n_learners: int = 1) -> None:
    """A one-line error if the backend ``logger`` cannot log a run of ``n_learners`` here.

    ``ValueError`` for an unknown backend, or mlflow with more than one learner
    (TorchRL's ``MLFlowLogger`` logs to the process's one active mlflow run);
    ``ImportError`` naming the package to install if it is missing.
    """
    if logger not in LOGGERS:
        raise ValueError(f"logger must be one of {LOGGERS}, got {logger!r}.")
    package = LOGGER_PACKAGES[logger]
    if package is not None and importlib.util.find_spec(package) is None:
        raise ImportError(f"the {logger} logger needs the package {package!r}, which is not installed "
                          f"(pip install {package}).")
    if logger == "mlflow" and n_learners > 1:
        raise ValueError(f"the mlflow logger logs one learner per process (TorchRL's MLFlowLogger writes to "
                         f"mlflow's one active run), got {n_learners} learners: use csv, tensorboard or wandb.")


def make_logger(kind: str, log_dir: str | os.PathLike, name: str, state: dict | None = None):
    """A TorchRL logger (``get_logger``) writing to ``log_dir/name``, restored from ``state`` (:func:`logger_state`).

    A restored CSV log is rewritten from its scalars (:func:`rewrite_csv`): the
    files hold every step of the state once, whatever an earlier process
    appended after it. TensorBoard keeps no state but its folder: a resumed
    one is a new events file in the same folder.
    """
    from torchrl.record.loggers import get_logger

    kwargs = {}
    if kind == "wandb":  # offline, one wandb run per name: a second wandb.init in a process finishes the first
        kwargs["wandb_kwargs"] = {"mode": "offline", "project": "ctrnn-torchrl", "reinit": "create_new"}
    if kind == "mlflow":  # mlflow >= 3.10 refuses the file: store get_logger points it at
        os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
    if state is not None and kind in ("csv", "wandb"):
        state = {**state, "log_dir": str(log_dir), "exp_name": name}  # this folder's, wherever it was written
        logger = get_logger(kind, str(log_dir), name, state_dict=state, **kwargs)
        if kind == "csv":
            rewrite_csv(logger)
        return logger
    return get_logger(kind, str(log_dir), name, **kwargs)


def logger_state(logger) -> dict:
    """What a checkpoint keeps of a logger: its ``state_dict`` without paths (a moved folder resumes into itself)."""
    return {**logger.state_dict(), "log_dir": "logs"}


def rewrite_csv(logger) -> None:
    """Rewrites a TorchRL ``CSVLogger``'s files from its scalars (restored from a checkpoint), atomically."""
    exp = logger.experiment
    for fd in list(exp.files.values()):
        fd.close()
    exp.files.clear()
    folder = Path(exp.log_dir) / "scalars"
    folder.mkdir(parents=True, exist_ok=True)
    names = set(exp.scalars)
    for path in folder.glob("*.csv"):
        if path.stem not in names:
            path.unlink()
    for name, rows in exp.scalars.items():
        path = folder / f"{name}.csv"
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(f"{step},{float(value)}\n" for step, value in rows))
        os.replace(tmp, path)


def close_logger(logger) -> None:
    """Closes a logger's files and run (a no-op for what is closed already)."""
    exp = getattr(logger, "experiment", None)
    for fd in list(getattr(exp, "files", {}).values()):
        try:
            fd.close()
        except Exception:  # noqa: BLE001
            pass
    if hasattr(exp, "files"):
        exp.files.clear()
    for name in ("close", "finish"):
        fn = getattr(exp, name, None)
        if callable(fn):
            try:
                fn()
            except Exception:  # noqa: BLE001
                pass
    mlflow = sys.modules.get("mlflow")
    if mlflow is not None and isinstance(exp, mlflow.ActiveRun):
        mlflow.end_run()  # the process's one active run: a later run here starts its own


# ----------------------------------------------------------------------------- random number generators


def rng_state() -> dict:
    """The state of every global RNG a run draws from (torch's, NumPy's, Python's), as plain tensors and values.

    Examples:
        >>> state = rng_state()
        >>> a = torch.rand(2)
        >>> set_rng_state(state)
        >>> torch.equal(a, torch.rand(2))
        True
    """
    import numpy as np

    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached": float(cached)},
            "python": {"version": version, "internal": list(internal), "gauss": gauss}}


def set_rng_state(state: dict) -> None:
    """Restores :func:`rng_state`'s generators."""
    import numpy as np

    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))
