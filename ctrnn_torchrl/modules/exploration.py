"""Exploration noise on the action output: one Ornstein-Uhlenbeck sequence per trial.

See docs/readings.md, "What it leaves open, and our readings" (exploration noise).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from .. import _native

__all__ = ["TrialOUNoise"]


class TrialOUNoise(TensorDictModuleBase):
    """Adds a pre-drawn Ornstein-Uhlenbeck noise sequence to the action, indexed by the step count.

    The paper adds "a random noise signal" to the action output (Sec. 2.3)
    without saying which; this project found white noise at 20 Hz filtered out by the
    pendulum and OU noise with a ~5-step correlation to work. Unlike TorchRL's
    ``OrnsteinUhlenbeckProcessModule`` (global RNG, per-frame annealing), the
    whole trial's noise is drawn at :meth:`resample` from one
    :class:`torch.Generator` per entry of the first batch dim, so that each of
    ``N`` batched learners gets exactly the noise a single learner with the
    same seed would (with ``batch_size=(N, K)``, learner ``k``'s generator
    draws its ``K`` trials' sequences, one after the other).

    Args:
        max_steps: the trial length (the noise sequence length).
        batch_size: the env batch shape (``()`` for one env, ``(N,)`` for ``N``,
            ``(N, K)`` for ``K`` trials of each of ``N`` learners).
        correlation_steps: the OU correlation time in steps (default 5).
        low, high: the action bounds the noisy action is clamped to.

    Keyword Args:
        action_key: the action (default ``"action"``).
        step_count_key: the step index within the trial (``StepCounter``'s
            ``"step_count"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> noise = TrialOUNoise(120, (2,), low=-2.0, high=2.0)
        >>> noise.resample(torch.tensor([0.4, 0.4]), [torch.Generator().manual_seed(s) for s in (0, 1)])
        >>> td = TensorDict({"action": torch.zeros(2, 1), "step_count": torch.zeros(2, 1, dtype=torch.int64)}, [2])
        >>> noise(td)["action"].shape
        torch.Size([2, 1])
    """

    def __init__(
        self,
        max_steps: int,
        batch_size: Sequence[int] = (),
        *,
        correlation_steps: float = 5.0,
        low: float = -2.0,
        high: float = 2.0,
        action_key: NestedKey = "action",
        step_count_key: NestedKey = "step_count",
    ) -> None:
        super().__init__()
        if max_steps < 1 or not correlation_steps > 0 or not high > low:
            raise ValueError(
                f"need max_steps >= 1, correlation_steps > 0 and high > low; got {max_steps}, "
                f"{correlation_steps}, [{low}, {high}]."
            )
        self.batch_size = torch.Size(batch_size)
        self.decay = math.exp(-1.0 / correlation_steps)
        self.low, self.high = low, high
        self.in_keys = [action_key, step_count_key]
        self.out_keys = [action_key]
        self.register_buffer("noise", torch.zeros(*self.batch_size, max_steps))

    def resample(self, sigma: torch.Tensor | float, generators: Sequence[torch.Generator]) -> None:
        """Draws the next trial's noise: stationary OU with std ``sigma`` in action units.

        ``sigma`` is a number, one value per entry of the first batch dim, or
        one per trial (of shape ``batch_size``);
        ``generators`` holds one generator per entry of the first batch dim.
        """
        lead, rest = (self.batch_size[0], self.batch_size[1:]) if self.batch_size else (1, ())
        if len(generators) != lead:
            raise ValueError(
                f"need one generator per entry of the first batch dim ({lead} of batch_size "
                f"{tuple(self.batch_size)}), got {len(generators)}."
            )
        steps = self.noise.shape[-1]
        eps = torch.stack([torch.randn(*rest, steps, generator=g) for g in generators]).reshape(self.noise.shape)
        a = self.decay
        scale = math.sqrt(1.0 - a * a)
        x = torch.empty_like(eps)
        lib = _native.library()
        if lib is not None and eps.dtype == torch.float32:  # the same recursion in one native loop
            eps = eps.contiguous()
            lib.ou_filter_f32(eps.numel() // steps, steps, _native.ptr(eps), a, scale, _native.ptr(x))
        else:
            x[..., 0] = eps[..., 0]
            for t in range(1, steps):  # x[t] = a x[t-1] + sqrt(1 - a^2) eps[t], unit stationary variance
                x[..., t] = a * x[..., t - 1] + scale * eps[..., t]
        sigma = torch.as_tensor(sigma, dtype=x.dtype)
        if sigma.dim() == len(self.batch_size) and sigma.dim() > 1:  # one std per trial, batch_size
            sigma = sigma.reshape(*self.batch_size, 1)
        elif sigma.dim():
            sigma = sigma.reshape(*self.batch_size[:1], *[1] * len(rest), 1)
        self.noise.copy_(x * sigma)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action_key, step_key = self.in_keys
        step = tensordict.get(step_key).clamp_max(self.noise.shape[-1] - 1)
        noise = torch.gather(self.noise.expand(*tensordict.batch_size, -1), -1, step.reshape(*tensordict.batch_size, 1))
        action = tensordict.get(action_key)
        tensordict.set(action_key, (action + noise.to(action.dtype)).clamp(self.low, self.high))
        return tensordict
