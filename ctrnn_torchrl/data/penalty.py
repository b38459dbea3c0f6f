"""The over-rotation penalty of Arie et al. (2007), Sec. 3."""
from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.utils import expand_as_right

__all__ = ["apply_failure_penalty"]


def apply_failure_penalty(
    trials: TensorDictBase,
    *,
    steps: int = 5,
    penalty: float = -1.0,
    reward_key: NestedKey = ("next", "reward"),
    terminated_key: NestedKey = ("next", "terminated"),
    mask_key: NestedKey = "mask",
) -> TensorDictBase:
    """Sets the reward of the last ``steps`` steps of every failed trial to ``penalty``.

    Sec. 3: "Upon such a failure [over-rotation], the trial was terminated
    with a reward r(t) = -1 for the last five time steps". A trial failed if
    its last valid step is terminated; its last ``steps`` valid steps (all of
    them if it is shorter) get ``penalty``. Other trials, and the padding
    after a trial's end, are unchanged.

    Works on one trial ``[T]`` or on a batch ``[..., T]`` (time is the last
    batch dimension) without a loop over steps or trials.

    Args:
        trials (TensorDictBase): the trials, with the reward (``[..., T]`` or
            ``[..., T, 1]``), the terminated flag and, optionally, the mask.

    Keyword Args:
        steps (int, optional): how many of the last steps are penalised. Defaults to ``5``.
        penalty (float, optional): the reward they get. Defaults to ``-1.0``.
        reward_key (NestedKey, optional): defaults to ``("next", "reward")``.
        terminated_key (NestedKey, optional): defaults to ``("next", "terminated")``.
        mask_key (NestedKey, optional): a bool mask of the trials' batch shape,
            ``True`` on the steps that belong to each trial. Without it, every
            step is valid. Defaults to ``"mask"``.

    Returns:
        a shallow copy of ``trials`` with a new reward tensor; ``trials`` is not modified.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from ctrnn_torchrl.data import apply_failure_penalty
        >>> terminated = torch.tensor([False, False, False, True]).unsqueeze(-1)
        >>> trial = TensorDict(
        ...     {"next": {"reward": torch.tensor([[0.1], [0.2], [0.3], [-1.0]]), "terminated": terminated}},
        ...     [4],
        ... )
        >>> apply_failure_penalty(trial, steps=2)["next", "reward"].squeeze(-1)
        tensor([ 0.1000,  0.2000, -1.0000, -1.0000])
    """
    if not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps must be a non-negative int, got steps={steps!r}.")
    if trials.batch_dims < 1:
        raise ValueError("apply_failure_penalty expects trials with a time dimension, got batch_size=[].")
    shape = trials.batch_size
    reward = _get(trials, reward_key)
    terminated = _get(trials, terminated_key)
    if terminated.shape[len(shape) :].numel() != 1:
        raise ValueError(
            f"The terminated flag {terminated_key!r} must have shape {tuple(shape)} or "
            f"{(*shape, 1)}, got {tuple(terminated.shape)}."
        )
    mask = trials.get(mask_key, None)
    if mask is None:
        mask = torch.ones(shape, dtype=torch.bool, device=reward.device)
    elif mask.dtype is not torch.bool or mask.shape != shape:
        raise ValueError(
            f"The mask {mask_key!r} must be a bool tensor of the trials' batch shape {tuple(shape)}, "
            f"got shape {tuple(mask.shape)} and dtype {mask.dtype}."
        )
    # Valid steps at or after each step: 1 on the last valid step, <= steps on the last `steps`.
    remaining = mask.flip(-1).cumsum(-1).flip(-1)
    failed = (terminated.reshape(shape).bool() & mask & (remaining == 1)).any(-1, keepdim=True)
    penalised = failed & mask & (remaining <= steps)
    penalised = expand_as_right(penalised, reward)
    out = trials.copy()
    out.set(reward_key, torch.where(penalised, torch.full_like(reward, penalty), reward))
    return out


def _get(trials: TensorDictBase, key: NestedKey) -> torch.Tensor:
    value = trials.get(key, None)
    if not isinstance(value, torch.Tensor):
        raise KeyError(
            f"The trials have no entry {key!r}; their keys are {', '.join(sorted(map(str, trials.keys(True, True))))}."
        )
    return value
