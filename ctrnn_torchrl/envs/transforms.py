"""Observation transforms that hide the pendulum's velocity (Sec. 3: only theta is observed)."""
from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs import CatTensors, ObservationTransform, Transform

try:  # torchrl >= 0.15
    from torchrl.envs.transforms import LastAction
except ImportError:  # pragma: no cover - torchrl 0.14
    LastAction = None

__all__ = ["AngleOnlyObservation", "HideObservation", "ObservationNoise", "last_action_transforms"]

TRUTH = "truth"


def _linear(theta: torch.Tensor) -> torch.Tensor:
    """``[-2 pi, 2 pi] -> [0, 1]``: the unwrapped angle, upright at 0.25 and 0.75."""
    return (theta + 2 * math.pi) / (4 * math.pi)


def _wrapped(theta: torch.Tensor) -> torch.Tensor:
    """``(theta mod 2 pi) / 2 pi``: one value per pendulum position, upright at 0.5."""
    return torch.remainder(theta, 2 * math.pi) / (2 * math.pi)


_MAPPINGS = {"linear": _linear, "wrapped": _wrapped}


class AngleOnlyObservation(Transform):
    """Observes the pendulum's angle only, normalised to ``[0, 1]`` (Sec. 3).

    Reads ``"theta"`` and ``"theta_dot"`` of :class:`SwingUpPendulumEnv` and
    writes ``"observation"`` (float32, shape ``batch_size + (1,)``) =
    ``mapping(theta)`` clipped to ``[0, 1]``. ``"theta"`` and ``"theta_dot"``
    leave the data and the observation spec, so no policy input can carry the
    velocity, the paper's hidden state.

    The true state is kept for analysis and figures under
    ``("truth", "theta")`` and ``("truth", "theta_dot")`` (unchanged values and
    dtype). The ``"truth"`` sub-tensordict is **privileged, analysis-only**: a
    policy must never read it (the CTRNN actor reads ``"observation"`` only).

    Args:
        mapping: ``"linear"`` (default), ``(theta + 2 pi) / (4 pi)``, so the
            over-rotation range ``[-2 pi, 2 pi]`` maps to ``[0, 1]`` (upright at
            0.25 and 0.75); ``"wrapped"``, ``(theta mod 2 pi) / (2 pi)`` (upright
            at 0.5 in either direction); or a callable mapping an angle tensor to
            values in ``[0, 1]``.

    Keyword Args:
        velocity_scale: ``None`` (default) hides the velocity. A number is for
            full-observation ablations only: ``"observation"`` then has shape
            ``batch_size + (2,)``, ``[mapping(theta), 0.5 + theta_dot * velocity_scale]``,
            both clipped to ``[0, 1]``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from ctrnn_torchrl.envs import SwingUpPendulumEnv
        >>> env = TransformedEnv(SwingUpPendulumEnv(), AngleOnlyObservation())
        >>> td = env.reset()
        >>> td["observation"], td["truth", "theta"]
        (tensor([0.5000]), tensor([0.]))
        >>> sorted(env.observation_spec.keys())
        ['observation', 'truth']
    """

    def __init__(
        self,
        mapping: str | Callable[[torch.Tensor], torch.Tensor] = "linear",
        *,
        velocity_scale: float | None = None,
    ):
        if isinstance(mapping, str):
            if mapping not in _MAPPINGS:
                raise ValueError(
                    f"mapping must be one of {sorted(_MAPPINGS)} or a callable, "
                    f"got {mapping!r}."
                )
            mapping = _MAPPINGS[mapping]
        elif not callable(mapping):
            raise TypeError(f"mapping must be a str or a callable, got {mapping!r}.")
        if velocity_scale is not None and not (
            math.isfinite(velocity_scale) and velocity_scale > 0
        ):
            raise ValueError(
                f"velocity_scale must be None or a finite number > 0, got {velocity_scale}."
            )
        super().__init__(
            in_keys=["theta", "theta_dot"],
            out_keys=["observation", (TRUTH, "theta"), (TRUTH, "theta_dot")],
        )
        self.mapping = mapping
        self.velocity_scale = velocity_scale

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        theta = next_tensordict.get("theta")
        theta_dot = next_tensordict.get("theta_dot")
        observation = self.mapping(theta)
        if self.velocity_scale is not None:
            observation = torch.cat(
                [observation, 0.5 + theta_dot * self.velocity_scale], dim=-1
            )
        next_tensordict.set("observation", observation.clamp(0, 1).to(torch.float32))
        next_tensordict.set((TRUTH, "theta"), theta)
        next_tensordict.set((TRUTH, "theta_dot"), theta_dot)
        return next_tensordict.exclude("theta", "theta_dot", inplace=True)

    forward = _call

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            if key not in observation_spec.keys():
                raise KeyError(
                    f"{type(self).__name__} needs {key!r} in the observation spec, "
                    f"found {list(observation_spec.keys())}."
                )
        theta = observation_spec.pop("theta")
        theta_dot = observation_spec.pop("theta_dot")
        observation_spec[TRUTH] = Composite(
            theta=theta, theta_dot=theta_dot, shape=observation_spec.shape
        )
        size = 1 if self.velocity_scale is None else 2
        observation_spec["observation"] = Bounded(
            low=0.0,
            high=1.0,
            shape=(*theta.shape[:-1], size),
            dtype=torch.float32,
            device=theta.device,
        )
        return observation_spec

    def __repr__(self) -> str:
        mapping = getattr(self.mapping, "__name__", repr(self.mapping)).lstrip("_")
        return (
            f"{type(self).__name__}(mapping={mapping}, "
            f"velocity_scale={self.velocity_scale})"
        )


