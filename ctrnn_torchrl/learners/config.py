"""The settings of one learner, and the named presets (SPEC §2 readings)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["LearnerConfig", "PRESETS", "PER_LEARNER"]


@dataclass
class LearnerConfig:
    """Every knob of the swing-up learner; the paper leaves most unstated (SPEC §2).

    Network (Sec. 2.2, 3): ``hidden_size``, ``context_size``, ``tau``, ``psi``,
    ``learn_tau``; ``tau_feedback`` gives the value and action output units
    (the ones fed back as inputs) a time constant of their own (a deviation:
    the paper has one tau for all output and context units). TD and actor
    (Eqs. 5, 12, 13): ``tau_value``, ``phi``, ``recompute_targets`` and the
    loss coefficients. Exploration: OU noise on
    the action output with std decaying linearly from ``sigma_start`` to
    ``sigma_end`` over ``sigma_decay_trials`` trials, in output units (``[0, 1]``
    spans the torque range). Database (Sec. 2.4): a trial is stored if its total
    exceeds ``threshold_ratio`` x the best total of past trials, all of them
    (``threshold_window=None``, the paper) or the last ``threshold_window``.
    Training (Sec. 2.3): ``epochs`` Adam steps per update at ``lr`` on the
    ``train_trials`` stored trials chosen by ``train_on``: the ``"best"`` totals
    or the most ``"recent"`` (all of them while there are fewer), plus, with
    ``train_latest`` (a deviation from the paper, which trains on the database
    only), the trials just collected, stored or not: on them Eq. 13's gate
    ``sigma(phi r_hat)`` grades the policy's own noisy actions. With
    ``lr_end`` set, the learning rate decays linearly to it over
    ``lr_decay_trials`` trials (a deviation from the paper, which states no
    schedule: it steadies the policy once it has learnt). A terminated
    trial gets ``r = -1`` on its last ``failure_penalty_steps`` steps (Sec. 3;
    0 turns it off, for tasks where termination is not a failure).
    ``reward_power`` p != 1 (a deviation from the paper) trains on ``r ** p``
    (rewards in ``[0, 1]``, before the failure penalty): the database ranks
    trials and the TD error learns from it, while returns, holds and every
    reported number stay on the paper's reward. Upright (r = 1) keeps its
    value and a pendulum hovering 25 degrees off (r = 0.91) loses more.
    """

    hidden_size: int = 10
    context_size: int = 3
    tau: float | list[float] = 5.0  # one value, or one per output then context unit
    tau_feedback: float | None = None  # the V and U units' own tau (with a one-value tau)
    psi: float = 10.0
    learn_tau: bool = False
    tau_value: float = 10.0
    phi: float = 50.0
    recompute_targets: bool = True
    prediction_coeff: float = 1.0
    value_coeff: float = 1.0
    action_coeff: float = 3.0
    sigma_start: float = 0.2
    sigma_end: float = 0.05
    sigma_decay_trials: int = 800
    noise_correlation: float = 5.0
    threshold_ratio: float = 0.8
    threshold_window: int | None = 100
    epochs: int = 30
    lr: float = 1e-2
    lr_end: float | None = None
    lr_decay_trials: int = 1000
    train_trials: int = 10
    train_on: str = "best"
    train_latest: bool = False
    trials_per_update: int = 1
    capacity: int = 2000
    failure_penalty_steps: int = 5
    reward_power: float = 1.0
    full_observation: bool = False
    max_steps: int = 120
    integrator: str = "rk4"

    def __post_init__(self) -> None:
        if self.train_on not in ("best", "recent"):
            raise ValueError(f"train_on must be 'best' or 'recent', got {self.train_on!r}.")
        for name in ("hidden_size", "epochs", "train_trials", "max_steps", "capacity", "sigma_decay_trials",
                     "lr_decay_trials", "trials_per_update"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}.")
        if self.failure_penalty_steps < 0:
            raise ValueError(f"failure_penalty_steps must be >= 0, got {self.failure_penalty_steps}.")
        if self.context_size < 0:
            raise ValueError(f"context_size must be >= 0, got {self.context_size}.")
        if not min(self.tau if isinstance(self.tau, (list, tuple)) else [self.tau]) > 0:
            raise ValueError(f"tau must be positive, got {self.tau}.")
        if self.tau_feedback is not None and (isinstance(self.tau, (list, tuple)) or not self.tau_feedback > 0):
            raise ValueError(
                f"tau_feedback must be positive and goes with a one-value tau, got tau_feedback={self.tau_feedback}, "
                f"tau={self.tau}."
            )
        for name in ("psi", "tau_value", "phi", "lr", "noise_correlation", "reward_power"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}.")
        if self.lr_end is not None and not 0 < self.lr_end <= self.lr:
            raise ValueError(f"lr_end must lie in (0, lr={self.lr}], got {self.lr_end}.")
        if not 0 < self.threshold_ratio <= 1:
            raise ValueError(f"threshold_ratio must lie in (0, 1], got {self.threshold_ratio}.")

    def unit_tau(self, observation_size: int) -> list[float]:
        """Each unit's tau: the predicted observation, V, U, then the context units."""
        if isinstance(self.tau, (list, tuple)):
            return [float(t) for t in self.tau]
        feedback = self.tau if self.tau_feedback is None else self.tau_feedback
        return [self.tau] * observation_size + [feedback] * 2 + [self.tau] * self.context_size

    def replace(self, **changes) -> "LearnerConfig":
        """A copy with ``changes`` applied (unknown names raise)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(f"unknown LearnerConfig fields: {sorted(unknown)}.")
        return dataclasses.replace(self, **changes)


# Settings that may differ between the learners of one batch (tau: one value or one per unit).
PER_LEARNER = (
    "phi", "tau_value", "sigma_start", "sigma_end", "sigma_decay_trials", "psi", "tau", "tau_feedback",
    "train_trials", "reward_power",
)

PRESETS: dict[str, LearnerConfig] = {
    # Every reading as close to the paper as it allows: the all-time 80% rule,
    # one noise level, equal loss weights, training on all stored trials.
    "paper": LearnerConfig(
        threshold_window=None,
        sigma_start=0.1,
        sigma_end=0.1,
        action_coeff=1.0,
        train_on="recent",
        train_trials=64,
    ),
    # The best settings found (README, "Results"): 16 trials per update, the
    # value and action units without leak (tau 1; the paper has 5 for every
    # output and context unit), noise decaying to 0.02 and the learning rate
    # to 1e-3 over 800 and 1000 updates.
    "default": LearnerConfig(
        trials_per_update=16,
        tau_feedback=1.0,
        sigma_end=0.02,
        sigma_decay_trials=12_800,
        lr_end=1e-3,
        lr_decay_trials=16_000,
    ),
}
