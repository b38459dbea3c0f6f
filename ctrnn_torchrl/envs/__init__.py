"""The pendulum swing-up task of Arie et al. (2007), Sec. 3, and Gymnasium POMDPs, as TorchRL envs and transforms."""
from .gym import REWARD_RANGES, check_hide, gym_spec, make_gym_env
from .pendulum import SwingUpPendulumEnv, make_swingup_env, swingup_env_kwargs
from .pomdp import SWINGUP, DiscountedReturnScaling, episode_steps, gSDEResample, make_task_env
from .transforms import AngleOnlyObservation, HideObservation, last_action_transforms

__all__ = [
    "REWARD_RANGES", "SWINGUP", "SwingUpPendulumEnv", "AngleOnlyObservation", "DiscountedReturnScaling",
    "HideObservation", "check_hide", "episode_steps", "gSDEResample", "gym_spec", "make_gym_env", "make_swingup_env",
    "last_action_transforms", "make_task_env", "swingup_env_kwargs",
]
