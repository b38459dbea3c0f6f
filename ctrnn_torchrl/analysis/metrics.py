"""The success test of SPEC §3 and the analysis numbers of SPEC §4."""
from __future__ import annotations

import torch

__all__ = ["trial_mask", "is_hold", "pearson", "linear_r2", "value_max"]


def trial_mask(done: torch.Tensor) -> torch.Tensor:
    """Steps that belong to a trial: up to and including its first ``done`` (``[..., T]``, time last)."""
    done = done.to(torch.int64)
    return (done.cumsum(-1) - done) == 0


def is_hold(
    reward: torch.Tensor,
    mask: torch.Tensor,
    terminated: torch.Tensor,
    *,
    last: int = 40,
    threshold: float = 0.9,
    max_steps: int = 120,
) -> torch.Tensor:
    """SPEC §3's hold: a full-length trial without over-rotation whose last ``last`` rewards exceed ``threshold``.

    Args:
        reward, mask, terminated: ``[..., T]``.

    Returns:
        a boolean ``[...]``.
    """
    full = mask.sum(-1) == max_steps
    clean = ~(terminated.bool() & mask).any(-1)
    tail = (reward[..., max_steps - last : max_steps] > threshold).all(-1)
    return full & clean & tail


def pearson(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Pearson r between ``x`` ``[T, k]`` (each column) and ``y`` ``[T]``; ``nan`` for a constant column."""
    x = x - x.mean(0)
    y = y - y.mean()
    return (x * y.unsqueeze(-1)).sum(0) / (x.norm(dim=0) * y.norm())


def linear_r2(x: torch.Tensor, y: torch.Tensor) -> float:
    """The share of ``y``'s variance ``[T]`` that a least-squares fit on ``x`` ``[T, k]`` (plus a bias) explains.

    How much of the hidden speed the network holds, spread over several units:
    ``linear_r2(context, theta_dot)`` where no one unit's :func:`pearson` r is high.
    """
    x, y = x.double(), y.double()
    design = torch.cat([x, torch.ones_like(y).unsqueeze(-1)], -1)
    fit = design @ torch.linalg.lstsq(design, y.unsqueeze(-1)).solution
    return 1.0 - float((y - fit.squeeze(-1)).var() / y.var())


def value_max(value: torch.Tensor, mask: torch.Tensor) -> tuple[float, int]:
    """The largest predicted value of a trial and the step where it is reached."""
    v = torch.where(mask, value, torch.full_like(value, -torch.inf))
    step = int(v.argmax())
    return float(v[step]), step
