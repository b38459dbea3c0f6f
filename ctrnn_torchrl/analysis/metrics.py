"""The success tests (the paper's noisy hold, and the stricter balance) and the analysis numbers.

See ``docs/readings.md`` ("Success") for why there are two tests: the paper's
hold (the last 2 s with ``r > 0.9``) passes a lucky noisy trial and a pendulum
hovering 25 degrees off upright; a *balance* asks the network itself, run
without noise, to keep the pendulum within 10 degrees of upright.
"""
from __future__ import annotations

import math

import torch

from .._constants import TRIAL_STEPS

__all__ = [
    "trial_mask", "is_hold", "is_balanced", "upright_error_deg", "pearson", "linear_r2", "value_max",
    "BALANCE_STEPS", "BALANCE_TOLERANCE_DEG", "ROBUST_STEPS", "ROBUST_LAST",
]

#: A balanced trial keeps the pendulum within :data:`BALANCE_TOLERANCE_DEG` of upright over its last 40 steps (2 s).
BALANCE_STEPS = 40
BALANCE_TOLERANCE_DEG = 10.0
#: A robust balance: a noise-free run of 400 steps (20 s) balanced over its last 300 (15 s).
ROBUST_STEPS = 400
ROBUST_LAST = 300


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
    max_steps: int = TRIAL_STEPS,
) -> torch.Tensor:
    """The paper's hold (``docs/readings.md``, "Success"): a full-length trial without over-rotation whose last ``last`` rewards exceed ``threshold``.

    Args:
        reward, mask, terminated: ``[..., T]``.

    Returns:
        a boolean ``[...]``.
    """
    full = mask.sum(-1) == max_steps
    clean = ~(terminated.bool() & mask).any(-1)
    tail = (reward[..., max_steps - last : max_steps] > threshold).all(-1)
    return full & clean & tail


def upright_error_deg(theta: torch.Tensor) -> torch.Tensor:
    """How far the pendulum is from upright, in degrees: ``180 - |theta wrapped to (-pi, pi]|``.

    ``theta = 0`` hangs down (Sec. 3), so upright is ``+-pi`` (and ``+-3 pi``, ...).

    Examples:
        >>> import math, torch
        >>> upright_error_deg(torch.tensor([math.pi, -math.pi, 0.0, 3 * math.pi - 0.1])).round(decimals=2)
        tensor([  0.0000,   0.0000, 180.0000,   5.7300])
    """
    theta = theta.double()
    wrapped = torch.remainder(theta + math.pi, 2 * math.pi) - math.pi  # [-pi, pi)
    return (180.0 - torch.rad2deg(wrapped.abs())).to(torch.get_default_dtype())


def is_balanced(
    theta: torch.Tensor,
    mask: torch.Tensor,
    terminated: torch.Tensor,
    *,
    last: int = BALANCE_STEPS,
    tolerance_deg: float = BALANCE_TOLERANCE_DEG,
    steps: int | None = None,
) -> torch.Tensor:
    """A balance: a full-length trial without over-rotation whose last ``last`` steps lie within ``tolerance_deg`` of upright.

    Over-rotation (``|theta| > 2 pi``) ends a trial with ``terminated`` set.
    The product's success test (``docs/readings.md``): run on a noise-free
    trial of the network from rest, it says the network itself swings the
    pendulum up and holds it; :func:`is_hold`, the paper's test, also passes
    lucky noisy trials and a pendulum hovering 25 degrees off upright.

    Args:
        theta: the true (unwrapped) angle after each step, ``[..., T]`` (``("next", "truth", "theta")``).
        mask: ``[..., T]``, true on the trial's own steps.
        terminated: ``[..., T]``, true where the trial over-rotated.

    Keyword Args:
        last: the steps at the end that must be upright (default 40, 2 s).
        tolerance_deg: the largest distance from upright, degrees (default 10).
        steps: the full trial length (default ``T``); a shorter trial is not balanced.

    Returns:
        a boolean ``[...]``.

    Examples:
        >>> import math, torch
        >>> T = 120
        >>> up = torch.full((T,), math.pi)           # upright all along
        >>> hover = torch.full((T,), math.pi - 0.4)  # 23 degrees short: r = 0.91, a "hold", not a balance
        >>> over = torch.linspace(0, 3 * math.pi, T)  # went over the top
        >>> theta = torch.stack([up, hover, over])
        >>> ok = torch.ones(3, T, dtype=torch.bool)
        >>> is_balanced(theta, ok, torch.zeros(3, T, dtype=torch.bool)).tolist()
        [True, False, False]
    """
    if theta.shape != mask.shape or theta.shape != terminated.shape:
        raise ValueError(
            f"theta, mask and terminated must have one shape [..., T], got {tuple(theta.shape)}, "
            f"{tuple(mask.shape)} and {tuple(terminated.shape)}."
        )
    steps = theta.shape[-1] if steps is None else steps
    if not 0 < last <= steps <= theta.shape[-1]:
        raise ValueError(f"need 0 < last <= steps <= T, got last={last}, steps={steps}, T={theta.shape[-1]}.")
    mask = mask.bool()
    full = mask[..., :steps].sum(-1) == steps
    clean = ~(terminated.bool() & mask).any(-1)
    tail = (upright_error_deg(theta[..., steps - last : steps]) <= tolerance_deg).all(-1)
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

    Reproducible to the bit (``metrics.json`` is, between identical runs): float64,
    modified Gram-Schmidt on the centred columns with exactly rounded sums
    (``math.fsum``), no BLAS or LAPACK, whose results change with the thread count
    (``torch.linalg.lstsq`` did, in the last digits). A column that adds no direction
    (constant, or a combination of the others to float64 precision) is left out,
    as ``lstsq``'s rank-revealing driver does. ``nan`` for a constant ``y``.

    Examples:
        >>> t = torch.linspace(0, 6, 120)
        >>> round(linear_r2(torch.stack([t.sin(), t.cos()], -1), 2 * t.sin() - t.cos() + 3), 12)
        1.0
        >>> linear_r2(torch.ones(120, 1), t) == 0.0  # a constant explains nothing
        True
    """
    columns = x.double().reshape(x.shape[0], -1).T.tolist()
    residual = _centred(y.double().reshape(-1).tolist())
    total = math.fsum(v * v for v in residual)
    if not total > 0:
        return math.nan
    tolerance = max(len(residual), len(columns) + 1) * 2.220446049250313e-16  # float64 eps, as lstsq's rcond
    basis: list[list[float]] = []
    for column in columns:
        q = _centred(column)
        size = math.sqrt(math.fsum(v * v for v in q))
        for b in basis:
            c = math.fsum(u * v for u, v in zip(b, q))
            q = [v - c * u for u, v in zip(b, q)]
        norm = math.sqrt(math.fsum(v * v for v in q))
        if not norm > tolerance * size:
            continue
        q = [v / norm for v in q]
        basis.append(q)
        c = math.fsum(u * v for u, v in zip(q, residual))
        residual = [v - c * u for u, v in zip(q, residual)]
    return 1.0 - math.fsum(v * v for v in residual) / total


def _centred(values: list[float]) -> list[float]:
    mean = math.fsum(values) / len(values)
    return [v - mean for v in values]


def value_max(value: torch.Tensor, mask: torch.Tensor) -> tuple[float, int]:
    """The largest predicted value of a trial and the step where it is reached."""
    v = torch.where(mask, value, torch.full_like(value, -torch.inf))
    step = int(v.argmax())
    return float(v[step]), step
