"""The trial database (Sec. 2.4) and the failure penalty (Sec. 3) of Arie et al. (2007); padded slices for sequence replay."""
from .penalty import apply_failure_penalty
from .replay_buffers import ConsolidationReplayBuffer
from .slices import MASK_KEY, pad_slices
from .writers import RewardThresholdWriter

__all__ = ["MASK_KEY", "ConsolidationReplayBuffer", "RewardThresholdWriter", "apply_failure_penalty", "pad_slices"]
