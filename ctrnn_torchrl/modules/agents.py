"""The agents' actors as buildable pieces: a memory core, an MLP head, and what turns its output into an action.

:func:`tanh_actor` is SAC's: a ``TanhNormal`` over the action box, made twice
over the same head: the policy that acts on observations (core + head) and the
head alone over the core's features, which
:class:`~ctrnn_torchrl.objectives.recurrent_sac.RecurrentSACLoss` scores.
:func:`mean_actor` is PPO's actor run noise-free: the observation normalised as
in training, the core, one hidden layer, and the Gaussian's mean (a box action)
or the likeliest choice (a discrete one). :func:`policy_from_spec` rebuilds
either from the small dict a policy file keeps
(:func:`~ctrnn_torchrl.modules.save_agent_policy`), so that a trained actor
loads without the recipe that trained it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torch.distributions import Categorical as CategoricalDist
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.modules import MLP, IndependentNormal, OneHotCategorical, ProbabilisticActor, TanhNormal
from torchrl.modules.models.exploration import gSDEModule

from .cores import make_core

__all__ = ["ACTIVATIONS", "NormalizeObservation", "PPOActor", "QHead", "actor_from_spec", "mean_actor", "policy_from_spec",
           "ppo_actor", "primers_of", "tanh_actor"]

#: The heads' activations by name.
ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}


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


def primers_of(module) -> list:
    """The recurrent states' primers of ``module``'s cores, as a list for ``append_transform`` (none for an MLP)."""
    from torchrl.modules.utils import get_primers_from_module

    primer = get_primers_from_module(module, warn=False)
    return [] if primer is None else [primer]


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
    """The policy :func:`tanh_actor` builds for ``spec`` (``kind``, ``obs_size``, ``hidden``, ``head``, ``low``, ``high``,
    ``settings`` of the core (``ctrnn`` in files of earlier versions); ``obs_to_heads``)."""
    core = make_core(spec["kind"], int(spec["obs_size"]), int(spec["hidden"]), prefix="actor",
                     settings=spec.get("settings", spec.get("ctrnn")))
    skip = {"skip_key": "observation", "skip_size": int(spec["obs_size"])} if spec.get("obs_to_heads") else {}
    return tanh_actor(core, int(spec["hidden"]), int(spec["head"]), spec["low"], spec["high"], **skip)[0]


class NormalizeObservation(nn.Module):
    """``(x - loc) / scale``: an observation normalisation frozen into a module (a policy file carries it).

    Examples:
        >>> norm = NormalizeObservation([1.0, 0.0], [2.0, 1.0])
        >>> norm(torch.tensor([3.0, 1.0]))
        tensor([1., 1.])
    """

    def __init__(self, loc, scale) -> None:
        super().__init__()
        self.register_buffer("loc", torch.as_tensor(loc, dtype=torch.float32).clone())
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32).clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.loc) / self.scale

    @staticmethod
    def of_vecnorm(vecnorm, key="observation") -> dict:
        """``{"loc", "scale"}`` of TorchRL's ``VecNormV2`` (``decay=1``: no bias correction) on ``key``, as lists."""
        loc, second = vecnorm._loc[key], vecnorm._var[key]
        return {"loc": loc.tolist(), "scale": (second - loc.pow(2)).sqrt().clamp_min(vecnorm.eps).tolist()}


def _argmax(logits: torch.Tensor, one_hot: bool) -> torch.Tensor:
    index = logits.argmax(-1)
    return torch.nn.functional.one_hot(index, logits.shape[-1]).to(torch.int64) if one_hot else index


def mean_actor(core, features: int, units: int, n_actions: int, *, activation: str = "relu", action: str = "box",
               obs_norm: dict | None = None, latent=None, out=None) -> TensorDictSequential:
    """PPO's actor, noise-free: ``[normalise] -> core -> one hidden layer -> the mean (box) or the argmax (discrete)``.

    Args:
        core: the actor's memory (reads ``"observation"``).
        features: ``core``'s output size; ``units``: the hidden layer's.
        n_actions: the action's size (box) or the number of choices (discrete).

    Keyword Args:
        activation: the hidden layer's (:data:`ACTIVATIONS`).
        action: ``"box"`` (writes the Gaussian's mean, ``"loc"``, as ``"action"``), ``"onehot"`` or
            ``"categorical"`` (the likeliest choice, one-hot or as an index).
        obs_norm: ``{"loc", "scale"}`` of the training's observation normalisation (frozen), or ``None``.
        latent, out: the trained hidden layer and output ``Linear`` to use (default: new ones).

    Examples:
        >>> from ctrnn_torchrl.modules.cores import make_core
        >>> policy = mean_actor(make_core("gru", 2, 8, prefix="actor"), 8, 16, 1, obs_norm={"loc": [0, 0], "scale": [1, 2]})
        >>> policy.out_keys[-1]
        'action'
    """
    if action not in ("box", "onehot", "categorical"):
        raise ValueError(f"action must be 'box', 'onehot' or 'categorical', got {action!r}.")
    latent = latent if latent is not None else MLP(in_features=features, out_features=units, num_cells=[],
                                                   activation_class=ACTIVATIONS[activation], activate_last_layer=True)
    out = out if out is not None else nn.Linear(units, n_actions)
    modules = []
    if obs_norm is not None:
        norm = NormalizeObservation(obs_norm["loc"], obs_norm["scale"])
        modules.append(TensorDictModule(norm, [core.in_keys[0]], [core.in_keys[0]]))
    modules += [core, TensorDictModule(latent, [core.out_keys[0]], ["actor_latent"])]
    if action == "box":
        modules.append(TensorDictModule(out, ["actor_latent"], ["action"]))
    else:
        modules += [TensorDictModule(out, ["actor_latent"], ["logits"]),
                    TensorDictModule(lambda x: _argmax(x, action == "onehot"), ["logits"], ["action"])]
    return TensorDictSequential(*modules)