class HideObservation(ObservationTransform):
    """Hides entries of an observation vector, e.g. the velocity of Gymnasium's pendulum.

    Removes the entries ``indices`` of the last dimension of ``in_key`` from the
    data and from the observation spec: the spec's last dimension shrinks by
    ``len(indices)`` and a :class:`~torchrl.data.Bounded` spec keeps the bounds of
    the remaining entries. Works on any env whose ``in_key`` spec is
    :class:`~torchrl.data.Bounded` or :class:`~torchrl.data.Unbounded`.

    Args:
        indices: entries to hide (negative indices count from the end).
        in_key: the observation key (default ``"observation"``), transformed in
            place.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> # Pendulum-v1 observes [cos theta, sin theta, theta_dot]: hide theta_dot.
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), HideObservation([2]))
        >>> env.observation_spec["observation"].shape
        torch.Size([2])
        >>> env.observation_spec["observation"].space.high
        tensor([1., 1.])
    """

    def __init__(self, indices: Sequence[int], in_key: NestedKey = "observation"):
        indices = [indices] if isinstance(indices, int) else list(indices)
        if not indices or not all(
            isinstance(i, int) and not isinstance(i, bool) for i in indices
        ):
            raise TypeError(f"indices must be a non-empty list of ints, got {indices!r}.")
        super().__init__(in_keys=[in_key], out_keys=[in_key])
        self.indices = indices
        self._keep_cache: dict[int, torch.Tensor] = {}

    def _keep(self, size: int) -> torch.Tensor:
        """The entries left visible in a vector of ``size`` entries."""
        keep = self._keep_cache.get(size)
        if keep is None:
            key = self.in_keys[0]
            for i in self.indices:
                if not -size <= i < size:
                    raise IndexError(
                        f"{type(self).__name__}: index {i} is out of range for {key!r} "
                        f"of size {size} (last dimension; valid indices {-size}..{size - 1})."
                    )
            hidden = {i % size for i in self.indices}
            if len(hidden) == size:
                raise ValueError(
                    f"{type(self).__name__}: indices {self.indices} hide every entry "
                    f"of {key!r} (size {size})."
                )
            keep = torch.tensor([i for i in range(size) if i not in hidden])
            self._keep_cache[size] = keep
        return keep

    def _apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        keep = self._keep(observation.shape[-1]).to(observation.device)
        return observation.index_select(-1, keep)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        key = self.in_keys[0]
        spec: TensorSpec = observation_spec[key]
        if not spec.shape:
            raise ValueError(
                f"{type(self).__name__}: {key!r} is a scalar (shape ()), nothing to index."
            )
        keep = self._keep(spec.shape[-1]).to(spec.device)
        shape = (*spec.shape[:-1], len(keep))
        if isinstance(spec, Bounded):
            new_spec = Bounded(
                low=spec.space.low.index_select(-1, keep),
                high=spec.space.high.index_select(-1, keep),
                shape=shape,
                dtype=spec.dtype,
                device=spec.device,
            )
        elif isinstance(spec, Unbounded):
            new_spec = Unbounded(shape=shape, dtype=spec.dtype, device=spec.device)
        else:
            raise TypeError(
                f"{type(self).__name__} supports Bounded and Unbounded specs; "
                f"{key!r} has {type(spec).__name__}."
            )
        observation_spec[key] = new_spec
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(indices={self.indices}, in_key={self.in_keys[0]!r})"


