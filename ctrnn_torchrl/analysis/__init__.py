"""Metrics and the paper's figures."""
from .memory import pulse_retention
from .metrics import is_hold, pearson, trial_mask, value_max

__all__ = ["is_hold", "pearson", "pulse_retention", "trial_mask", "value_max"]
