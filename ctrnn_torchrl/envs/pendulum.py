"""The swing-up pendulum of Arie et al. (2007), Sec. 3 (Eq. 14), as a TorchRL env."""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import (
    Compose,
    EnvBase,
    InitTracker,
    ObservationNorm,
    RewardSum,
    StepCounter,
    TransformedEnv,
)

from .. import _native
from .._constants import TRIAL_STEPS
from .transforms import AngleOnlyObservation, last_action_transforms

__all__ = ["SwingUpPendulumEnv", "make_swingup_env"]

#: Over-rotation limit of Sec. 3: the trial fails once |theta| > 2 pi.
OVER_ROTATION = 2 * math.pi
#: Scale of the angular velocity in ``make_swingup_env(full_observation=True)``.
VELOCITY_SCALE = 1 / (8 * math.pi)
#: The angle's span in rad that each named mapping sends to ``[0, 1]`` (``make_swingup_env(radians=True)``).
ANGLE_SPANS = {"linear": 4 * math.pi, "wrapped": 2 * math.pi}

_DEFAULT_SUBSTEPS = {"rk4": 10, "euler": 1000}


# The integrators take floats (one pendulum, with math.sin) or float64 arrays (a
# batch, with np.sin): the same IEEE-754 operations in the same order, so a batch
# reproduces separate runs bit for bit (tests/test_envs.py checks it), while Python
# floats cost far less per operation than NumPy calls on one-element arrays.


def _rk4(theta, omega, drive, a, b, h, n, sin):
    """``n`` classical RK4 steps of size ``h`` of ``theta'' = a sin(theta) + b theta' + drive``."""
    hh, h6 = 0.5 * h, h / 6.0
    for _ in range(n):
        k1 = a * sin(theta) + b * omega + drive
        omega2 = omega + hh * k1
        k2 = a * sin(theta + hh * omega) + b * omega2 + drive
        omega3 = omega + hh * k2
        k3 = a * sin(theta + hh * omega2) + b * omega3 + drive
        omega4 = omega + h * k3
        k4 = a * sin(theta + h * omega3) + b * omega4 + drive
        theta = theta + h6 * (omega + 2.0 * (omega2 + omega3) + omega4)
        omega = omega + h6 * (k1 + 2.0 * (k2 + k3) + k4)
    return theta, omega


def _euler(theta, omega, drive, a, b, h, n, sin):
    """``n`` explicit Euler steps of size ``h`` (the paper's discretisation, Sec. 3)."""
    for _ in range(n):
        acc = a * sin(theta) + b * omega + drive
        theta = theta + h * omega
        omega = omega + h * acc
    return theta, omega


_INTEGRATORS = {"rk4": _rk4, "euler": _euler}


def _as_batch_size(batch_size: int | Sequence[int] | torch.Size | None) -> torch.Size:
    if batch_size is None:
        return torch.Size(())
    if isinstance(batch_size, int):
        batch_size = (batch_size,)
    batch_size = torch.Size(batch_size)
    if any(n < 1 for n in batch_size):
        raise ValueError(f"batch_size must hold positive sizes, got {tuple(batch_size)}.")
    return batch_size


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value}.")
    return value


def _check_non_negative(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value}.")
    return value


