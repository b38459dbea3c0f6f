"""The evaluation protocol of the agents on POMDPs (PPO, SAC and their peers): noise-free episodes from seeded starts.

Every evaluation of every agent, core and seed runs the same ``EVAL_EPISODES``
episodes: episode ``j`` starts from the task's ``reset(seed=EVAL_SEED + j)``
(for the swing-up: from rest), the policy acts
deterministically (the distribution's mode), and the recurrent state is reset
at the episode's start. The return is the task's own reward summed over the
first episode of each env (to its ``done``).
"""
from __future__ import annotations

import statistics
from typing import Callable

import torch
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from ..envs import make_swingup_env
from ..envs.transforms import ObservationNoise
from ..envs.memory import CUE_TASKS
from ..envs.pomdp import SWINGUP, episode_steps, library_task, make_task_env
from .metrics import ROBUST_LAST, ROBUST_STEPS, is_balanced, trial_mask

__all__ = ["EVAL_EPISODES", "EVAL_SEED", "evaluate_episodes", "evaluate_policy", "robust_balance", "summarize_returns"]

#: Gymnasium seed of the first evaluation episode: episode ``j`` starts from ``EVAL_SEED + j``.
EVAL_SEED = 1_000_000
#: Noise-free episodes per evaluation.
EVAL_EPISODES = 20


def evaluate_episodes(env: EnvBase, policy: Callable, steps: int, *, swingup: bool = False, reset_kwargs=None) -> dict:
    """Runs ``policy`` noise-free on the batched ``env`` for ``steps`` steps and scores the first episode of each env.

    ``env`` is batched ``(episodes,)``, with the policy's primers appended so
    that the recurrent state is zeroed at the reset; the rollout starts from
    ``env.reset(**reset_kwargs)`` (e.g. ``seed=[...]``, one Gymnasium seed per env);
    ``steps`` is the task's episode length. An env whose episode ends early is
    reset and runs on, outside the scored episode.

    Returns:
        ``{"returns": [...], "lengths": [...]}`` per env (the task's own reward),
        and with ``swingup=True`` also ``"balanced"``
        (:func:`~ctrnn_torchrl.analysis.metrics.is_balanced` on ``("next", "truth", "theta")``).
    """
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False):
        start = env.reset(**(reset_kwargs or {}))
        rollout = env.rollout(steps, policy, auto_reset=False, tensordict=start, break_when_any_done=False)
    done = rollout["next", "done"].squeeze(-1)
    mask = trial_mask(done)
    returns = (rollout["next", "reward"].squeeze(-1) * mask).sum(-1)
    out = {"returns": returns.tolist(), "lengths": mask.sum(-1).tolist()}
    if swingup:
        theta = rollout["next", "truth", "theta"].squeeze(-1)
        terminated = rollout["next", "terminated"].squeeze(-1)
        out["balanced"] = is_balanced(theta, mask, terminated).tolist()
    return out


def summarize_returns(frames: int, returns: list[float]) -> dict:
    """One evaluation point as ``metrics.json`` holds it: ``{"frames", "return_mean", "return_std", "returns"}``.

    ``return_std`` is the population std; ``"returns"`` the episodes' own, in
    the order of their starts (episode ``j`` from ``reset(seed=EVAL_SEED + j)``), so
    that a run's low mean can be traced to the starts it fails.

    Example:
        >>> summarize_returns(1024, [-130.0, -150.0, -1490.0])
        {'frames': 1024, 'return_mean': -590.0, 'return_std': 636.448..., 'returns': [-130.0, -150.0, -1490.0]}
    """
    returns = [float(r) for r in returns]
    return {"frames": int(frames), "return_mean": statistics.fmean(returns), "return_std": statistics.pstdev(returns),
            "returns": returns}


def evaluate_policy(task: str, policy: Callable, *, hide=(), primers=(), transforms=(),
                    episodes: int = EVAL_EPISODES, full_observation: bool = False, radians: bool = False,
                    last_action: bool = False, noise: float = 0.0, action: str = "discrete") -> dict:
    """The protocol on ``task``: ``episodes`` noise-free episodes of ``policy``, episode ``j`` from ``reset(seed=EVAL_SEED + j)``.

    The env is :func:`~ctrnn_torchrl.envs.pomdp.make_task_env` (``hide`` removed),
    then ``transforms`` (e.g. a frozen copy of the training observation
    normalisation) and the policy's ``primers`` (which zero the recurrent state
    at the reset). A Gymnasium task's episode ``j`` starts where
    ``gymnasium.make(task).reset(seed=EVAL_SEED + j)`` starts (a peer outside
    TorchRL can start there too); the swing-up starts from rest (``full_observation``:
    with the speed observed; ``radians``: in rad, centred; ``last_action``: the
    previous action appended to the observation, on either task); a cue task's
    cues are drawn from ``EVAL_SEED`` (its ``action`` discrete or box). ``noise``:
    what is seen carries Gaussian noise of that std, seeded from ``EVAL_SEED``
    (the same noise at every evaluation). Returns :func:`evaluate_episodes`' dict.
    """
    extra = {"noise": noise, "noise_seed": EVAL_SEED} if noise else {}
    if task in CUE_TASKS:
        extra.update(action=action, seed=EVAL_SEED)
    env = make_task_env(task, episodes, hide=hide, full_observation=full_observation, radians=radians,
                        last_action=last_action, **extra)
    for t in list(transforms) + list(primers):
        env.append_transform(t)
    seeds = None if library_task(task) else {"seed": [EVAL_SEED + j for j in range(episodes)]}
    out = evaluate_episodes(env, policy, episode_steps(task), swingup=task == SWINGUP, reset_kwargs=seeds)
    env.close()
    return out


def robust_balance(policy: Callable, *, primers=(), transforms=(), full_observation: bool = False,
                   radians: bool = False, last_action: bool = False, noise: float = 0.0) -> bool:
    """The swing-up's 20 s test of ``policy``: noise-free from rest, the last 15 s within 10 degrees of upright.

    ``docs/readings.md`` ("Success"); the env as :func:`evaluate_policy` builds the swing-up, with
    ``transforms`` and the policy's ``primers`` appended. An over-rotation fails it.
    """
    env = make_swingup_env(1, max_steps=ROBUST_STEPS, full_observation=full_observation, radians=radians,
                           last_action=last_action)
    if noise:
        env.append_transform(ObservationNoise(noise, seed=EVAL_SEED))
    for t in list(transforms) + list(primers):
        env.append_transform(t)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False):
        roll = env.rollout(ROBUST_STEPS, policy)
    theta = roll["next", "truth", "theta"].squeeze(-1)
    if theta.shape[-1] < ROBUST_STEPS:  # over-rotated
        return False
    mask = trial_mask(roll["next", "done"].squeeze(-1))
    return bool(is_balanced(theta, mask, roll["next", "terminated"].squeeze(-1), last=ROBUST_LAST)[0])
