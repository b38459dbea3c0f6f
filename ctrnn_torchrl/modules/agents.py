"""The SAC recipe's actor as a buildable piece: a memory core, an MLP head and a ``TanhNormal`` over the action box.

:func:`tanh_actor` makes it twice over the same head: the policy that acts on
observations (core + head) and the head alone over the core's features, which
:class:`~ctrnn_torchrl.objectives.recurrent_sac.RecurrentSACLoss` scores.
:func:`actor_from_spec` rebuilds the policy from the small dict a policy file
keeps (:func:`~ctrnn_torchrl.modules.save_agent_policy`), so that a trained
actor loads without the recipe.
"""
from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor, TanhNormal

from .cores import make_core

__all__ = ["QHead", "actor_from_spec", "tanh_actor"]


class QHead(nn.Module):
    """``Q(features, action)``: two hidden layers of ``units`` (ReLU) on a core's features and the action.

    ``n_features`` counts every input but the action: ``Q(features, observation,
    action)`` with ``n_features`` = features + observation size reads the
    observation beside the memory's features.

    Examples:
        >>> q = QHead(8, 1, 16)
        >>> q(torch.zeros(5, 8), torch.zeros(5, 1)).shape
        torch.Size([5, 1])
    """

    def __init__(self, n_features: int, n_action: int, units: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n_features + n_action, units), nn.ReLU(), nn.Linear(units, units),
                                 nn.ReLU(), nn.Linear(units, 1))

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        """``Q`` of the inputs concatenated on the last dim (the features, any other inputs, the action last)."""
        return self.net(torch.cat(inputs, -1))


def _concat(*inputs: torch.Tensor) -> torch.Tensor:
    return torch.cat(inputs, -1)


def tanh_actor(core, features: int, units: int, low, high, *,
               skip_key=None, skip_size: int = 0) -> tuple[ProbabilisticActor, ProbabilisticActor]:
    """``(policy, head)``: ``core`` then two hidden layers of ``units`` (ReLU) to a ``TanhNormal`` on ``[low, high]``.

    ``policy`` reads what ``core`` reads and writes ``"action"``; ``head`` is the
    same modules past the core, reading its output key. Both share every parameter.
    With ``skip_key`` (e.g. ``"observation"``, ``skip_size`` entries) the head
    reads that entry beside the core's features (``"actor_head_in"``, their
    concatenation): the current observation besides the memory, as the
    recurrent agents of Ni et al.'s pomdp-baselines feed their heads.

    Examples:
        >>> from ctrnn_torchrl.modules.cores import make_core
        >>> policy, head = tanh_actor(make_core("gru", 1, 8, prefix="actor"), 8, 16, -2.0, 2.0)
        >>> head.in_keys
        ['actor_embed']
        >>> sorted(tanh_actor(make_core("gru", 1, 8, prefix="actor"), 8, 16, -2.0, 2.0,
        ...                   skip_key="observation", skip_size=1)[1].in_keys)
        ['actor_embed', 'observation']
    """
    low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
    n = max(low.numel(), high.numel())
    spec = Bounded(low.expand(n).clone(), high.expand(n).clone(), shape=(n,))
    mlp = nn.Sequential(nn.Linear(features + (skip_size if skip_key is not None else 0), units), nn.ReLU(),
                        nn.Linear(units, units), nn.ReLU(), nn.Linear(units, 2 * n), NormalParamExtractor())
    if skip_key is None:
        modules = [TensorDictModule(mlp, [core.out_keys[0]], ["loc", "scale"])]
    else:
        modules = [TensorDictModule(_concat, [core.out_keys[0], skip_key], ["actor_head_in"]),
                   TensorDictModule(mlp, ["actor_head_in"], ["loc", "scale"])]

    def actor(*modules):
        return ProbabilisticActor(TensorDictSequential(*modules), in_keys=["loc", "scale"], spec=spec,
                                  distribution_class=TanhNormal,
                                  distribution_kwargs={"low": spec.space.low, "high": spec.space.high})

    return actor(core, *modules), actor(*modules)


def actor_from_spec(spec: dict) -> ProbabilisticActor:
    """The policy :func:`tanh_actor` builds for ``spec`` (``kind``, ``obs_size``, ``hidden``, ``head``, ``low``, ``high``, ``ctrnn``; ``obs_to_heads``)."""
    core = make_core(spec["kind"], int(spec["obs_size"]), int(spec["hidden"]), prefix="actor",
                     ctrnn=spec.get("ctrnn"))
    skip = {"skip_key": "observation", "skip_size": int(spec["obs_size"])} if spec.get("obs_to_heads") else {}
    return tanh_actor(core, int(spec["hidden"]), int(spec["head"]), spec["low"], spec["high"], **skip)[0]
