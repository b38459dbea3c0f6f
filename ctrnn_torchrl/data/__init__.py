"""The trial database (Sec. 2.4) and the failure penalty (Sec. 3) of Arie et al. (2007)."""
from .penalty import apply_failure_penalty
from .replay_buffers import ConsolidationReplayBuffer
from .writers import RewardThresholdWriter

__all__ = ["ConsolidationReplayBuffer", "RewardThresholdWriter", "apply_failure_penalty"]
