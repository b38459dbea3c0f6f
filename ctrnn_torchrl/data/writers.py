"""The trial database of Arie et al. (2007), Sec. 2.4 and 3, as a TorchRL writer."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase, pad, unravel_key
from torchrl.data.replay_buffers.storages import Storage
from torchrl.data.replay_buffers.writers import Writer

from .._constants import TRIAL_STEPS

__all__ = ["RewardThresholdWriter", "TOTAL_REWARD_KEY", "TRIAL_INDEX_KEY"]

#: Key under which every stored trial keeps its total reward, shape
#: ``[max_steps, 1]`` (the same value on every step).
TOTAL_REWARD_KEY = "total_reward"
#: Key under which every stored trial keeps the order in which it was offered
#: (0 for the first trial offered, stored or not), shape ``[max_steps]``.
TRIAL_INDEX_KEY = "trial_index"


class RewardThresholdWriter(Writer):
    """A writer that stores a trial only if its total reward is close to the best so far.

    The database of Arie et al. (2007), Sec. 2.4 and 3: "A trial in which the
    total reward is greater than 80% of the maximal value of passed trials is
    stored". Every trial offered to :meth:`extend` counts towards the best,
    stored or not; trials offered together are decided in order, each against
    the trials before it (earlier ones of the same batch included). The first
    trial offered is always stored.

    For a best ``b`` of the past trials, a trial of total ``R`` is stored iff
    ``R > b - (1 - ratio) * |b|``: ``R > ratio * b`` when ``b >= 0`` (the paper's
    rule) and ``R > (2 - ratio) * b`` when ``b < 0`` (totals can be negative:
    a failed trial gets ``r = -1`` on its last five steps). Either way the bar
    lies ``(1 - ratio) * |b|`` below the best, and ``ratio=1`` stores only new
    records.

    An element of the storage is one trial of ``max_steps`` steps: a trial
    ``[T]`` (``T <= max_steps``) is padded with zeros after its last step, and
    stored with

    * ``mask_key``: ``True`` on the trial's own steps, ``False`` on the padding
      (all ``True`` if the offered trial has no mask);
    * ``"total_reward"``: the total reward over the valid steps, shape
      ``[max_steps, 1]`` (the same value on every step, padding included);
    * ``"trial_index"``: the order in which the trial was offered (0 for the
      first, stored or not), shape ``[max_steps]``.

    When the storage is full the oldest stored trial is overwritten.

    Args:
        ratio (float, optional): fraction of the best total a trial must exceed,
            in ``(0, 1]``. Defaults to ``0.8`` (Sec. 3).

    Keyword Args:
        window (int, optional): if given, the best is taken over the last
            ``window`` trials offered instead of all of them (``docs/readings.md``: a
            best-of-last-100 bar keeps the database growing). Defaults to
            ``None`` (the paper's all-time best).
        max_steps (int, optional): the length the stored trials are padded to.
            Defaults to ``120`` (6 s of 50 ms control steps).
        reward_key (NestedKey, optional): the per-step reward, shape ``[T]`` or
            ``[T, 1]``. Defaults to ``("next", "reward")``.
        mask_key (NestedKey, optional): the boolean validity mask, shape
            ``[T]`` (or ``[n, T]`` for a batch): ``True`` on a prefix of
            each trial, the steps after its end being padding. Defaults to ``"mask"``.

    Attributes:
        last_stored (torch.Tensor): which of the trials of the last
            :meth:`extend` were stored, a bool tensor of shape ``[n]`` (``[]``
            for a single trial).

    The decision state (best total, trials offered, window of past totals)
    goes through :meth:`state_dict` / :meth:`load_state_dict` and
    :meth:`dumps` / :meth:`loads` with the storage, so a reloaded buffer takes
    the same decisions as the original one.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from ctrnn_torchrl.data import RewardThresholdWriter
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(100),
        ...     writer=RewardThresholdWriter(0.8, max_steps=4),
        ... )
        >>> def trial(*rewards):
        ...     r = torch.tensor(rewards).unsqueeze(-1)
        ...     return TensorDict({("next", "reward"): r}, [len(rewards)])
        >>> for t in (trial(1.0, 1.0), trial(0.5, 1.0), trial(2.0, 3.0, 4.0)):
        ...     _ = rb.extend(t)
        ...     print(bool(rb.writer.last_stored), rb.writer.best_total)
        True 2.0
        False 2.0
        True 9.0
        >>> rb[:]["mask"]
        tensor([[ True,  True, False, False],
                [ True,  True,  True, False]])
        >>> rb[:]["trial_index"][:, 0], rb[:]["total_reward"][:, 0, 0]
        (tensor([0, 2]), tensor([2., 9.]))
    """

    def __init__(
        self,
        ratio: float = 0.8,
        *,
        window: int | None = None,
        max_steps: int = TRIAL_STEPS,
        reward_key: NestedKey = ("next", "reward"),
        mask_key: NestedKey = "mask",
    ) -> None:
        super().__init__()
        if not 0 < ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got ratio={ratio}.")
        if window is not None and (not isinstance(window, int) or window < 1):
            raise ValueError(f"window must be a positive int or None, got window={window!r}.")
        if not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive int, got max_steps={max_steps!r}.")
        self.ratio = float(ratio)
        self.window = window
        self.max_steps = max_steps
        self.reward_key = unravel_key(reward_key)
        self.mask_key = unravel_key(mask_key)
        self.last_stored: torch.Tensor | None = None
        self._empty()

    def register_storage(self, storage: Storage) -> None:
        if storage.ndim != 1:
            raise ValueError(
                f"{type(self).__name__} stores one trial per storage element: it needs a storage "
                f"with ndim=1, got ndim={storage.ndim}."
            )
        super().register_storage(storage)

    # ------------------------------------------------------------------ state
    @property
    def best_total(self) -> float:
        """The best total reward of all trials offered so far (``-inf`` before the first)."""
        return self._best

    @property
    def trials_offered(self) -> int:
        """The number of trials offered so far, stored or not."""
        return self._offered

    @property
    def threshold(self) -> float:
        """The total reward the next trial must exceed to be stored (``-inf`` before the first)."""
        reference = self._best if self.window is None else self._history.max()
        return self._bar(torch.as_tensor(reference, dtype=torch.float64)).item()

    def _bar(self, reference: torch.Tensor) -> torch.Tensor:
        # reference - (1 - ratio) * |reference|, without -inf - inf = nan
        return torch.where(reference >= 0, self.ratio * reference, (2 - self.ratio) * reference)

    def _empty(self, empty_write_count: bool = True) -> None:
        """Forgets the stored trials and the decision state: the next trial offered is stored."""
        self._cursor = 0
        self._offered = 0
        self._best = -math.inf
        self._history = (
            None if self.window is None else torch.full((self.window,), -math.inf, dtype=torch.float64)
        )
        if empty_write_count:
            self._write_count = 0

    def _config(self) -> dict[str, Any]:
        def as_list(key):
            return [key] if isinstance(key, str) else list(key)

        return {
            "ratio": self.ratio,
            "window": self.window,
            "max_steps": self.max_steps,
            "reward_key": as_list(self.reward_key),
            "mask_key": as_list(self.mask_key),
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "config": self._config(),
            "cursor": self._cursor,
            "write_count": self._write_count,
            "trials_offered": self._offered,
            "best_total": self._best,
            "history": None if self._history is None else self._history.clone(),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict["config"] != self._config():
            raise ValueError(
                f"Cannot load the state of a {type(self).__name__} built with "
                f"{state_dict['config']} into one built with {self._config()}."
            )
        self._cursor = state_dict["cursor"]
        self._write_count = state_dict["write_count"]
        self._offered = state_dict["trials_offered"]
        self._best = state_dict["best_total"]
        history = state_dict["history"]
        self._history = None if history is None else torch.as_tensor(history, dtype=torch.float64).clone()

    def dumps(self, path) -> None:
        path = Path(path).absolute()
        path.mkdir(parents=True, exist_ok=True)
        state = self.state_dict()
        if state["history"] is not None:
            state["history"] = state["history"].tolist()
        with open(path / "metadata.json", "w") as file:
            json.dump(state, file)

    def loads(self, path) -> None:
        with open(Path(path).absolute() / "metadata.json") as file:
            self.load_state_dict(json.load(file))

    # ---------------------------------------------------------------- writing
    def add(self, data: TensorDictBase) -> torch.Tensor:
        """Offers one trial ``[T]``; returns its storage index, ``-1`` if it was not stored."""
        return self.extend(data)

    def extend(self, data: TensorDictBase) -> torch.Tensor:
        """Offers one trial ``[T]`` or a batch of trials ``[n, T]`` (decided in order).

        Returns the storage index of each trial, ``-1`` for those not stored
        (shape ``[n]``, or ``[]`` for a single trial); :attr:`last_stored`
        tells which were stored.
        """
        if not isinstance(data, TensorDictBase):
            raise TypeError(f"{type(self).__name__} expects a TensorDict of trials, got {type(data)}.")
        single = data.batch_dims == 1
        trials = data.unsqueeze(0) if single else data
        if trials.batch_dims != 2:
            raise ValueError(
                f"{type(self).__name__} expects one trial of batch shape [T] or a batch of "
                f"trials [n, T], got batch_size={tuple(data.batch_size)}."
            )
        n, steps = trials.batch_size
        if steps > self.max_steps:
            raise ValueError(f"Trials of {steps} steps do not fit in max_steps={self.max_steps}.")
        mask = self._get_mask(trials)
        totals = self._get_totals(trials, mask)

        # Decide in order: trial i against the trials offered before it.
        decided = totals.double()
        if self.window is None:
            best = decided.new_full((1,), self._best)
            reference = torch.cat([best, decided[:-1]]).cummax(0).values
            history = None
        else:
            past = torch.cat([self._history.to(decided.device), decided])
            reference = past[:-1].unfold(0, self.window, 1).amax(-1)
            history = past[-self.window :].clone()
        stored = decided > self._bar(reference)

        index = torch.full((n,), -1, dtype=torch.long, device=stored.device)
        num_stored = int(stored.sum())
        if num_stored:
            kept = trials[stored]
            kept.set(self.mask_key, mask[stored])
            if steps < self.max_steps:
                kept = pad(kept, [0, 0, 0, self.max_steps - steps])
            shape = (num_stored, self.max_steps)
            kept.set(TOTAL_REWARD_KEY, totals[stored][:, None, None].expand(*shape, 1))
            trial_index = torch.arange(self._offered, self._offered + n, device=stored.device)[stored]
            kept.set(TRIAL_INDEX_KEY, trial_index[:, None].expand(shape))
            capacity = self._storage._max_size_along_dim0(batched_data=kept)
            slots = (self._cursor + torch.arange(num_stored, device=stored.device)) % capacity
            self._storage.set(slots, kept)
            self._cursor = (self._cursor + num_stored) % capacity
            self._write_count += num_stored
            index[stored] = slots
            for entity in self._storage._attached_entities_iter():
                entity.mark_update(slots)

        # Commit the decision state once the trials are written.
        self._offered += n
        self._best = max(self._best, decided.max().item())
        self._history = history
        self.last_stored = stored[0] if single else stored
        return index[0] if single else index

    def _get_mask(self, trials: TensorDictBase) -> torch.Tensor:
        mask = trials.get(self.mask_key, None)
        if mask is None:
            return torch.ones(trials.batch_size, dtype=torch.bool, device=trials.device)
        if mask.dtype is not torch.bool or mask.shape != trials.batch_size:
            raise ValueError(
                f"The mask {self.mask_key!r} must be a bool tensor of the trials' batch shape "
                f"{tuple(trials.batch_size)}, got shape {tuple(mask.shape)} and dtype {mask.dtype}."
            )
        if not mask[:, 0].all():
            raise ValueError(f"The mask {self.mask_key!r} has a trial without a valid first step.")
        if (mask[:, 1:] & ~mask[:, :-1]).any():
            raise ValueError(
                f"The mask {self.mask_key!r} must be True on a prefix of each trial "
                "(its steps) and False after it (padding)."
            )
        return mask

    def _get_totals(self, trials: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        reward = trials.get(self.reward_key, None)
        if not isinstance(reward, torch.Tensor):
            raise KeyError(
                f"The trials have no reward entry {self.reward_key!r}; "
                f"their keys are {', '.join(sorted(map(str, trials.keys(True, True))))}."
            )
        per_step = reward.reshape(*trials.batch_size, -1).sum(-1)
        totals = torch.where(mask, per_step, torch.zeros_like(per_step)).sum(-1)
        if not torch.isfinite(totals).all():
            raise ValueError(f"The total rewards {totals.tolist()} are not all finite.")
        return totals

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(ratio={self.ratio}, window={self.window}, "
            f"max_steps={self.max_steps}, trials_offered={self._offered}, "
            f"best_total={self._best}, threshold={self.threshold})"
        )
