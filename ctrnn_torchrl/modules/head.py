"""Reading the CTRNN's output units as the paper does: predicted observation, value V, action U."""
from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["ActorCriticHead"]


class ActorCriticHead(TensorDictModuleBase):
    """Splits the CTRNN output vector into ``"state_value"``, ``"action"`` and a prediction.

    The paper's three output units are the predicted angle, the value ``V`` and
    the action ``U`` (Sec. 2.3, 3); ``U``'s activation in ``[0, 1]`` spans the
    torque range, ``action = low + (high - low) * O_U`` (``docs/readings.md``, the action mapping: ``4 O_U - 2``).

    Args:
        prediction_index, value_index, action_index: the output units
            (``prediction_index=None`` writes no prediction).
        prediction_size: the units of the prediction from ``prediction_index``
            (the observation's size, as :class:`~ctrnn_torchrl.objectives.CTRNNActorCriticLoss` reads them).
        low, high: the action range (default -2, 2 N·m).

    Keyword Args:
        in_key, prediction_key, value_key, action_key: the keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> head = ActorCriticHead()
        >>> td = head(TensorDict({"ctrnn_output": torch.tensor([[0.5, 0.8, 0.75]])}, [1]))
        >>> td["action"], td["state_value"]
        (tensor([[1.]]), tensor([[0.8000]]))
    """

    def __init__(
        self,
        prediction_index: int | None = 0,
        value_index: int = 1,
        action_index: int = 2,
        *,
        prediction_size: int = 1,
        low: float = -2.0,
        high: float = 2.0,
        in_key: NestedKey = "ctrnn_output",
        prediction_key: NestedKey = "predicted_observation",
        value_key: NestedKey = "state_value",
        action_key: NestedKey = "action",
    ) -> None:
        super().__init__()
        if not high > low:
            raise ValueError(f"high must exceed low, got [{low}, {high}].")
        # key -> (first unit, number of units)
        self.indices = {value_key: (value_index, 1), action_key: (action_index, 1)}
        if prediction_index is not None:
            self.indices[prediction_key] = (prediction_index, prediction_size)
        self.action_key, self.value_key = action_key, value_key
        self.prediction_key = prediction_key if prediction_index is not None else None
        self.low, self.high = low, high
        self.in_keys = [in_key]
        self.out_keys = list(self.indices)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = tensordict.get(self.in_keys[0])
        for key, (idx, size) in self.indices.items():
            unit = out[..., idx : idx + size]
            tensordict.set(key, self.low + (self.high - self.low) * unit if key == self.action_key else unit)
        return tensordict