def policy_from_spec(spec: dict):
    """The noise-free policy a policy file's ``spec`` describes: PPO's :func:`mean_actor` (``spec["policy"] == "mean"``)
    or SAC's :func:`tanh_actor` (the default, :func:`actor_from_spec`)."""
    if spec.get("policy", "tanh") == "tanh":
        return actor_from_spec(spec)
    if spec["policy"] != "mean":
        raise ValueError(f"unknown policy kind {spec['policy']!r} (known: 'tanh', 'mean').")
    core = make_core(spec["kind"], int(spec["obs_size"]), int(spec["hidden"]), prefix="actor", settings=spec.get("settings"))
    return mean_actor(core, int(spec["hidden"]), int(spec["head"]), int(spec["n_actions"]),
                      activation=spec["activation"], action=spec["action"], obs_norm=spec.get("obs_norm"))


@dataclass
class PPOActor:
    """What :func:`ppo_actor` builds: the acting ``policy``, its twin the loss scores, and their parts."""

    policy: ProbabilisticActor
    loss_actor: ProbabilisticActor
    latent: TensorDictModule
    out: TensorDictModule
    action: str  # "box", "onehot" or "categorical"
    n_actions: int


def ppo_actor(core, features: int, units: int, spec, *, activation: str = "relu", gsde: int = 0,
              log_std_init: float = 0.0) -> PPOActor:
    """rl-baselines3-zoo's recurrent PPO actor on ``core``: one hidden layer, then a Gaussian or a categorical.

    A box action is an ``IndependentNormal`` whose std is state-independent, or, with ``gsde`` > 0, gSDE's
    (state-dependent noise on the detached hidden layer, sb3's ``learn_features=False``; the env needs
    TorchRL's ``gSDENoise`` primer, and ``gSDEResample(gsde)`` to redraw it as sb3's ``sde_sample_freq``
    does). The acting policy's gSDE module writes the noisy action; the loss actor is the same modules with
    that output moved aside, so that the loss scores the stored action under the current distribution. A
    discrete action is a categorical (one-hot for a ``OneHot`` spec).

    Examples:
        >>> from torchrl.data import Bounded
        >>> from ctrnn_torchrl.modules.cores import make_core
        >>> actor = ppo_actor(make_core("gru", 2, 8, prefix="actor"), 8, 16, Bounded(-2.0, 2.0, shape=(1,)), gsde=4)
        >>> actor.action, actor.policy.out_keys[-2:]
        ('box', ['action', 'action_log_prob'])
    """
    latent = TensorDictModule(MLP(in_features=features, out_features=units, num_cells=[],
                                  activation_class=ACTIVATIONS[activation], activate_last_layer=True),
                              [core.out_keys[0]], ["actor_latent"])
    if isinstance(spec, Bounded):
        n = spec.shape[-1]
        out = TensorDictModule(nn.Linear(units, n), ["actor_latent"], ["loc"])
        if gsde:
            noise = gSDEModule(n, units)
            with torch.no_grad():  # sb3's std = exp(log_std_init) per entry; TorchRL's = softplus(log_sigma)
                noise.log_sigma.fill_(math.log(math.expm1(math.exp(log_std_init))))
            detach = TensorDictModule(lambda x: x.detach(), ["actor_latent"], ["actor_latent_sde"])
            keys = ["loc", "actor_latent_sde", "_eps_gSDE"]
            act = TensorDictModule(noise, keys, ["loc", "scale", "action", "_eps_gSDE"])
            score = TensorDictModule(noise, keys, ["loc", "scale", "_gsde_action", "_gsde_eps"])
            acting, scoring = [core, latent, out, detach, act], [core, latent, out, detach, score]
        else:
            scale = TensorDictModule(AddStateIndependentNormalScale(n, init_value=log_std_init), ["loc"], ["loc", "scale"])
            acting = scoring = [core, latent, out, scale]
        dist_keys, dist, action = ["loc", "scale"], IndependentNormal, "box"
    elif isinstance(spec, (OneHot, Categorical)):
        n = spec.space.n
        out = TensorDictModule(nn.Linear(units, n), ["actor_latent"], ["logits"])
        acting = scoring = [core, latent, out]
        dist_keys = ["logits"]
        dist, action = (OneHotCategorical, "onehot") if isinstance(spec, OneHot) else (CategoricalDist, "categorical")
    else:
        raise ValueError(f"PPO's actor takes a box or a discrete action, got {type(spec).__name__}.")

    def actor(modules):
        return ProbabilisticActor(TensorDictSequential(*modules), in_keys=dist_keys, spec=spec,
                                  distribution_class=dist, return_log_prob=True)

    return PPOActor(actor(acting), actor(scoring), latent, out, action, n)
