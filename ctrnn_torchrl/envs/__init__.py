"""The pendulum swing-up task of Arie et al. (2007), Sec. 3, as TorchRL envs and transforms."""
from .pendulum import SwingUpPendulumEnv, make_swingup_env
from .transforms import AngleOnlyObservation, HideObservation

__all__ = ["SwingUpPendulumEnv", "AngleOnlyObservation", "HideObservation", "make_swingup_env"]
