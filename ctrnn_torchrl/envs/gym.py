"""Gymnasium tasks with part of the observation hidden, as one batched TorchRL env (a POMDP)."""
from __future__ import annotations

import importlib
import math
from typing import Sequence

import torch
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.envs import (
    ClipTransform, DTypeCastTransform, GymWrapper, InitTracker, ObservationNorm, RewardScaling, StepCounter,
    TransformedEnv,
)

from .transforms import HideObservation

__all__ = ["REWARD_RANGES", "check_hide", "gym_spec", "make_gym_env"]

#: Per-step reward ranges of the tasks whose reward the library knows how to map to ``[0, 1]``.
#: Pendulum-v1: ``-(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)`` with ``|theta| <= pi``,
#: ``|theta_dot| <= 8``, ``|u| <= 2``; CartPole-v1: 1 per step.
REWARD_RANGES = {
    "Pendulum-v1": (-(math.pi**2 + 0.1 * 8**2 + 0.001 * 2**2), 0.0),
    "CartPole-v1": (0.0, 1.0),
}


#: Episode limits of tasks registered without one (a cap for evaluation and the step counter).
EPISODE_LIMITS = {"Blackjack-v1": 20}


def gym_spec(env_id: str):
    """The Gymnasium ``EnvSpec`` of ``env_id``, importing ``module`` first for a ``"module:EnvId"`` id.

    Raises ``ValueError`` naming the id if the module cannot be imported, the id is not registered or its
    environment needs a package that is not installed (Box2D for ``LunarLanderContinuous-v3``).

    Examples:
        >>> gym_spec("gymnasium.envs.classic_control:CartPole-v1").max_episode_steps
        500
    """
    import gymnasium

    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be a non-empty Gymnasium id, got {env_id!r}.")
    module, sep, name = env_id.rpartition(":")
    if sep:
        if not module or not name:
            raise ValueError(f"env_id {env_id!r}: expected 'EnvId' or 'module:EnvId'.")
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ValueError(f"env_id {env_id!r}: cannot import module {module!r} ({err}).") from None
    try:
        spec = gymnasium.spec(name)
    except gymnasium.error.Error as err:
        raise ValueError(f"env_id {env_id!r}: not a registered Gymnasium id ({err}).") from None
    if isinstance(spec.entry_point, str):  # its module imported now: a package it needs missing is said here
        try:
            gymnasium.envs.registration.load_env_creator(spec.entry_point)
        except (ImportError, gymnasium.error.DependencyNotInstalled) as err:
            raise ValueError(f"env_id {env_id!r} needs a package that is not installed: "
                             f"{' '.join(str(err).split())}") from None
    return spec


def check_hide(env_id: str, hide: Sequence[int]) -> list[int]:
    """The entries ``hide`` of ``env_id``'s observation, checked against its size: as non-negative indices, each once.

    For a command line to refuse a bad ``--hide`` before it builds anything: a
    one-line ``ValueError`` names the index and the size (an index out of range,
    or every entry hidden), or the id (:func:`gym_spec`) or its observation (not a
    one-dimensional box). Only the task's spaces are read (one ``gymnasium.make``,
    closed at once); negative indices count from the end, as in
    :class:`~ctrnn_torchrl.envs.HideObservation`.

    Examples:
        >>> check_hide("Pendulum-v1", [2]), check_hide("CartPole-v1", [1, -1]), check_hide("Pendulum-v1", [])
        ([2], [1, 3], [])
        >>> check_hide("Pendulum-v1", [99])
        Traceback (most recent call last):
        ...
        ValueError: hide index 99 is out of range for Pendulum-v1's observation of size 3 (valid: -3 to 2).
        >>> check_hide("Pendulum-v1", [0, 1, 2])
        Traceback (most recent call last):
        ...
        ValueError: hide [0, 1, 2] hides every entry of Pendulum-v1's observation of size 3: leave at least one.
    """
    import gymnasium

    spec = gym_spec(env_id)
    task = gymnasium.make(spec)
    try:
        space = task.observation_space
    finally:
        task.close()
    if not isinstance(space, gymnasium.spaces.Box):  # seen flattened, as make_gym_env shows it
        space = gymnasium.spaces.flatten_space(space)
    if not isinstance(space, gymnasium.spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"{env_id}: hiding entries needs a one-dimensional box observation, got {space}.")
    size = int(space.shape[0])
    out: list[int] = []
    for i in hide:
        if not isinstance(i, int) or isinstance(i, bool):
            raise ValueError(f"hide index {i!r} is not an int.")
        if not -size <= i < size:
            raise ValueError(f"hide index {i} is out of range for {env_id}'s observation of size {size} "
                             f"(valid: {-size} to {size - 1}).")
        if i % size not in out:
            out.append(i % size)
    if out and len(out) == size:
        raise ValueError(f"hide {list(hide)} hides every entry of {env_id}'s observation of size {size}: "
                         f"leave at least one.")
    return out


