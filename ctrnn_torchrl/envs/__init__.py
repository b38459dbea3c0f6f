"""The pendulum swing-up task of Arie et al. (2007), Sec. 3, and Gymnasium POMDPs, as TorchRL envs and transforms."""
from .gym import REWARD_RANGES, check_hide, gym_spec, make_gym_env
from .pendulum import SwingUpPendulumEnv, make_swingup_env, swingup_env_kwargs
from .transforms import AngleOnlyObservation, HideObservation

__all__ = [
    "REWARD_RANGES", "SwingUpPendulumEnv", "AngleOnlyObservation", "HideObservation", "check_hide", "gym_spec",
    "make_gym_env",
    "make_swingup_env", "swingup_env_kwargs",
]
