"""The CTRNN of Sec. 2.2 as a torch module and as a TensorDict module."""
from .cell import CTRNNCell

__all__ = ["CTRNNCell"]
