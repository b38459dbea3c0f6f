"""ctrnn-torchrl: the CTRNN actor-critic of Arie et al. (2007) as TorchRL components."""
from .modules import *  # noqa: F401,F403
from .modules import __all__ as _modules_all

__all__ = [*_modules_all]
