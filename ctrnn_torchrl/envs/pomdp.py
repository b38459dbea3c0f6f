"""The tasks of the PPO and SAC recipes as TorchRL envs: a Gymnasium id with entries hidden, or the swing-up; and their normalisations.

``make_task_env("Pendulum-v1", 4, hide=[2], seed=0)`` and
``make_task_env("swingup", 16, seed=0)`` build the same kind of batched env
(``"observation"``, ``"is_init"``, ``"step_count"``, the task's own
``"episode_reward"``), so that an agent's code does not depend on the task.
:class:`DiscountedReturnScaling` and :class:`gSDEResample` are the two pieces
of rl-baselines3-zoo's PPO settings that TorchRL has no transform for
(observation normalisation is TorchRL's :class:`~torchrl.envs.VecNormV2`).
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, InitTracker, RewardSum, StepCounter, Transform, TransformedEnv

from .._constants import TRIAL_STEPS
from .gym import EPISODE_LIMITS, gym_spec, make_gym_env
from .memory import CUE_TASKS, CueMemoryEnv
from .pendulum import make_swingup_env
from .transforms import ObservationNoise, last_action_transforms

__all__ = ["DEFAULT_HIDE", "SWINGUP", "DiscountedReturnScaling", "episode_steps", "gSDEResample", "library_task",
           "make_task_env"]

#: The entries hidden when a recipe is given no --hide: the velocities (rl-zoo's MaskVelocityWrapper; Acrobot's
#: two angular velocities; LunarLander's x, y and angular velocities).
DEFAULT_HIDE = {"Pendulum-v1": [2], "CartPole-v1": [1, 3], "MountainCarContinuous-v0": [1], "Acrobot-v1": [4, 5],
                "LunarLanderContinuous-v3": [2, 3, 5]}

#: The task name of the paper's swing-up from the angle alone (120-step trials from rest).
SWINGUP = "swingup"


def episode_steps(task: str) -> int:
    """The task's episode length: its time limit (the swing-up: 120 steps; a cue task: its delay + 1)."""
    if task == SWINGUP:
        return TRIAL_STEPS
    if task in CUE_TASKS:
        return CUE_TASKS[task] + 1
    spec = gym_spec(task)
    return spec.max_episode_steps or EPISODE_LIMITS.get(spec.id, 1000)


def library_task(task: str) -> bool:
    """Whether ``task`` is one of the library's own envs (the swing-up, a cue task), not a Gymnasium id."""
    return task == SWINGUP or task in CUE_TASKS


def make_task_env(task: str, num_envs: int, *, hide: Sequence[int] = (), seed: int | None = None,
                  full_observation: bool = False, radians: bool = False, last_action: bool = False,
                  noise: float = 0.0, noise_seed: int | None = None, action: str = "discrete") -> TransformedEnv:
    """``num_envs`` copies of ``task`` as one env of batch ``(num_envs,)``, env ``k`` seeded ``seed + k``.

    ``task`` is :data:`SWINGUP` (:func:`~ctrnn_torchrl.envs.make_swingup_env`:
    the angle alone in ``[0, 1]``, reward in ``[0, 1]``, the truth under
    ``("truth", ...)``; with ``full_observation`` the speed too, the fully
    observed reference; with ``radians`` in rad and rad/s, centred), a cue task
    of :data:`~ctrnn_torchrl.envs.memory.CUE_TASKS` (``"cue10"``, ``"cue50"``:
    :class:`~ctrnn_torchrl.envs.memory.CueMemoryEnv`, its ``action`` discrete or
    box; ``full_observation``: the cue seen throughout) or a Gymnasium id
    (:func:`~ctrnn_torchrl.envs.make_gym_env` with the entries ``hide`` removed,
    on the task's own scales; an observation that is not a box one-hot encoded
    and flattened). With ``last_action`` the previous action is appended to the
    observation (zero at a reset;
    :func:`~ctrnn_torchrl.envs.transforms.last_action_transforms`); with
    ``noise`` > 0 what is seen carries Gaussian noise of that std
    (:class:`~ctrnn_torchrl.envs.transforms.ObservationNoise`, seeded by
    ``noise_seed``, else ``seed``). All end with ``RewardSum``
    (``"episode_reward"``, the task's own reward).

    Examples:
        >>> env = make_task_env("Pendulum-v1", 2, hide=[2], seed=0)
        >>> env.observation_spec["observation"].shape, "episode_reward" in env.observation_spec.keys()
        (torch.Size([2, 2]), True)
        >>> make_task_env("swingup", 3, seed=0).observation_spec["observation"].shape
        torch.Size([3, 1])
        >>> make_task_env("FrozenLake-v1", 2, seed=0).observation_spec["observation"].shape  # Discrete(16), one-hot
        torch.Size([2, 16])
        >>> make_task_env("cue10", 4, seed=0).rollout(20)["next", "done"].shape  # 11-step episodes
        torch.Size([4, 11, 1])
    """
    if task == SWINGUP:
        if hide:
            raise ValueError("hide: the swing-up observes the angle alone already.")
        env = make_swingup_env(num_envs, full_observation=full_observation, radians=radians, last_action=last_action)
        if seed is not None:
            env.set_seed(seed)
    elif task in CUE_TASKS:
        if hide or radians:
            raise ValueError(f"hide and radians are not {task}'s: it observes its cue, then zeros.")
        env = TransformedEnv(CueMemoryEnv(CUE_TASKS[task], batch_size=num_envs, action=action,
                                          full_observation=full_observation, seed=seed),
                             Compose(StepCounter(CUE_TASKS[task] + 1), InitTracker()))
    else:
        if full_observation or radians:
            raise ValueError("full_observation and radians are the swing-up's; a Gymnasium task shows what hide leaves.")
        env = make_gym_env(task, num_envs, hide=list(hide), seeds=seed)
    if last_action and task != SWINGUP:
        for t in last_action_transforms():
            env.append_transform(t)
    if noise:
        env.append_transform(ObservationNoise(noise, seed=noise_seed if noise_seed is not None else (seed or 0)))
    if "episode_reward" not in env.observation_spec.keys():
        env.append_transform(RewardSum())
    return env


