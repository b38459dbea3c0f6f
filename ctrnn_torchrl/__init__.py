"""ctrnn-torchrl: the CTRNN actor-critic of Arie et al. (2007) as TorchRL components."""
from ._version import __version__
from .modules import *  # noqa: F401,F403
from .modules import __all__ as _modules_all

__all__ = ["__version__", *_modules_all]
