"""The continuous-time TD error of Doya (1996) as used by Arie et al. (2007), Eq. 5."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["continuous_td_error", "lambda_advantage", "ContinuousTDEstimator"]


def continuous_td_error(
    value: torch.Tensor,
    reward: torch.Tensor,
    mask: torch.Tensor,
    *,
    tau_value: float | torch.Tensor = 10.0,
    dt: float = 1.0,
) -> torch.Tensor:
    """TD error ``r_hat`` over whole trials (Eq. 5), time on the last dim.

    ``r_hat[t] = (1 - dt/tau) * V[t+1] + (dt/tau) * r[t] - V[t]``, where
    ``V[t]`` is the value the network outputs after seeing observation ``t``
    and ``r[t]`` the reward of the state that the action of step ``t`` leads
    to (TorchRL's ``("next", "reward")``). ``V[t+1]`` is taken as 0 past the
    last valid step: the value is the reward still to come *within the trial*
    (the paper's Sec. 4 reading), so a trial's end, by time-out or by
    over-rotation, is terminal.

    This is Eq. 5 with the paper's ``V(t - dt)`` read as the value being
    corrected (``V[t]`` here) and ``V(t)`` as its successor: read literally,
    with the correction applied to the later value, Eq. 12 diverges (``docs/readings.md``, the time alignment of Eqs. 5, 12 and 13).

    Args:
        value: ``[..., T]`` values.
        reward: ``[..., T]`` rewards.
        mask: ``[..., T]`` booleans, true on the steps of the trial (padding false).
        tau_value: the value time constant ``tau`` of Eq. 2, in control steps;
            a number or a tensor broadcastable to ``value`` (e.g. ``[N, 1, 1]``
            for one value per learner of an ensemble).
        dt: the time step (paper: 1 control step).

    Returns:
        ``r_hat`` ``[..., T]``, zero on padded steps.
    """
    mask = mask.to(value.dtype)
    k = dt / torch.as_tensor(tau_value, dtype=value.dtype, device=value.device)
    value = value * mask
    next_value = torch.nn.functional.pad(value[..., 1:], (0, 1))
    return ((1.0 - k) * next_value + k * reward * mask - value) * mask


def lambda_advantage(
    td_error: torch.Tensor,
    mask: torch.Tensor,
    *,
    tau_value: float | torch.Tensor = 10.0,
    lmbda: float = 0.0,
    dt: float = 1.0,
) -> torch.Tensor:
    """The TD(lambda) advantage of whole trials from their TD errors (Eq. 5), time on the last dim.

    ``A[t] = r_hat[t] + (1 - dt/tau) * lmbda * A[t+1]``, with ``A = 0`` past the
    trial's last valid step: the lambda-return of Eq. 2's discounted reward
    (discount ``1 - dt/tau``, rewards scaled by ``dt/tau``) less ``V[t]``, so
    that ``V[t] + A[t]`` is the TD(lambda) target of ``V[t]``. ``lmbda = 0``
    gives ``r_hat`` back (TD(0), Eqs. 5 and 12 as the paper has them);
    ``lmbda = 1`` the discounted reward still to come in the trial less ``V[t]``.

    Args:
        td_error: ``[..., T]`` TD errors (:func:`continuous_td_error`), zero on padding.
        mask: ``[..., T]`` booleans, true on the steps of the trial.
        tau_value: as in :func:`continuous_td_error`; a tensor broadcastable to ``td_error``.
        lmbda: lambda, in ``[0, 1]``.
        dt: the time step.

    Examples:
        >>> import torch
        >>> r_hat = torch.tensor([0.1, 0.2, 0.4, 9.0])
        >>> lambda_advantage(r_hat, torch.tensor([True, True, True, False]), tau_value=2.0, lmbda=0.5)
        tensor([0.1750, 0.3000, 0.4000, 0.0000])
    """
    if not 0.0 <= lmbda <= 1.0:
        raise ValueError(f"lmbda must lie in [0, 1], got {lmbda}.")
    maskf = mask.to(td_error.dtype)
    td_error = td_error * maskf
    if lmbda == 0.0:
        return td_error
    decay = (1.0 - dt / torch.as_tensor(tau_value, dtype=td_error.dtype, device=td_error.device)) * lmbda
    decay = decay.expand(td_error.shape)
    steps = [None] * td_error.shape[-1]
    after = torch.zeros_like(td_error[..., 0])
    for t in reversed(range(td_error.shape[-1])):
        after = (td_error[..., t] + decay[..., t] * after) * maskf[..., t]
        steps[t] = after
    return torch.stack(steps, -1)


class ContinuousTDEstimator(TensorDictModuleBase):
    """Writes the TD error of Eq. 5 and the value target of Eq. 12 for whole trials.

    Input: a tensordict of trials with batch dims ``[..., T]`` (time last, as
    TorchRL rollouts), holding the network's value ``V[t]``, the reward
    ``("next", "reward")`` and a validity mask (``"mask"``; absent means every
    step is valid). Output: ``"td_error"`` ``r_hat[t]`` (Eq. 5) and
    ``"value_target"`` ``V*[t] = V[t] + r_hat[t]`` (Eq. 12), both shaped like
    the value. Alignment: ``r_hat[t] = (1 - dt/tau) V[t+1] + (dt/tau) r[t] - V[t]``
    with ``V[T] = 0`` after the last valid step (see :func:`continuous_td_error`).
    This makes ``V*`` ordinary TD(0) with discount ``1 - dt/tau`` on rewards
    scaled by ``dt/tau``, so ``V`` stays in ``[0, 1]`` for rewards in ``[0, 1]``.

    Args:
        tau_value: the value time constant of Eq. 2, in control steps (default 10).
        dt: the time step (default 1).

    Keyword Args:
        value_key, reward_key, mask_key, td_error_key, value_target_key: the keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"state_value": torch.tensor([[0.1], [0.2], [0.4]]),
        ...                  ("next", "reward"): torch.tensor([[0.0], [0.5], [1.0]])}, [3])
        >>> ContinuousTDEstimator(tau_value=2.0)(td)["td_error"].squeeze(-1)
        tensor([0.0000, 0.2500, 0.1000])
    """

    def __init__(
        self,
        tau_value: float = 10.0,
        dt: float = 1.0,
        *,
        value_key: NestedKey = "state_value",
        reward_key: NestedKey = ("next", "reward"),
        mask_key: NestedKey = "mask",
        td_error_key: NestedKey = "td_error",
        value_target_key: NestedKey = "value_target",
    ) -> None:
        super().__init__()
        if not tau_value > 0 or not dt > 0:
            raise ValueError(f"tau_value and dt must be positive, got tau_value={tau_value}, dt={dt}.")
        self.tau_value = tau_value
        self.dt = dt
        self.mask_key = mask_key
        self.in_keys = [value_key, reward_key, mask_key]
        self.out_keys = [td_error_key, value_target_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        value_key, reward_key, mask_key = self.in_keys
        value, reward = tensordict.get(value_key, None), tensordict.get(reward_key, None)
        for key, tensor in ((value_key, value), (reward_key, reward)):
            if tensor is None:
                raise KeyError(f"ContinuousTDEstimator needs the key {key!r} in its input.")
        if value.shape[-1:] != (1,) or value.shape[:-1] != tensordict.batch_size:
            raise ValueError(
                f"{value_key!r} must have shape batch + (1,) = {tuple(tensordict.batch_size) + (1,)}, "
                f"got {tuple(value.shape)}."
            )
        mask = tensordict.get(mask_key, None)
        if mask is None:
            mask = torch.ones(tensordict.batch_size, dtype=torch.bool, device=value.device)
        td_error = continuous_td_error(
            value.squeeze(-1), reward.squeeze(-1), mask.reshape(tensordict.batch_size), tau_value=self.tau_value, dt=self.dt
        )  # Eq. 5
        tensordict.set(self.out_keys[0], td_error.unsqueeze(-1))
        tensordict.set(self.out_keys[1], (value.squeeze(-1) + td_error).unsqueeze(-1))  # Eq. 12
        return tensordict
