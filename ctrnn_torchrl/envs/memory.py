"""A task that only memory solves: a cue seen at the first step and asked for ``delay`` steps later.

:class:`CueMemoryEnv` is a batched TorchRL env of episodes of ``delay + 1``
steps. At the first step the observation is the cue, ``-1`` or ``+1`` (drawn
afresh each episode); at every later step it is ``0``. The reward is ``0``
until the last step, where it is ``+1`` if the action says the cue and ``-1`` if
not: with a discrete action (two choices, the second meaning ``+1``), the
choice; with a box action in ``[-1, 1]``, ``cue * action``. A policy that
forgets scores 0 on average, one that remembers 1. With ``full_observation``
the cue is seen at every step (the bar a memoryless agent reaches).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["CUE_TASKS", "CueMemoryEnv"]

#: The library's cue tasks by name, and their delays (``make_task_env("cue50", ...)``).
CUE_TASKS = {"cue10": 10, "cue50": 50}


class CueMemoryEnv(EnvBase):
    """``batch_size`` episodes of a cue to hold ``delay`` steps (see the module's docstring).

    Args:
        delay: steps between the cue and the question (>= 1); an episode lasts ``delay + 1`` steps.

    Keyword Args:
        batch_size: the envs in the batch (an int or a 1-tuple). Defaults to 1.
        action: ``"discrete"`` (two choices) or ``"box"`` (one number in ``[-1, 1]``).
        full_observation: the cue seen at every step.
        seed: seeds the cue draws (:meth:`set_seed` seeds them again).

    Examples:
        >>> env = CueMemoryEnv(3, batch_size=4, seed=0)
        >>> roll = env.rollout(4)
        >>> roll["observation"][:, 1:].abs().max().item(), roll["next", "done"][:, -1].all().item()
        (0.0, True)
        >>> cue = roll["observation"][:, 0]
        >>> right = torch.where(cue > 0, 1, 0).squeeze(-1)  # the choice that says the cue
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> for t in range(4):
        ...     td = env.step(td.set("action", right if t == 3 else torch.zeros(4, dtype=torch.long)))["next"]
        >>> td["reward"].squeeze(-1).tolist()
        [1.0, 1.0, 1.0, 1.0]
    """

    def __init__(self, delay: int, *, batch_size: int | tuple = 1, action: str = "discrete",
                 full_observation: bool = False, seed: int | None = None) -> None:
        if not isinstance(delay, int) or isinstance(delay, bool) or delay < 1:
            raise ValueError(f"delay must be an int >= 1, got {delay!r}.")
        if action not in ("discrete", "box"):
            raise ValueError(f"action must be 'discrete' or 'box', got {action!r}.")
        batch = (batch_size,) if isinstance(batch_size, int) else tuple(batch_size)
        if len(batch) != 1 or batch[0] < 1:
            raise ValueError(f"batch_size must be one positive int, got {batch_size!r}.")
        super().__init__(batch_size=torch.Size(batch))
        self.delay, self.action_kind, self.full_observation = delay, action, bool(full_observation)
        n = batch[0]
        # the episode's cue and step, kept for the env and for analysis under "truth" (no policy reads it)
        truth = Composite(cue=Unbounded(shape=(n, 1)), t=Unbounded(shape=(n, 1), dtype=torch.int64), shape=(n,))
        self.observation_spec = Composite(observation=Bounded(-1.0, 1.0, shape=(n, 1)), truth=truth, shape=(n,))
        self.action_spec = (Categorical(2, shape=(n,), dtype=torch.int64) if action == "discrete"
                            else Bounded(-1.0, 1.0, shape=(n, 1)))
        self.reward_spec = Unbounded(shape=(n, 1))
        self._generator = torch.Generator()
        self._generator.manual_seed(0 if seed is None else int(seed))

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))

    def _draw(self, n: int) -> torch.Tensor:
        return torch.randint(0, 2, (n, 1), generator=self._generator).float() * 2 - 1

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        n = self.batch_size[0]
        cue, t = self._draw(n), torch.zeros(n, 1, dtype=torch.int64)
        if tensordict is not None and "_reset" in tensordict.keys() and ("truth", "cue") in tensordict.keys(True):
            keep = ~tensordict.get("_reset").reshape(n, 1)
            cue = torch.where(keep, tensordict.get(("truth", "cue")), cue)
            t = torch.where(keep, tensordict.get(("truth", "t")), t)
        return TensorDict({"observation": self._observe(cue, t), "truth": {"cue": cue, "t": t}}, self.batch_size)

    def _observe(self, cue: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return cue if self.full_observation else torch.where(t == 0, cue, torch.zeros_like(cue))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        cue, t = tensordict.get(("truth", "cue")), tensordict.get(("truth", "t"))
        action = tensordict.get("action")
        if self.action_kind == "discrete":
            said = (action.reshape(cue.shape).float() * 2 - 1)
        else:
            said = action.reshape(cue.shape).clamp(-1, 1)
        last = t >= self.delay
        score = torch.sign(said) * cue if self.action_kind == "discrete" else said * cue
        reward = torch.where(last, score, torch.zeros_like(cue))
        t = t + 1
        return TensorDict({"observation": self._observe(cue, t), "truth": {"cue": cue, "t": t}, "reward": reward,
                           "done": last.clone(), "terminated": last.clone()}, self.batch_size)
