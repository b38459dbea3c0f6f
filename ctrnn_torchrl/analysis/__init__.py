"""Metrics and the paper's figures."""
from .metrics import is_hold, pearson, trial_mask, value_max

__all__ = ["is_hold", "pearson", "trial_mask", "value_max"]