def last_action_transforms() -> list[Transform]:
    """The previous action appended to ``"observation"``: TorchRL's ``LastAction``, then ``CatTensors``.

    The observation becomes ``[observation, last action]`` (zeros at a reset),
    the agent's own efference copy beside what the task shows, as the recurrent
    agents of Ni et al.'s pomdp-baselines read it; ``"last_action"`` stays in the
    tensordict too. Nothing of the task's hidden state is added. Needs
    torchrl >= 0.15 (``LastAction``); on 0.14 it raises ``ImportError`` naming it.

    Examples:
        >>> from ctrnn_torchrl.envs import make_swingup_env
        >>> env = make_swingup_env(2, radians=True)
        >>> for t in last_action_transforms():
        ...     _ = env.append_transform(t)
        >>> roll = env.rollout(3)
        >>> roll["observation"].shape
        torch.Size([2, 3, 2])
        >>> bool((roll["next", "observation"][..., 1:] == roll["action"]).all())
        True
    """
    if LastAction is None:
        import torchrl

        raise ImportError(f"the last action as an input needs torchrl >= 0.15 (torchrl.envs.transforms.LastAction); "
                          f"torchrl {torchrl.__version__} is installed")
    return [LastAction(), CatTensors(["observation", "last_action"], "observation", del_keys=False, sort=False)]


class ObservationNoise(ObservationTransform):
    """Gaussian noise of std ``sigma`` on what the agent sees: ``observation + sigma * N(0, 1)``, at every step and reset.

    The noise has its own generator (seeded by ``seed``; its state is in the
    transform's ``state_dict``, so a checkpointed env resumes the same noise), so
    that it is the same in every run of a seed, and an evaluation env seeded
    alike sees the same noise whatever else drew random numbers.

    Args:
        sigma: the noise's std, in the observation's units (>= 0).

    Keyword Args:
        seed: seeds the noise's generator (default 0).
        in_keys: the entries noised. Defaults to ``["observation"]``.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), ObservationNoise(0.1, seed=3))
        >>> clean = TransformedEnv(GymEnv("Pendulum-v1"))
        >>> a, b = env.reset(seed=0)["observation"], clean.reset(seed=0)["observation"]
        >>> 0 < float((a - b).abs().max()) < 1
        True
    """

    def __init__(self, sigma: float, *, seed: int = 0, in_keys: Sequence[NestedKey] = ("observation",)) -> None:
        if not (isinstance(sigma, (int, float)) and not isinstance(sigma, bool) and math.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"sigma must be a finite number >= 0, got {sigma!r}.")
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        self.sigma = float(sigma)
        self.generator = torch.Generator()
        self.generator.manual_seed(int(seed))

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        noise = torch.randn(obs.shape, generator=self.generator, dtype=torch.float32)
        return obs + (self.sigma * noise).to(obs.dtype)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        for key in self.in_keys:  # noised, a bounded observation is bounded no more
            spec = observation_spec[key]
            observation_spec[key] = Unbounded(shape=spec.shape, dtype=spec.dtype, device=spec.device)
        return observation_spec

    def get_extra_state(self) -> dict:
        return {"generator": self.generator.get_state()}

    def set_extra_state(self, state: dict) -> None:
        if state:
            self.generator.set_state(state["generator"])
