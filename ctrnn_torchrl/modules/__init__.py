"""The CTRNN of Sec. 2.2 as a torch module and as a TensorDict module; the cores and heads of other agents."""
from .agents import QHead, tanh_actor
from .cell import CTRNNCell
from .cores import make_core, register_core
from .ctrnn import CTRNNModule
from .exploration import OUTanhNormalSample, TrialOUNoise
from .head import ActorCriticHead
from .policy import load_policy, save_agent_policy, save_policy

__all__ = [
    "ActorCriticHead", "CTRNNCell", "CTRNNModule", "OUTanhNormalSample", "QHead", "TrialOUNoise", "load_policy", "make_core", "register_core", "save_agent_policy",
    "save_policy", "tanh_actor",
]
