"""The learning signals of Sec. 2.1 and 2.3: the continuous TD error and the actor-critic loss; recurrent SAC."""
from .actor_critic import CTRNNActorCriticLoss
from .recurrent_sac import RecurrentSACLoss
from .td import ContinuousTDEstimator, continuous_td_error, lambda_advantage

__all__ = ["ContinuousTDEstimator", "CTRNNActorCriticLoss", "RecurrentSACLoss", "continuous_td_error", "lambda_advantage"]
