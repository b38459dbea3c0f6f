"""The consolidation-learning database of Arie et al. (2007), Sec. 2.4, as a replay buffer."""
from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from .._constants import TRIAL_STEPS
from .writers import TOTAL_REWARD_KEY, TRIAL_INDEX_KEY, RewardThresholdWriter

__all__ = ["ConsolidationReplayBuffer"]


class _FilledPartStorage(LazyTensorStorage):
    """A :class:`~torchrl.data.LazyTensorStorage` whose ``state_dict`` holds only the filled part.

    TorchRL's saves the whole preallocated capacity: for a database that stores
    one trial in ten, a checkpoint after every trial would write mostly zeros.
    """

    def state_dict(self) -> dict:
        state = super().state_dict()
        if self.initialized:
            state["_storage"] = self._storage[: self._len].clone().state_dict()  # a view would save it all
        return state

    def load_state_dict(self, state_dict: dict) -> None:
        filled = state_dict["_storage"]
        if state_dict["initialized"]:
            filled = TensorDict().load_state_dict(filled, strict=False)
            full = filled[:1].expand(self.max_size, *filled.shape[1:]).clone().zero_() if filled.shape[0] else None
            if full is not None:
                full[: filled.shape[0]] = filled
                state_dict = {**state_dict, "_storage": full.state_dict()}
        super().load_state_dict(state_dict)


class ConsolidationReplayBuffer(TensorDictReplayBuffer):
    """A replay buffer of whole trials, storing those whose total reward is close to the best so far.

    A :class:`~torchrl.data.TensorDictReplayBuffer` over a
    :class:`~torchrl.data.LazyTensorStorage` of ``capacity`` trials of
    ``max_steps`` steps, written by a :class:`RewardThresholdWriter`: a trial
    is stored iff its total reward exceeds ``ratio`` times the best total of
    the trials offered before it (the paper's Sec. 2.4 and 3), or of the last
    ``window`` of them. See :class:`RewardThresholdWriter` for the rule with
    negative totals, the padding and the keys stored with each trial (the
    mask, ``"total_reward"`` and ``"trial_index"``).

    :meth:`extend` takes one trial ``[T]`` (e.g. ``env.rollout(120)``) or a
    batch of trials ``[n, T]`` with their mask, and returns the storage index
    of each trial (``-1`` if not stored); :attr:`last_stored` tells which were
    stored and ``len(rb)`` is the number of stored trials. :meth:`sample`
    draws whole padded trials ``[batch_size, max_steps]``, :meth:`best` the
    ``k`` stored trials with the highest totals and :meth:`all_trials` all of
    them in the order they were offered. When the storage is full, the oldest
    stored trial is overwritten.

    The best total and the rest of the decision state are saved by
    :meth:`state_dict` and :meth:`dumps` with the trials.

    Keyword Args:
        capacity (int, optional): the number of trials kept. Defaults to ``1000``.
        ratio (float, optional): fraction of the best total a trial must
            exceed, in ``(0, 1]``. Defaults to ``0.8`` (Sec. 3).
        window (int, optional): take the best over the last ``window`` trials
            offered instead of all of them. Defaults to ``None`` (the paper's rule).
        max_steps (int, optional): the length trials are padded to. Defaults to ``120``.
        reward_key (NestedKey, optional): the per-step reward. Defaults to ``("next", "reward")``.
        mask_key (NestedKey, optional): the boolean validity mask of batched
            trials, ``True`` on each trial's steps. Defaults to ``"mask"``.
        **kwargs: passed to :class:`~torchrl.data.TensorDictReplayBuffer`
            (``sampler``, ``batch_size``, ``transform``, ``generator``, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from ctrnn_torchrl.data import ConsolidationReplayBuffer
        >>> rb = ConsolidationReplayBuffer(capacity=100, max_steps=6)
        >>> # three trials of a batched env, the second one ended after 2 steps
        >>> reward = torch.tensor([[1.0, 1.0, 1.0, 1.0], [0.5, 0.5, 9.0, 9.0], [2.0, 2.0, 2.0, 0.0]])
        >>> mask = torch.tensor([[True] * 4, [True, True, False, False], [True] * 4])
        >>> trials = TensorDict({("next", "reward"): reward.unsqueeze(-1), "mask": mask}, [3, 4])
        >>> rb.extend(trials)
        tensor([ 0, -1,  1])
        >>> rb.last_stored, len(rb), rb.best_total
        (tensor([ True, False,  True]), 2, 6.0)
        >>> rb.sample(5).shape
        torch.Size([5, 6])
        >>> best = rb.best(1)
        >>> best["trial_index"][:, 0], best["total_reward"][:, 0, 0]
        (tensor([2]), tensor([6.]))
        >>> rb.all_trials()["trial_index"][:, 0]
        tensor([0, 2])
    """

    def __init__(
        self,
        *,
        capacity: int = 1000,
        ratio: float = 0.8,
        window: int | None = None,
        max_steps: int = TRIAL_STEPS,
        reward_key: NestedKey = ("next", "reward"),
        mask_key: NestedKey = "mask",
        **kwargs,
    ) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be an int >= 1 (trials kept), got capacity={capacity!r}.")
        super().__init__(
            storage=_FilledPartStorage(capacity),
            writer=RewardThresholdWriter(
                ratio, window=window, max_steps=max_steps, reward_key=reward_key, mask_key=mask_key
            ),
            **kwargs,
        )

    @property
    def last_stored(self) -> torch.Tensor | None:
        """Which trials of the last :meth:`extend` were stored (bool, ``[n]``, or ``[]`` for one trial)."""
        return self.writer.last_stored

    @property
    def best_total(self) -> float:
        """The best total reward of all trials offered so far, stored or not."""
        return self.writer.best_total

    @property
    def threshold(self) -> float:
        """The total reward the next trial must exceed to be stored."""
        return self.writer.threshold

    @property
    def trials_offered(self) -> int:
        """The number of trials offered so far, stored or not."""
        return self.writer.trials_offered

    def all_trials(self) -> TensorDictBase:
        """All stored trials ``[len(self), max_steps]``, in the order they were offered (a copy)."""
        order = self._order()
        return self._take(order)

    def recent(self, k: int) -> TensorDictBase:
        """The (at most) ``k`` stored trials offered last, in the order they were offered (a copy)."""
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"k must be a positive int, got k={k!r}.")
        return self._take(self._order()[-k:])

    def best(self, k: int) -> TensorDictBase:
        """The (at most) ``k`` stored trials with the highest totals, best first, ties to the first offered (a copy)."""
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"k must be a positive int, got k={k!r}.")
        order = self._order()
        totals = self._column(TOTAL_REWARD_KEY)[order]
        return self._take(order[totals.argsort(descending=True, stable=True)[:k]])

    def _column(self, key) -> torch.Tensor:
        """One scalar per stored trial (its first step's ``key``), read from the storage without copying trials."""
        value = self.storage._storage.get(key)[: len(self)]
        return value.reshape(value.shape[0], -1)[:, 0]

    def _order(self) -> torch.Tensor:
        """Storage slots of the stored trials, in the order they were offered."""
        if not len(self):
            raise RuntimeError(f"The {type(self).__name__} holds no trial yet.")
        return self._column(TRIAL_INDEX_KEY).argsort()

    def _take(self, slots: torch.Tensor) -> TensorDictBase:
        """The trials at storage ``slots``, as ``self[slots]`` would give (a copy)."""
        return self.storage._storage[slots]  # indexing by a tensor of slots copies
