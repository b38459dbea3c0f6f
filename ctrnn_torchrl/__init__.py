"""ctrnn-torchrl: the CTRNN actor-critic of Arie et al. (2007) as TorchRL components.

The names below are :mod:`ctrnn_torchrl.modules`' (``from ctrnn_torchrl import CTRNNModule``),
loaded when first used: ``import ctrnn_torchrl`` alone does not import torch.
"""
from typing import TYPE_CHECKING

from ._version import __version__

if TYPE_CHECKING:  # what a type checker sees; at run time the same names come from __getattr__, when first used
    from .modules import (  # noqa: F401 - in __all__, through _MODULES_ALL
        ActorCriticHead, CTRNNCell, CTRNNModule, OUTanhNormalSample, QHead, TrialOUNoise, load_policy, make_core,
        register_core, save_agent_policy, save_policy, tanh_actor,
    )

#: What ``from ctrnn_torchrl import *`` gives: :mod:`ctrnn_torchrl.modules`' public names.
_MODULES_ALL = (
    "ActorCriticHead", "CTRNNCell", "CTRNNModule", "OUTanhNormalSample", "QHead", "TrialOUNoise", "load_policy",
    "make_core", "register_core", "save_agent_policy", "save_policy", "tanh_actor",
)
__all__ = ["__version__", *_MODULES_ALL]


def __getattr__(name: str):
    if name in _MODULES_ALL:
        from . import modules

        return getattr(modules, name)
    raise AttributeError(f"module 'ctrnn_torchrl' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_MODULES_ALL))
