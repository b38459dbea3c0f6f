"""The CTRNN actor-critic loss of Arie et al. (2007), Sec. 2.3 (Eqs. 12-13), trained by BPTT."""
from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey
from torch import nn

from torchrl.objectives import LossModule

from ..modules.cell import CTRNNCell
from ..modules.fused import stable_sigmoid
from .td import continuous_td_error, lambda_advantage

__all__ = ["CTRNNActorCriticLoss"]


def _per_learner(value, n_ens: int, name: str) -> torch.Tensor:
    """A number, or one value per learner ``[N]``, shaped to broadcast over ``[*E, B, T]``."""
    value = torch.as_tensor(value, dtype=torch.get_default_dtype())
    if value.dim() == 0:
        return value
    if n_ens == 0 or value.dim() != 1:
        raise ValueError(f"{name} must be a number, or one value per learner with an ensemble; got {tuple(value.shape)}.")
    return value.reshape(-1, 1, 1)


class CTRNNActorCriticLoss(LossModule):
    """Prediction, value (Eq. 12) and action (Eq. 13) losses of one CTRNN, by BPTT on whole trials.

    The network's outputs are the predicted next observation, the value ``V``
    and the action ``U_hat`` (indices configurable). For a batch of stored
    trials ``[B, T]`` (or ``[N, B, T]`` for ``N`` stacked learners, see
    ``ensemble_params``), the CTRNN is run in sequence mode over each whole
    trial from the reset state, and:

    * ``loss_prediction``: ``1/2 (O_pred[t] - obs[t+1])^2``;
    * ``loss_value``: ``1/2 (V[t] - V*[t])^2`` with ``V*[t] = V[t] + r_hat[t]``
      (Eq. 12, target detached) and ``r_hat`` the TD error of Eq. 5
      (:func:`~ctrnn_torchrl.objectives.continuous_td_error`);
    * ``loss_action``: ``1/2 sigma(phi r_hat[t]) (U_hat[t] - U_real[t])^2``,
      whose gradient is Eq. 13's error ``e(t)``; ``U_real`` is the executed
      (noisy) action mapped to output units, ``(a - low) / (high - low)``.

    Each loss is the mean over the valid (``mask``) steps of one learner,
    summed over learners, times its coefficient; padded steps contribute nothing.

    Args:
        network: a :class:`~ctrnn_torchrl.modules.CTRNNCell`, or a module with a
            ``cell`` attribute (:class:`~ctrnn_torchrl.modules.CTRNNModule`).

    Keyword Args:
        phi: the gain of Eq. 13 (default 50); a number or one per learner.
        tau_value: the value time constant of Eq. 2 in control steps (default 10);
            a number or one per learner.
        dt: the time step (default 1).
        action_low, action_high: the action range that the action output's
            ``[0, 1]`` spans (default -2, 2 N·m).
        prediction_coeff, value_coeff, action_coeff: loss weights.
        recompute_targets: if ``True`` (default), ``r_hat`` is computed from the
            current network's values; if ``False``, from the values stored at
            collection time (key ``value``). The paper does not say which.
        td_lambda: with ``td_lambda`` > 0, the TD(lambda) advantage
            (:func:`~ctrnn_torchrl.objectives.lambda_advantage`) stands for
            ``r_hat`` in the value target and in the gate (default 0: Eq. 5's
            ``r_hat``, TD(0)).
        prediction_index, value_index, action_index: output units; the
            prediction spans as many units as the observation has entries from
            ``prediction_index`` (``None`` disables the prediction loss).
        ensemble_params: stacked parameters of ``N`` learners
            (``TensorDict.from_modules(*cells, as_module=True)``); the batch then
            has a leading learner dim.
        fused: run BPTT through the hand-written backward (default; in the
            native kernels of :mod:`ctrnn_torchrl._native` where they are
            built, else :mod:`ctrnn_torchrl.modules.fused`) instead of autograd
            on the step loop; the same gradients, cheaper.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from ctrnn_torchrl.modules import CTRNNCell
        >>> cell = CTRNNCell(1, 10, 3, 3, feedback=(1, 2))
        >>> B, T = 2, 120
        >>> trials = TensorDict({
        ...     "observation": torch.rand(B, T, 1), ("next", "observation"): torch.rand(B, T, 1),
        ...     "action": torch.rand(B, T, 1) * 4 - 2, ("next", "reward"): torch.rand(B, T, 1),
        ...     "mask": torch.ones(B, T, dtype=torch.bool)}, [B, T])
        >>> loss = CTRNNActorCriticLoss(cell, phi=50.0, tau_value=10.0)
        >>> out = loss(trials)
        >>> sum(out[k] for k in ("loss_prediction", "loss_value", "loss_action")).backward()
        >>> cell.w_rec.grad is not None
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``loss.set_keys(name=key)``).

        Attributes:
            observation: network input. Defaults to ``"observation"``; the
                prediction target is ``("next", observation)``.
            action: executed action. Defaults to ``"action"``.
            reward: reward (read under ``"next"``). Defaults to ``"reward"``.
            mask: validity of each step. Defaults to ``"mask"``.
            value: the value stored at collection (used with
                ``recompute_targets=False``). Defaults to ``"state_value"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        mask: NestedKey = "mask"
        value: NestedKey = "state_value"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        network: nn.Module,
        *,
        phi: float | torch.Tensor = 50.0,
        tau_value: float | torch.Tensor = 10.0,
        dt: float = 1.0,
        action_low: float = -2.0,
        action_high: float = 2.0,
        prediction_coeff: float = 1.0,
        value_coeff: float = 1.0,
        action_coeff: float = 1.0,
        recompute_targets: bool = True,
        td_lambda: float = 0.0,
        prediction_index: int | None = 0,
        value_index: int = 1,
        action_index: int = 2,
        ensemble_params: TensorDictParams | None = None,
        fused: bool = True,
    ) -> None:
        super().__init__()
        cell = getattr(network, "cell", network)
        if not isinstance(cell, CTRNNCell):
            raise TypeError(f"network must be a CTRNNCell or hold one as .cell, got {type(network).__name__}.")
        for name, idx in (("value_index", value_index), ("action_index", action_index), ("prediction_index", prediction_index)):
            if idx is not None and not 0 <= idx < cell.output_size:
                raise ValueError(f"{name}={idx} is not an output unit (output_size={cell.output_size}).")
        if not action_high > action_low:
            raise ValueError(f"action_high must exceed action_low, got [{action_low}, {action_high}].")
        self.cell = cell
        self.ensemble_params = ensemble_params
        n_ens = 0 if ensemble_params is None else ensemble_params.batch_dims
        self.n_ens = n_ens
        self.register_buffer("phi", _per_learner(phi, n_ens, "phi"))
        self.register_buffer("tau_value", _per_learner(tau_value, n_ens, "tau_value"))
        if not bool(torch.all(self.tau_value > 0)):
            raise ValueError(f"tau_value must be positive, got {self.tau_value.flatten().tolist()}.")
        self.dt = dt
        self.action_low, self.action_high = float(action_low), float(action_high)
        self.prediction_coeff, self.value_coeff, self.action_coeff = prediction_coeff, value_coeff, action_coeff
        self.recompute_targets = recompute_targets
        if not 0.0 <= td_lambda <= 1.0:
            raise ValueError(f"td_lambda must lie in [0, 1], got {td_lambda}.")
        self.td_lambda = float(td_lambda)
        self.fused = fused
        self.prediction_index, self.value_index, self.action_index = prediction_index, value_index, action_index

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _params(self):
        if self.ensemble_params is None:
            return contextlib.nullcontext()
        return self.ensemble_params.to_module(self.cell)

    def _get(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"CTRNNActorCriticLoss needs the key {key!r} in the trials it is given.")
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Computes the three losses on a batch of whole trials ``[*E, B, T]``."""
        keys = self.tensor_keys
        if tensordict.batch_dims != self.n_ens + 2:
            raise ValueError(
                f"expected trials of batch shape {'[N, B, T]' if self.n_ens else '[B, T]'}, "
                f"got {tuple(tensordict.batch_size)}."
            )
        obs = self._get(tensordict, keys.observation)
        mask = self._get(tensordict, keys.mask).reshape(tensordict.batch_size)
        reward = self._get(tensordict, ("next", keys.reward)).squeeze(-1)
        action = self._get(tensordict, keys.action).squeeze(-1)
        lead = tensordict.batch_size[:-1]
        with self._params():
            # BPTT over whole trials from the reset state.
            # Trials without a valid step (padding) are skipped.
            out, _, _ = self.cell.scan(obs, obs.new_zeros(*lead, self.cell.state_size), fused=self.fused,
                                       active=mask.any(-1))
        value = out[..., self.value_index]
        maskf = mask.to(value.dtype)
        # Mean over each learner's valid steps (the last two dims), summed over learners.
        count = maskf.sum((-2, -1)).clamp_min(1.0)

        def mean(err):
            return ((err * maskf).sum((-2, -1)) / count).sum()

        stored = value.detach() if self.recompute_targets else self._get(tensordict, keys.value).squeeze(-1)
        td_error = continuous_td_error(stored, reward, mask, tau_value=self.tau_value, dt=self.dt)  # Eq. 5
        if self.td_lambda:  # TD(lambda): the advantage stands for r_hat
            td_error = lambda_advantage(td_error, mask, tau_value=self.tau_value, lmbda=self.td_lambda, dt=self.dt)
        value_target = stored + td_error  # Eq. 12
        u_real = (action - self.action_low) / (self.action_high - self.action_low)
        gate = stable_sigmoid(self.phi * td_error)  # Eq. 13 (no gradient: the TD error is a target)
        loss_value = mean(0.5 * (value - value_target) ** 2)
        loss_action = mean(0.5 * gate * (out[..., self.action_index] - u_real) ** 2)
        if self.prediction_index is None:
            loss_prediction = loss_value.new_zeros(())
        else:
            target = self._get(tensordict, ("next", keys.observation))
            pred = out[..., self.prediction_index : self.prediction_index + target.shape[-1]]
            loss_prediction = mean(0.5 * ((pred - target) ** 2).sum(-1))
        return TensorDict(
            {
                "loss_prediction": self.prediction_coeff * loss_prediction,
                "loss_value": self.value_coeff * loss_value,
                "loss_action": self.action_coeff * loss_action,
                "td_error": (td_error * maskf).sum() / maskf.sum().clamp_min(1.0),
                "value_max": (value.detach() * maskf).amax(),
            },
            batch_size=[],
        )