class DiscountedReturnScaling(Transform):
    """Divides the reward by the running std of the discounted return, as Stable-Baselines3's ``VecNormalize`` does.

    Per env it keeps ``R <- gamma R + r`` (zeroed where an episode ends), folds
    the batch of ``R`` into running moments (all envs, all steps weighed alike),
    and writes ``clip(r / sqrt(var(R) + eps), -clip, clip)``. The reward is
    scaled, not centred: a task that pays for survival (CartPole) keeps its sign.
    The statistics live in buffers (``state_dict``); :meth:`freeze` stops their updates.

    Args:
        gamma: the discount of the return (the agent's).
        eps: added to the variance. Defaults to ``1e-8``.
        clip: the bound of the scaled reward. Defaults to ``10``.
        in_key: the reward key. Defaults to ``"reward"``.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> scaling = DiscountedReturnScaling(gamma=0.98)
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), scaling)
        >>> rollout = env.rollout(8)  # CartPole pays 1 a step: positive rewards, divided by std(R) <= clip
        >>> bool((rollout["next", "reward"] > 0).all() and (rollout["next", "reward"] <= 10).all())
        True
        >>> round(scaling.count.item())  # the returns folded into the moments so far, one a step
        8
    """

    def __init__(self, gamma: float, *, eps: float = 1e-8, clip: float = 10.0, in_key="reward"):
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must lie in [0, 1], got {gamma!r}.")
        super().__init__(in_keys=[in_key], out_keys=[in_key])
        self.gamma, self.eps, self.clip = float(gamma), float(eps), float(clip)
        self.frozen = False
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("var", torch.ones((), dtype=torch.float64))
        self.returns: torch.Tensor | None = None

    def freeze(self) -> "DiscountedReturnScaling":
        self.frozen = True
        return self

    def _update(self, x: torch.Tensor) -> None:
        x = x.to(torch.float64).flatten()
        n, mean, var = x.numel(), x.mean(), x.var(unbiased=False)
        total = self.count + n
        delta = mean - self.mean
        m2 = self.var * self.count + var * n + delta.pow(2) * self.count * n / total
        self.mean.copy_(self.mean + delta * n / total)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        key = self.in_keys[0]
        reward = next_tensordict.get(key)
        if self.returns is None or self.returns.shape != reward.shape:
            self.returns = torch.zeros_like(reward, dtype=torch.float64)
        self.returns = self.returns * self.gamma + reward.to(torch.float64)
        if not self.frozen:
            self._update(self.returns)
        scaled = (reward / (self.var + self.eps).sqrt().to(reward.dtype)).clamp(-self.clip, self.clip)
        next_tensordict.set(key, scaled)
        done = next_tensordict.get("done", None)
        if done is not None:
            self.returns = torch.where(done.reshape(self.returns.shape), torch.zeros_like(self.returns), self.returns)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("DiscountedReturnScaling scales rewards in an env (a running return); it has no offline use.")


class gSDEResample(Transform):
    """Redraws the gSDE noise matrix every ``every`` steps of an episode (Stable-Baselines3's ``sde_sample_freq``).

    TorchRL's :class:`~torchrl.envs.gSDENoise` primer draws the noise matrix
    ``"_eps_gSDE"`` of a :class:`~torchrl.modules.gSDEModule` at each reset;
    appended after it (and after a :class:`~torchrl.envs.StepCounter`), this
    transform also draws a new one wherever ``step_count`` is a multiple of ``every``.

    Args:
        every: steps between draws.
        noise_key: the noise key. Defaults to ``"_eps_gSDE"``.
    """

    def __init__(self, every: int, noise_key="_eps_gSDE"):
        if not isinstance(every, int) or isinstance(every, bool) or every < 1:
            raise ValueError(f"every must be an integer >= 1, got {every!r}.")
        super().__init__(in_keys=[noise_key], out_keys=[noise_key])
        self.every = every

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        key = self.in_keys[0]
        eps = next_tensordict.get(key, None)
        if eps is None:
            eps = tensordict.get(key)
        count = next_tensordict.get("step_count")
        redraw = (count % self.every == 0).reshape(count.shape[:-1] + (1,) * (eps.ndim - count.ndim + 1))
        next_tensordict.set(key, torch.where(redraw, torch.randn_like(eps), eps))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset
