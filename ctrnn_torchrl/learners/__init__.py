"""The swing-up learner of Sec. 2.3-2.4 and 3, many at once."""
from .batched import BatchedLearners
from .config import PER_LEARNER, PRESETS, LearnerConfig
from .run import CheckpointError, RunMismatch, SwingUpRun

__all__ = ["BatchedLearners", "CheckpointError", "LearnerConfig", "PER_LEARNER", "PRESETS", "RunMismatch", "SwingUpRun"]
