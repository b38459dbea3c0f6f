"""Exploration noise correlated in time: one Ornstein-Uhlenbeck sequence per trial on the action output
(:class:`TrialOUNoise`, the paper's learner), and a squashed Gaussian policy sampled with OU noise in place
of white noise (:class:`OUTanhNormalSample`, SAC's collection).

See docs/readings.md, "What it leaves open, and our readings" (exploration noise).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, exploration_type

from .. import _native

__all__ = ["OUTanhNormalSample", "TrialOUNoise"]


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


class OUTanhNormalSample(TensorDictModuleBase):
    """Samples a ``TanhNormal`` policy with unit Ornstein-Uhlenbeck noise in place of white noise.

    A SAC actor's action is ``mid + half * tanh(loc + scale * eps)`` with ``eps``
    white, drawn afresh each step; at 20 Hz the pendulum filters such noise out
    (the finding :class:`TrialOUNoise` records for the paper's learner). Placed
    after the actor in the collecting policy, this module redraws the action
    with ``eps_t = a eps_{t-1} + sqrt(1 - a^2) xi_t`` (``a = exp(-1 / correlation_steps)``,
    ``xi`` white): each ``eps_t`` is still N(0, 1), so the action's distribution
    at every step is the policy's own, only correlated in time, as in Eberhard
    et al.'s colored-noise exploration for SAC. ``eps`` starts afresh (N(0, 1)) at
    ``is_init`` and lives in the tensordict as a recurrent state (``noise_key``,
    written to ``("next", noise_key)``; :meth:`make_tensordict_primer`). SAC is
    off-policy: the losses need no log-probability of the behaviour. Outside
    ``ExplorationType.RANDOM`` (a noise-free evaluation) the action is left as it is.

    The map is that of TorchRL's :class:`~torchrl.modules.TanhNormal` with its
    defaults (``tanh_loc=False``), as :func:`~ctrnn_torchrl.modules.tanh_actor` builds it.

    Args:
        low, high: the action box of the actor's ``TanhNormal``.
        correlation_steps: the noise's correlation time in steps (> 0).

    Keyword Args:
        loc_key, scale_key: the actor's ``TanhNormal`` parameters (``"loc"``, ``"scale"``).
        action_key: the action written (``"action"``).
        noise_key: the noise state (``"ou_eps"``).
        is_init_key: where a trial starts (``InitTracker``'s ``"is_init"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> sample = OUTanhNormalSample(-2.0, 2.0, correlation_steps=5.0)
        >>> td = TensorDict({"loc": torch.zeros(3, 1), "scale": torch.ones(3, 1), "ou_eps": torch.zeros(3, 1),
        ...                  "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3])
        >>> out = sample(td)
        >>> out["action"].abs().max() < 2, out["next", "ou_eps"].shape
        (tensor(True), torch.Size([3, 1]))
        >>> sample.make_tensordict_primer().primers["ou_eps"].shape
        torch.Size([1])
    """

    def __init__(
        self,
        low,
        high,
        correlation_steps: float = 5.0,
        *,
        loc_key: NestedKey = "loc",
        scale_key: NestedKey = "scale",
        action_key: NestedKey = "action",
        noise_key: str = "ou_eps",
        is_init_key: NestedKey = "is_init",
    ) -> None:
        super().__init__()
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if not (math.isfinite(correlation_steps) and correlation_steps > 0):
            raise ValueError(f"correlation_steps must be a finite number > 0, got {correlation_steps!r}.")
        if not (high > low).all():
            raise ValueError(f"need high > low, got low={low.tolist()}, high={high.tolist()}.")
        self.register_buffer("mid", (high + low) / 2)
        self.register_buffer("half_range", (high - low) / 2)
        self.correlation_steps = float(correlation_steps)
        self.decay = math.exp(-1.0 / correlation_steps)
        self.innovation = math.sqrt(1.0 - self.decay ** 2)  # keeps eps at unit variance
        self.in_keys = [loc_key, scale_key, noise_key, is_init_key]
        self.out_keys = [action_key, ("next", noise_key)]

    def make_tensordict_primer(self):
        """The :class:`~torchrl.envs.TensorDictPrimer` of the noise state (zeros of the action's size; redrawn at ``is_init``)."""
        from torchrl.data import Unbounded
        from torchrl.envs import TensorDictPrimer

        return TensorDictPrimer({self.in_keys[2]: Unbounded(shape=self.half_range.shape[-1:] or (1,))}, expand_specs=True)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return tensordict
        loc_key, scale_key, noise_key, init_key = self.in_keys
        loc, scale = tensordict.get(loc_key), tensordict.get(scale_key)
        fresh = torch.randn_like(loc)
        prev = tensordict.get(noise_key, None)
        if prev is None:
            eps = fresh
        else:
            eps = self.decay * prev + self.innovation * fresh
            init = tensordict.get(init_key, None)
            if init is not None:
                eps = torch.where(init.expand_as(eps), fresh, eps)
        tensordict.set(self.out_keys[0], self.mid + self.half_range * torch.tanh(loc + scale * eps))
        tensordict.set(self.out_keys[1], eps)
        return tensordict
