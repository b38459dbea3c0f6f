"""TorchRL's SAC loss on replayed sequences: the memories run outside the heads, once per sequence, with a burn-in.

:class:`RecurrentSACLoss` is :class:`~torchrl.objectives.SACLoss` (twin Q,
target critics, learnt entropy coefficient) whose actor and critic heads read
features that recurrent cores compute from a batch of slices ``[S, L]``
(e.g. a :class:`~torchrl.data.SliceSampler`'s). Each core runs once over the
``L + 1`` observations of a slice (its steps and the last next observation),
so the features of step ``t`` and of its next step come from one pass; the
critic core has a target copy, soft-updated with the heads' targets by
:class:`~torchrl.objectives.SoftUpdate`. Every slice starts from the zero state;
its first ``burn_in`` steps are run without gradient and only warm the state:
the losses are those of the steps after them.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictParams
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import SACLoss

from ..data.slices import MASK_KEY

if TYPE_CHECKING:
    from torchrl.data import Bounded

__all__ = ["RecurrentSACLoss", "sb3_target_entropy", "scan_core", "state_keys"]


def state_keys(core: TensorDictModuleBase) -> list:
    """The recurrent-state keys a core reads (its ``in_keys`` but the input and ``"is_init"``)."""
    return [k for k in core.in_keys[1:] if k != "is_init"]


def _zero_states(core, seq: TensorDictBase) -> None:
    """Writes zero states of ``core``'s shapes into ``seq`` (``[S, T]``), from its primer's specs."""
    keys = state_keys(core)
    if not keys:
        return
    specs = core.make_tensordict_primer().primers
    for key in keys:
        seq.set(key, torch.zeros(*seq.shape, *specs[key].shape, dtype=specs[key].dtype))


def scan_core(core, seq: TensorDictBase, burn_in: int = 0) -> torch.Tensor:
    """``core``'s features over the sequences ``seq`` (``[S, T]``, from its zero state), without the first ``burn_in`` steps.

    The burn-in steps run under ``no_grad``; the rest starts from the state they
    leave, so no gradient reaches them. Returns ``[S, T - burn_in, features]``.
    """
    keys = state_keys(core)
    out_key = core.out_keys[0]
    with set_recurrent_mode(True):
        if not burn_in:
            return core(seq.clone(False)).get(out_key)
        with torch.no_grad():
            warm = core(seq[:, :burn_in].clone(False))
        rest = seq[:, burn_in:].clone(False)
        for key in keys:
            state = warm.get(("next", key))[:, -1]
            rest.set(key, torch.cat([state.unsqueeze(1), rest.get(key)[:, 1:]], 1))
        rest.set("is_init", torch.zeros_like(rest.get("is_init")))  # within one trajectory: carry the warmed state
        return core(rest).get(out_key)


class RecurrentSACLoss(SACLoss):
    """SAC on slices of trajectories, with a recurrent actor core and a recurrent critic core shared by the twin Q heads.

    ``actor_network`` and ``qvalue_network`` are SAC's actor and Q network over
    the *features*: the actor reads ``actor_core``'s output key, the Q network
    that of ``critic_core`` and ``"action"``. The loss takes a batch of slices
    ``[S, L]`` whose steps are consecutive within one trajectory (a
    :class:`~torchrl.data.SliceSampler` batch reshaped), runs the cores over
    each slice from the zero state (the first ``burn_in`` steps without
    gradient), writes the features of every step and of its next step, and
    returns SACLoss's losses over the steps after the burn-in (and, where the
    batch has ``("collector", "mask")``, as :func:`~ctrnn_torchrl.data.pad_slices`
    writes it for slices cut short by a termination, over its real steps). The critic
    core's target copy (``target_critic_core_params``) gives the next features
    of the target, and the actor loss sees the critic's features detached, so
    the critic core learns from the Q loss alone.

    Args:
        actor_network: ``ProbabilisticActor`` reading the actor core's features.
        qvalue_network: the Q network reading the critic core's features and the action.

    Keyword Args:
        actor_core: the actor's recurrent core (reads ``"observation"`` and ``"is_init"``).
        critic_core: the critics' recurrent core.
        burn_in: steps at the start of each slice that only warm the state (``< L``).
        **kwargs: :class:`~torchrl.objectives.SACLoss` keyword arguments
            (``num_qvalue_nets``, ``loss_function``, ``alpha_init``, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule as Mod
        >>> from torch import nn
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> from ctrnn_torchrl.modules.cores import make_core
        >>> actor_core, critic_core = make_core("ctrnn", 1, 8, prefix="actor"), make_core("ctrnn", 1, 8, prefix="q")
        >>> from torchrl.data import Bounded
        >>> actor = ProbabilisticActor(Mod(nn.Sequential(nn.Linear(8, 2), NormalParamExtractor()), ["actor_embed"],
        ...                                ["loc", "scale"]), in_keys=["loc", "scale"], distribution_class=TanhNormal,
        ...                            spec=Bounded(-1.0, 1.0, shape=(1,)))
        >>> class Q(nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.net = nn.Linear(9, 1)
        ...     def forward(self, embed, action):
        ...         return self.net(torch.cat([embed, action], -1))
        >>> qvalue = Mod(Q(), ["q_embed", "action"], ["state_action_value"])
        >>> loss = RecurrentSACLoss(actor, qvalue, actor_core=actor_core, critic_core=critic_core, burn_in=2)
        >>> S, L = 3, 6
        >>> batch = TensorDict({"observation": torch.rand(S, L, 1), "action": torch.rand(S, L, 1) * 2 - 1,
        ...                     "is_init": torch.zeros(S, L, 1, dtype=torch.bool),
        ...                     "next": {"observation": torch.rand(S, L, 1), "reward": torch.rand(S, L, 1),
        ...                              "done": torch.zeros(S, L, 1, dtype=torch.bool),
        ...                              "terminated": torch.zeros(S, L, 1, dtype=torch.bool),
        ...                              "is_init": torch.zeros(S, L, 1, dtype=torch.bool)}}, [S, L])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_qvalue']
    """

    critic_core: TensorDictModuleBase
    critic_core_params: TensorDictParams
    target_critic_core_params: TensorDictParams

    def __init__(self, actor_network, qvalue_network, *, actor_core, critic_core, burn_in: int = 0, **kwargs):
        if not isinstance(burn_in, int) or isinstance(burn_in, bool) or burn_in < 0:
            raise ValueError(f"burn_in must be an integer >= 0, got {burn_in!r}.")
        super().__init__(actor_network, qvalue_network, **kwargs)
        self.burn_in = burn_in
        self.actor_core = actor_core
        self.convert_to_functional(critic_core, "critic_core", create_target_params=True)

    def _sequence(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The ``L + 1`` observations of each slice, from the zero state at its first step."""
        # o_0 and then each step's next observation: o_{t+1} of the last real step of a padded slice too
        nxt = tensordict.get("next")
        obs = torch.cat([tensordict.get("observation")[:, :1], nxt.get("observation")], 1)
        is_init = torch.cat([tensordict.get("is_init")[:, :1], nxt.get("is_init")], 1).clone()
        is_init[:, 0] = True
        seq = TensorDict({"observation": obs, "is_init": is_init}, batch_size=obs.shape[:2])
        for core in (self.actor_core, self.critic_core):
            _zero_states(core, seq)
        return seq

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.ndim != 2:
            raise ValueError(f"RecurrentSACLoss expects a batch of slices [S, L], got batch size {tuple(tensordict.shape)}.")
        if not 0 <= self.burn_in < tensordict.shape[1]:
            raise ValueError(f"burn_in={self.burn_in} must be below the slice length {tensordict.shape[1]}.")
        b = self.burn_in
        seq = self._sequence(tensordict)
        actor = scan_core(self.actor_core, seq, b)
        with self.critic_core_params.to_module(self.critic_core):
            critic = scan_core(self.critic_core, seq, b)
        # The target carries no gradient at all: one pass over each whole slice gives the burn-in's state and the
        # rest. .data: tensordict 0.14's to_module, on leaving, turns the entries of the TensorDict it swapped in
        # into Parameters that require grad (SoftUpdate then refuses them); a detached view leaves them be
        with torch.no_grad(), self.target_critic_core_params.data.to_module(self.critic_core):
            target = scan_core(self.critic_core, seq)[:, b:]
        a_key, q_key = self.actor_core.out_keys[0], self.critic_core.out_keys[0]
        td = tensordict[:, b:].clone(False)
        td.set(a_key, actor[:, :-1])
        td.set(("next", a_key), actor[:, 1:].detach())
        td.set(q_key, critic[:, :-1])
        td.set(("next", q_key), target[:, 1:])
        self._q_key = q_key
        if MASK_KEY in td.keys(True):  # padded slices (data.pad_slices): the losses of the real steps only
            mask = td.get(MASK_KEY)
            if not mask.any():
                raise ValueError(f"RecurrentSACLoss: no real step after the burn-in of {b} in this batch ({MASK_KEY}).")
            td = td.exclude(MASK_KEY)[mask]
        return super().forward(td)

    def actor_loss(self, tensordict: TensorDictBase):
        # The actor's loss reads Q through detached critic features: the critic core learns from the Q loss alone.
        td = tensordict.clone(False)
        td.set(self._q_key, td.get(self._q_key).detach())
        return super().actor_loss(td)


def sb3_target_entropy(spec: Bounded) -> float:
    """sb3's SAC target entropy, ``-dim(A)`` on the action box scaled to ``[-1, 1]``, in the nats of ``spec``'s box.

    TorchRL's ``TanhNormal`` on ``[low, high]`` scores the entropy on the box, ``sum(log((high - low) / 2))``
    nats above sb3's ``[-1, 1]``.

    Examples:
        >>> from torchrl.data import Bounded
        >>> round(sb3_target_entropy(Bounded(-2.0, 2.0, shape=(1,))), 4)  # -1 + log 2
        -0.3069
    """
    half = (spec.space.high - spec.space.low) / 2
    return float(-half.numel() + half.log().sum())
