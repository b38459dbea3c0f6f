"""Slices of trajectories from a :class:`~torchrl.data.SliceSampler`'s flat layout as a padded batch ``[S, L]`` with a mask.

torchrl >= 0.15's sampler does this itself (``output_layout="batch_time"``); this is for 0.14.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

__all__ = ["MASK_KEY", "pad_slices"]

#: Where :func:`pad_slices` writes which steps are real (TorchRL's key for it).
MASK_KEY = ("collector", "mask")


def pad_slices(sample: TensorDictBase, num_slices: int, slice_len: int) -> TensorDictBase:
    """``sample``'s slices, each padded with zeros to ``slice_len``, stacked as ``[num_slices, slice_len]``; ``("collector", "mask")`` marks the real steps.

    ``sample`` is a flat batch of consecutive slices as a
    :class:`~torchrl.data.SliceSampler` with ``strict_length=False`` returns it:
    each slice starts at a step marked ``"is_init"``, and a slice shorter than
    ``slice_len`` is a trajectory that ended sooner (a trial cut short by a
    termination). With ``strict_length=True`` such trajectories are never drawn
    at all; here they are kept, and the mask lets a loss drop the padding.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> init = torch.tensor([1, 0, 0, 1, 0], dtype=torch.bool).unsqueeze(-1)
        >>> flat = TensorDict({"observation": torch.arange(5.0).unsqueeze(-1), "is_init": init}, [5])
        >>> out = pad_slices(flat, 2, 3)
        >>> out["observation"].squeeze(-1).tolist(), out["collector", "mask"].tolist()
        ([[0.0, 1.0, 2.0], [3.0, 4.0, 0.0]], [[True, True, True], [True, True, False]])
    """
    if sample.ndim != 1:
        raise ValueError(f"pad_slices expects a flat sample of consecutive slices, got batch size {tuple(sample.shape)}.")
    if "is_init" not in sample.keys():
        raise KeyError("pad_slices: the sample has no 'is_init' entry marking each slice's first step "
                       "(SliceSampler writes it).")
    starts = sample.get("is_init").reshape(sample.shape[0], -1)[:, 0].nonzero().squeeze(-1)
    if starts.numel() != num_slices or (sample.shape[0] and starts[0] != 0):
        raise ValueError(f"pad_slices: expected {num_slices} slices, each starting at an 'is_init' step, "
                         f"found {starts.numel()} starts at {starts.tolist()[:8]}.")
    lengths = torch.diff(starts, append=torch.tensor([sample.shape[0]]))
    if (lengths > slice_len).any():
        raise ValueError(f"pad_slices: a slice is longer than slice_len={slice_len}: lengths {lengths.tolist()}.")
    mask = torch.arange(slice_len) < lengths.unsqueeze(-1)  # [S, L]
    if mask.all():  # no slice cut short (the usual batch): the sample is the batch, nothing to pad
        return sample.reshape(num_slices, slice_len).set(MASK_KEY, mask)
    index = torch.where(mask, starts.unsqueeze(-1) + torch.arange(slice_len), 0)
    out = sample[index.reshape(-1)].reshape(num_slices, slice_len)

    def zero_padding(x: torch.Tensor) -> torch.Tensor:
        m = mask.reshape(*mask.shape, *([1] * (x.ndim - 2)))
        return torch.where(m, x, torch.zeros((), dtype=x.dtype))

    out = out.apply(zero_padding)
    out.set(MASK_KEY, mask)
    return out
