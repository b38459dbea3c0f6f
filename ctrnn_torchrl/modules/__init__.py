"""The CTRNN of Sec. 2.2 as a torch module and as a TensorDict module."""
from .cell import CTRNNCell
from .ctrnn import CTRNNModule
from .exploration import TrialOUNoise
from .head import ActorCriticHead
from .policy import load_policy, save_agent_policy, save_policy

__all__ = ["ActorCriticHead", "CTRNNCell", "CTRNNModule", "TrialOUNoise", "load_policy", "save_agent_policy", "save_policy"]
