"""The run lifecycle every run of the package shares: its folder's lock, its files, its identity, signals, logs and CLI.

The swing-up learners (:mod:`ctrnn_torchrl.learners`) and the agents
(:mod:`ctrnn_torchrl.agents`) both stand on it; it imports neither.
"""
from .files import UnsafeFile, finite_json, load_file, non_finite, read_json, write_json
from .lock import FolderInUse, FolderLock
from .run import (
    LOGGERS, CheckpointError, CheckpointWriteError, RunInterrupted, RunMismatch, catch_stop_signals, check_logger,
    differences, rng_state, set_rng_state,
)

__all__ = [
    "LOGGERS", "CheckpointError", "CheckpointWriteError", "FolderInUse", "FolderLock", "RunInterrupted", "RunMismatch",
    "UnsafeFile", "catch_stop_signals", "check_logger", "differences", "finite_json", "load_file", "non_finite",
    "read_json", "rng_state", "set_rng_state", "write_json",
]