def make_gym_env(
    env_id: str,
    num_envs: int = 1,
    *,
    hide: Sequence[int] = (),
    max_steps: int | None = None,
    unit_range: bool = False,
    reward_range: tuple[float, float] | None = None,
    seeds: int | Sequence[int] | None = None,
) -> TransformedEnv:
    """``num_envs`` copies of a Gymnasium task as one TorchRL env of batch size ``(num_envs,)``.

    The chain is::

        gymnasium.make_vec(env_id, num_envs, vectorization_mode="sync", autoreset disabled)
        -> GymWrapper -> ClipTransform (a box action, into the task only)
        -> HideObservation(hide) (if any)
        -> ObservationNorm + RewardScaling to [0, 1] (if unit_range)
        -> StepCounter(max_steps) -> InitTracker

    The tasks step in-process (a ``SyncVectorEnv``), which for cheap tasks is
    faster than ``GymEnv(env_id, num_envs=n)``'s worker processes. With
    autoreset disabled, TorchRL resets finished tasks alone (a ``"_reset"``
    mask, as a :class:`~torchrl.collectors.Collector` sends), so the env serves
    both whole-batch rollouts and collectors. ``"is_init"`` marks each episode's
    first step: the recurrent modules reset their state there.

    A box action is clipped to the action space's bounds on its way into the
    task, as Stable-Baselines3 clips its policies' actions (and Gymnasium's
    ``ClipAction`` does); the tensordict keeps the action as the policy wrote it,
    so a loss scores that one. Some tasks pay for the action unclipped
    (MountainCarContinuous-v0 costs ``0.1 a^2`` a step for any ``a``, while it
    pushes with ``clip(a, -1, 1)``): an unbounded policy, a Gaussian or gSDE,
    would pay for force it does not get.

    ``unit_range=True`` maps ``"observation"`` to ``[0, 1]`` from the visible
    entries' bounds (they must be finite) and the reward to ``[0, 1]`` from
    ``reward_range``, as the CTRNN learners (sigmoid units) need; a PPO agent
    does without (``unit_range=False``, the task's own scales).

    Args:
        env_id: a Gymnasium id, or ``"module:EnvId"`` to import ``module`` (which
            registers the id) first. A box observation; any action space
            TorchRL maps (box, discrete).
        num_envs: the number of tasks in the batch.

    Keyword Args:
        hide: observation entries to remove (:class:`~ctrnn_torchrl.envs.HideObservation`).
        max_steps: steps per episode (:class:`~torchrl.envs.StepCounter`), at most
            the task's own time limit; ``None`` for that limit.
        unit_range: map observation and reward to ``[0, 1]``.
        reward_range: ``(low, high)`` of the per-step reward, for ``unit_range``;
            defaults to :data:`REWARD_RANGES` ``[env_id]``.
        seeds: one Gymnasium seed per task, or one int ``s`` for ``s, s+1, ...``
            (``None``: unseeded). The first reset seeds the tasks, so a run
            repeats and a task sees the same episodes whatever batch it is in.

    Examples:
        >>> env = make_gym_env("Pendulum-v1", 3, hide=[2], seeds=0)  # theta_dot hidden
        >>> env.batch_size, env.observation_spec["observation"].shape
        (torch.Size([3]), torch.Size([3, 2]))
        >>> rollout = env.rollout(5)
        >>> rollout["is_init"][:, 0].all().item(), rollout["step_count"][0, -1].item()
        (True, 4)
        >>> car = make_gym_env("MountainCarContinuous-v0", 1, hide=[1], seeds=0)
        >>> step = car.step(car.reset().set("action", torch.full((1, 1), 3.0)))  # pushes with 1, pays for 1
        >>> round(step["next", "reward"].item(), 3), step["action"].item()
        (-0.1, 3.0)
        >>> cartpole = make_gym_env("CartPole-v1", 2, hide=[1, 3], unit_range=True, seeds=[7, 8])
        >>> type(cartpole.action_spec).__name__, cartpole.observation_spec["observation"].shape
        ('OneHot', torch.Size([2, 2]))
    """
    import gymnasium

    spec = gym_spec(env_id)
    if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}.")
    limit = spec.max_episode_steps or EPISODE_LIMITS.get(spec.id)
    if max_steps is None:
        max_steps = limit
    elif not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1 or None, got {max_steps!r}.")
    elif limit is not None and max_steps > limit:
        raise ValueError(f"max_steps={max_steps} exceeds {env_id}'s time limit of {limit} steps.")
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = [seeds + k for k in range(num_envs)]
    if seeds is not None:
        seeds = [int(s) for s in seeds]
        if len(seeds) != num_envs:
            raise ValueError(f"seeds: need one seed per task ({num_envs}), got {len(seeds)}.")
    if unit_range:
        if reward_range is None:
            if spec.id not in REWARD_RANGES:
                raise ValueError(
                    f"no known reward range for {env_id!r} (known: {sorted(REWARD_RANGES)}); "
                    "pass reward_range=(low, high)."
                )
            reward_range = REWARD_RANGES[spec.id]
        r_low, r_high = map(float, reward_range)
        if not (math.isfinite(r_low) and math.isfinite(r_high) and r_high > r_low):
            raise ValueError(f"reward_range must be (low, high) with finite high > low, got {reward_range}.")
    probe = gymnasium.make(spec)
    space = probe.observation_space
    probe.close()
    flatten = not isinstance(space, gymnasium.spaces.Box)  # Discrete one-hot, Tuple/Dict flattened: a Box
    tasks = gymnasium.make_vec(
        spec.id, num_envs=num_envs, vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": gymnasium.vector.AutoresetMode.DISABLED},
        wrappers=[gymnasium.wrappers.FlattenObservation] if flatten else None,
    )
    env = TransformedEnv(GymWrapper(tasks))
    obs = env.observation_spec_unbatched.get("observation", None)
    if obs is not None and not obs.dtype.is_floating_point:  # one-hot entries: floats for the networks
        env.append_transform(DTypeCastTransform(obs.dtype, torch.float32, in_keys=["observation"]))
        obs = env.observation_spec_unbatched.get("observation", None)
    if obs is None or obs.ndim != 1:
        raise ValueError(f"{env_id}: needs a one-dimensional box observation, got {obs}.")
    action = env.action_spec_unbatched
    if not isinstance(action, (Bounded, Categorical, OneHot)):
        raise ValueError(f"{env_id}: needs a box or discrete action space, got the action spec {action}.")
    if isinstance(action, Bounded) and action.dtype.is_floating_point:
        low, high = action.space.low, action.space.high
        if not (bool((low == low.flatten()[0]).all()) and bool((high == high.flatten()[0]).all())):
            raise ValueError(f"{env_id}: an action box with bounds that differ between entries is not clipped here, "
                             f"got low={low.tolist()}, high={high.tolist()}.")
        # TorchRL's ClipTransform takes one bound each: the box's (LunarLanderContinuous: [-1, 1]^2)
        env.append_transform(ClipTransform(in_keys_inv=["action"], low=float(low.flatten()[0]),
                                           high=float(high.flatten()[0])))
    if hide:
        env.append_transform(HideObservation(list(hide)))
    if unit_range:
        obs = env.observation_spec_unbatched["observation"]
        low, high = (obs.space.low, obs.space.high) if isinstance(obs, Bounded) else (None, None)
        if low is None or not bool(torch.isfinite(low).all() and torch.isfinite(high).all()):
            raise ValueError(
                f"{env_id}: unit_range needs finite bounds on the visible observation, got {obs}; "
                "hide the unbounded entries or pass unit_range=False."
            )
        env.append_transform(ObservationNorm(loc=low, scale=high - low, in_keys=["observation"], standard_normal=True))
        env.append_transform(RewardScaling(loc=r_low, scale=r_high - r_low, standard_normal=True))
    env.append_transform(StepCounter(max_steps))
    env.append_transform(InitTracker())
    if seeds is not None:
        env.reset(seed=seeds)  # Gymnasium's vector reset: one seed per task
    return env