class SwingUpPendulumEnv(EnvBase):
    """The torque-limited pendulum of Arie et al. (2007), Sec. 3.

    The dynamics are Eq. 14, ``I theta'' = -1/2 m g l sin(theta) - gamma theta' + U``,
    with ``theta = 0`` hanging down and ``I = m l^2 / 3`` (a uniform rod about its
    end) unless ``inertia`` is given. Every trial starts at rest at the bottom,
    ``theta = theta' = 0``. The torque ``U`` is held for one control period
    (50 ms) while Eq. 14 is integrated in float64 numpy, vectorised over the batch.

    Keys:
        * ``"action"``: the torque ``U`` in N m, shape ``batch_size + (1,)``. Values
          beyond ``+-max_torque`` act as the limit; a NaN or infinite value raises
          a ``ValueError`` naming the batch index.
        * ``"theta"``: the *unwrapped* angle in rad, shape ``batch_size + (1,)``.
        * ``"theta_dot"``: the angular velocity in rad/s, shape ``batch_size + (1,)``.
        * ``"reward"``: ``r = ((1 - cos theta) / 2)^2`` of the state after the step
          (Sec. 3), in ``[0, 1]``; ``-1`` on an over-rotation step.
        * ``"done"`` / ``"terminated"``: ``True`` once ``|theta| > 2 pi`` (over-rotation,
          Sec. 3). Rewriting the rewards of the steps before it is left to the
          learner. The 6 s limit of a trial is :class:`~torchrl.envs.StepCounter`'s
          job (see :func:`make_swingup_env`).

    The env is stateful (the float64 state lives in the env) and batch-locked;
    ``batch_size=(N,)`` runs ``N`` independent pendulums in one vectorised step,
    each equal to a separate run, and a ``"_reset"`` mask (as sent by rollouts
    with ``break_when_any_done=False``) resets only the selected ones. It is
    deterministic: :meth:`set_seed` keeps TorchRL's contract but changes nothing.
    Over-rotation is checked on the state at the end of each control step.

    Keyword Args:
        mass: ``m`` in kg (paper: 0.5).
        length: ``l`` in m (paper: 1.4).
        gravity: ``g`` in m/s^2 (paper: 9.8).
        friction: ``gamma`` in N m s (paper: 0.1).
        max_torque: torque limit in N m (paper: 2.0).
        inertia: ``I`` in kg m^2; ``None`` for ``m l^2 / 3``.
        control_period: seconds per control step (paper: 0.05).
        integrator: ``"rk4"`` (default; 10 substeps match the exact ODE to about
            1e-7 rad over a 6 s trial) or ``"euler"``, the paper's explicit Euler
            (1000 substeps, i.e. 5e-5 s; about 1e-2 rad off over 6 s).
        substeps: integration steps per control period; ``None`` for the
            integrator's default (10 for RK4, 1000 for Euler).
        batch_size: ``None`` (unbatched), an int or a tuple.
        dtype: dtype of ``"theta"`` and ``"theta_dot"`` (default float32; the
            integration is float64 whatever this is).
        device: device of the output tensors (the integration runs on the CPU).
        native: integrate in the native kernels where they are built
            (:mod:`ctrnn_torchrl._native`; default), else in NumPy. Both are
            float64 and take the same steps; they differ by the rounding of ``sin``.

    Examples:
        >>> import torch
        >>> env = SwingUpPendulumEnv(batch_size=2)
        >>> td = env.reset()
        >>> td["action"] = torch.tensor([[2.0], [-5.0]])  # -5 acts as -2
        >>> td = env.step(td)
        >>> td["next", "theta"].shape, bool(td["next", "done"].any())
        (torch.Size([2, 1]), False)
        >>> rollout = env.rollout(120)
        >>> rollout["next", "reward"].shape
        torch.Size([2, 120, 1])
    """

    def __init__(
        self,
        *,
        mass: float = 0.5,
        length: float = 1.4,
        gravity: float = 9.8,
        friction: float = 0.1,
        max_torque: float = 2.0,
        inertia: float | None = None,
        control_period: float = 0.05,
        integrator: str = "rk4",
        substeps: int | None = None,
        batch_size: int | Sequence[int] | torch.Size | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        native: bool = True,
    ):
        if integrator not in _INTEGRATORS:
            raise ValueError(
                f"integrator must be one of {sorted(_INTEGRATORS)}, got {integrator!r}."
            )
        if substeps is None:
            substeps = _DEFAULT_SUBSTEPS[integrator]
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps must be an int >= 1, got {substeps!r}.")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating-point dtype, got {dtype}.")
        self.mass = _check_positive("mass", mass)
        self.length = _check_positive("length", length)
        self.gravity = _check_non_negative("gravity", gravity)
        self.friction = _check_non_negative("friction", friction)
        self.max_torque = _check_positive("max_torque", max_torque)
        self.inertia = _check_positive(
            "inertia", self.mass * self.length**2 / 3 if inertia is None else inertia
        )
        self.control_period = _check_positive("control_period", control_period)
        self.integrator = integrator
        self.substeps = substeps
        self.dtype = dtype
        self.native = bool(native)
        super().__init__(batch_size=_as_batch_size(batch_size), device=device or "cpu")
        # Eq. 14 divided by I: theta'' = a sin(theta) + b theta' + U / I.
        self._a = -0.5 * self.mass * self.gravity * self.length / self.inertia
        self._b = -self.friction / self.inertia
        self._integrate = _INTEGRATORS[integrator]
        shape = (*self.batch_size, 1)
        self._theta = np.zeros(shape)
        self._theta_dot = np.zeros(shape)
        self._make_spec()

    def _make_spec(self) -> None:
        shape = (*self.batch_size, 1)
        self.observation_spec = Composite(
            theta=Unbounded(shape=shape, dtype=self.dtype, device=self.device),
            theta_dot=Unbounded(shape=shape, dtype=self.dtype, device=self.device),
            shape=self.batch_size,
        )
        self.action_spec = Bounded(
            low=-self.max_torque,
            high=self.max_torque,
            shape=shape,
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=shape, dtype=torch.float32, device=self.device)
        done = Categorical(2, shape=shape, dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(
            done=done, terminated=done.clone(), shape=self.batch_size
        )

    def _torque(self, tensordict: TensorDictBase) -> np.ndarray:
        """Reads ``"action"`` as float64 numpy, checked and clipped to ``+-max_torque``."""
        action = tensordict.get("action", None)
        shape = (*self.batch_size, 1)
        if not isinstance(action, torch.Tensor):
            raise KeyError(
                f"{type(self).__name__}.step needs the torque under 'action' (shape {shape}); the tensordict has "
                f"{sorted(map(str, tensordict.keys(True, True)))}."
            )
        if action.shape != shape:
            raise ValueError(
                f"'action' must have shape batch_size + (1,) = {shape}, "
                f"got {tuple(action.shape)}."
            )
        torque = action.detach().cpu().numpy().astype(np.float64)
        finite = np.isfinite(torque)
        if not finite.all():
            bad = [tuple(int(i) for i in idx[:-1]) for idx in np.argwhere(~finite)]
            raise ValueError(
                f"'action' holds non-finite torques {torque[~finite].tolist()} at "
                f"batch index {', '.join(map(str, bad))} (batch_size "
                f"{tuple(self.batch_size)})."
            )
        return np.minimum(np.maximum(torque, -self.max_torque), self.max_torque)

    def _state_td(self, **entries: torch.Tensor) -> TensorDict:
        """The current state as ``"theta"`` and ``"theta_dot"`` (copies), plus ``entries``."""
        return TensorDict(
            {
                "theta": torch.tensor(self._theta, dtype=self.dtype, device=self.device),
                "theta_dot": torch.tensor(
                    self._theta_dot, dtype=self.dtype, device=self.device
                ),
                **entries,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _advance(self, drive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The state after one control period under the constant ``drive = U / I``.

        In the native kernels (:mod:`ctrnn_torchrl._native`) where they are
        built: the same float64 operations in the same order, with the C
        library's ``sin``; else in NumPy.
        """
        args = (self._a, self._b, self.control_period / self.substeps, self.substeps)
        lib = _native.library() if self.native else None
        if lib is not None:
            theta = np.array(self._theta, dtype=np.float64, order="C")
            omega = np.array(self._theta_dot, dtype=np.float64, order="C")
            drive = np.ascontiguousarray(drive, dtype=np.float64)
            lib.pendulum_advance(theta.size, theta.ctypes.data, omega.ctypes.data, drive.ctypes.data, *args,
                                 0 if self.integrator == "rk4" else 1)
            return theta, omega
        if self._theta.size > 1:
            return self._integrate(self._theta, self._theta_dot, drive, *args, np.sin)
        theta, theta_dot = self._integrate(
            self._theta.item(), self._theta_dot.item(), drive.item(), *args, math.sin
        )
        return np.full_like(self._theta, theta), np.full_like(self._theta_dot, theta_dot)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        torque = self._torque(tensordict)
        # Eq. 14 with U held over the control period (zero-order hold).
        self._theta, self._theta_dot = self._advance(torque / self.inertia)
        # Sec. 3: r = ((1 - cos theta) / 2)^2; over-rotation ends the trial with r = -1.
        terminated = np.abs(self._theta) > OVER_ROTATION
        reward = np.where(terminated, -1.0, ((1.0 - np.cos(self._theta)) / 2.0) ** 2)
        terminated = torch.tensor(terminated, device=self.device)
        return self._state_td(
            reward=torch.tensor(reward, dtype=torch.float32, device=self.device),
            terminated=terminated,
            done=terminated.clone(),
        )

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self._theta = np.zeros_like(self._theta)
            self._theta_dot = np.zeros_like(self._theta_dot)
        else:
            # Partial reset: only the masked pendulums go back to rest at the bottom.
            keep = ~reset.reshape(self._theta.shape).cpu().numpy()
            self._theta = np.where(keep, self._theta, 0.0)
            self._theta_dot = np.where(keep, self._theta_dot, 0.0)
        return self._state_td()

    def _set_seed(self, seed: int | None) -> None:
        """Eq. 14 and the start state are deterministic: there is nothing to seed."""

    def get_extra_state(self) -> dict:
        """The pendulums' angle and speed (float64), in :meth:`state_dict`: a checkpointed env resumes mid-trial."""
        return {"theta": torch.from_numpy(np.array(self._theta, dtype=np.float64)),
                "theta_dot": torch.from_numpy(np.array(self._theta_dot, dtype=np.float64))}

    def set_extra_state(self, state: dict) -> None:
        if state:
            self._theta = state["theta"].numpy().astype(np.float64).reshape(np.shape(self._theta))
            self._theta_dot = state["theta_dot"].numpy().astype(np.float64).reshape(np.shape(self._theta_dot))


def swingup_env_kwargs(config) -> dict:
    """The :func:`make_swingup_env` arguments that a learner's settings fix: the observation and the integrator.

    ``config`` is a ``LearnerConfig``, its dict, or the ``metadata["config"]`` of
    a loaded policy (what a run's ``policy.pt`` holds); missing entries take
    :func:`make_swingup_env`'s defaults. A saved controller must run in the env
    it learnt in: a policy trained on the wrapped angle sees another input in
    the linear one.

    Examples:
        >>> swingup_env_kwargs({"angle_mapping": "wrapped", "full_observation": False})
        {'full_observation': False, 'mapping': 'wrapped', 'integrator': 'rk4', 'radians': False, 'last_action': False}
    """
    get = config.get if isinstance(config, dict) else lambda name, default: getattr(config, name, default)
    return {"full_observation": bool(get("full_observation", False)), "mapping": get("angle_mapping", "linear"),
            "integrator": get("integrator", "rk4"), "radians": bool(get("radians", False)),
            "last_action": bool(get("last_action", False))}


def make_swingup_env(
    batch_size: int | Sequence[int] | None = None,
    *,
    full_observation: bool = False,
    max_steps: int = TRIAL_STEPS,
    mapping: str | Callable[[torch.Tensor], torch.Tensor] = "linear",
    radians: bool = False,
    last_action: bool = False,
    **env_kwargs,
) -> TransformedEnv:
    """The pendulum as the paper uses it: 6 s trials that observe only the angle.

    Composes :class:`SwingUpPendulumEnv` with
    :class:`~torchrl.envs.StepCounter` (``max_steps`` control steps, 120 = 6 s;
    truncation sets ``"truncated"`` and ``"done"``), :class:`AngleOnlyObservation`
    (``"observation"`` = the normalised angle; the true state is kept, for
    analysis only, under ``("truth", "theta")`` and ``("truth", "theta_dot")``),
    :class:`~torchrl.envs.InitTracker` (``"is_init"``) and
    :class:`~torchrl.envs.RewardSum` (``"episode_reward"``).

    Args:
        batch_size: ``None`` (unbatched), an int ``N`` or a tuple.

    Keyword Args:
        full_observation: ablation with the hidden state revealed:
            ``"observation"`` = ``[theta_norm, clip(0.5 + theta_dot / (8 pi), 0, 1)]``,
            shape ``batch_size + (2,)`` (``|theta_dot| <= 4 pi`` rad/s maps to
            ``[0, 1]``; the pendulum stays well inside that range).
        max_steps: control steps per trial (default 120, Sec. 3).
        mapping: angle normalisation of :class:`AngleOnlyObservation`
            (``"linear"``, ``"wrapped"`` or a callable).
        radians: the observation back in physical units, centred: an
            :class:`~torchrl.envs.ObservationNorm` after it maps ``0.5`` to 0 and
            the angle's ``[0, 1]`` to its span in rad (``linear``: ``[-2 pi, 2 pi]``,
            so the angle itself; ``wrapped``: ``[-pi, pi]``), the speed to rad/s. For
            learners whose inputs want unit scale (an MLP, a GRU); the paper's
            sigmoid network reads ``[0, 1]`` (the default).
        last_action: the previous torque appended to the observation (zero at
            a reset; :func:`~ctrnn_torchrl.envs.transforms.last_action_transforms`,
            torchrl >= 0.15): the agent's own efference copy, no part of the hidden state.
        **env_kwargs: passed to :class:`SwingUpPendulumEnv` (``mass``,
            ``integrator``, ...).

    Examples:
        >>> env = make_swingup_env(4)
        >>> rollout = env.rollout(200)
        >>> rollout["observation"].shape, rollout["next", "truth", "theta_dot"].shape
        (torch.Size([4, 120, 1]), torch.Size([4, 120, 1]))
        >>> "theta_dot" in env.observation_spec.keys()
        False
    """
    if radians and mapping not in ANGLE_SPANS:
        raise ValueError(f"radians=True needs mapping 'linear' or 'wrapped' (a known span), got {mapping!r}.")
    env = SwingUpPendulumEnv(batch_size=batch_size, **env_kwargs)
    observation = AngleOnlyObservation(
        mapping, velocity_scale=VELOCITY_SCALE if full_observation else None
    )
    transforms = [StepCounter(max_steps), observation]
    if radians:
        scale = [1.0 / ANGLE_SPANS[mapping]] + ([VELOCITY_SCALE] if full_observation else [])
        transforms.append(ObservationNorm(loc=torch.full((len(scale),), 0.5), scale=torch.tensor(scale),
                                          in_keys=["observation"], standard_normal=True))
    if last_action:
        transforms += last_action_transforms()
    return TransformedEnv(env, Compose(*transforms, InitTracker(), RewardSum()))
