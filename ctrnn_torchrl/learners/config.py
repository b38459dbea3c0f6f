"""The settings of one learner, and the named presets (the readings of ``docs/readings.md``)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import math
from types import MappingProxyType

__all__ = ["LearnerConfig", "PRESETS", "PER_LEARNER"]

# What each field takes: ("int", low), ("float", low, low_inclusive) for finite numbers, ("bool",),
# ("choice", values), ("opt", rule) for None or the rule, ("tau",) for a positive number or a list of them.
_RULES = {
    "hidden_size": ("int", 1), "context_size": ("int", 0), "tau": ("tau",), "tau_feedback": ("opt", ("float", 0, False)),
    "psi": ("float", 0, False), "learn_tau": ("bool",), "tau_value": ("float", 0, False), "phi": ("float", 0, False),
    "gate_lambda": ("float", 0, True, 1), "gate_normalize": ("bool",), "recompute_targets": ("bool",),
    "prediction_coeff": ("float", 0, True), "value_coeff": ("float", 0, True), "action_coeff": ("float", 0, True),
    "sigma_start": ("float", 0, True), "sigma_end": ("float", 0, True), "sigma_decay_trials": ("int", 1), "sigma_after_hold": ("opt", ("float", 0, True)),
    "sigma_spread": ("float", 1, True),
    "noise_correlation": ("float", 0, False), "sde_noise": ("float", 0, True),
    "sde_noise_end": ("opt", ("float", 0, True)), "param_noise": ("float", 0, True),
    "param_noise_end": ("opt", ("float", 0, True)), "param_noise_scope": ("choice", ("action", "output", "all")),
    "threshold_ratio": ("float", 0, False, 1), "threshold_window": ("opt", ("int", 1)), "epochs": ("int", 1),
    "lr": ("float", 0, False), "lr_end": ("opt", ("float", 0, False)), "lr_decay_trials": ("int", 1),
    "train_trials": ("int", 1), "train_on": ("choice", ("best", "recent", "best_recent")), "train_latest": ("bool",), "latest_gate": ("choice", ("td", "population", "critic_only")),
    "population_phi": ("float", 0, False), "keep_balance": ("bool",), "keep_best_margin": ("opt", ("float", 0, True)),
    "trials_per_update": ("int", 1), "capacity": ("int", 1), "failure_penalty_steps": ("int", 0),
    "reward_power": ("float", 0, False), "full_observation": ("bool",), "angle_mapping": ("choice", ("linear", "wrapped")), "max_steps": ("int", 1),
    "integrator": ("choice", ("rk4", "euler")),
}


def _describe(rule) -> str:
    kind = rule[0]
    if kind == "int":
        return f"an int >= {rule[1]}"
    if kind == "float":
        bound = f"{'>=' if rule[2] else '>'} {rule[1]}"
        upper = f" and <= {rule[3]}" if len(rule) > 3 else ""
        return f"a finite number {bound}{upper}"
    if kind == "bool":
        return "True or False"
    if kind == "choice":
        return "one of " + ", ".join(repr(c) for c in rule[1])
    if kind == "opt":
        return f"None or {_describe(rule[1])}"
    return "a positive finite number or a list of them"


def _ok(rule, value) -> bool:
    kind = rule[0]
    if kind == "int":
        return isinstance(value, int) and not isinstance(value, bool) and value >= rule[1]
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
        above = value >= rule[1] if rule[2] else value > rule[1]
        return above and (len(rule) < 4 or value <= rule[3])
    if kind == "bool":
        return isinstance(value, bool)
    if kind == "choice":
        return value in rule[1]
    if kind == "opt":
        return value is None or _ok(rule[1], value)
    values = list(value) if isinstance(value, (list, tuple)) else [value]
    return bool(values) and all(_ok(("float", 0, False), v) for v in values)


def _check(name: str, value) -> None:
    rule = _RULES.get(name)
    if rule is not None and not _ok(rule, value):
        raise ValueError(f"{name} must be {_describe(rule)}, got {value!r}.")



@dataclass(frozen=True)
class LearnerConfig:
    """Every knob of the swing-up learner; the paper leaves most unstated (``docs/readings.md``).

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
    ``train_trials`` stored trials chosen by ``train_on``: the ``"best"`` totals,
    the most ``"recent"`` (all of them while there are fewer), or the
    ``"best_recent"``: the best of those offered within the last
    ``threshold_window`` (100 without one) trials, plus, with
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

    The search's fields (each a deviation from the paper; ``docs/results.md``
    has what each gave): ``keep_balance`` undoes an update after which the
    network, run noise-free, no longer balances (``keep_best_margin``: one
    that lowers its noise-free return by more than the margin);
    ``angle_mapping`` observes the angle ``"linear"`` (the paper's reading)
    or ``"wrapped"``; ``noise_correlation`` is the OU noise's correlation time
    in control steps; ``sigma_after_hold`` sets the noise once a trial has
    held, ``sigma_spread`` spreads an update's K trials over geometrically
    spaced stds; ``sde_noise`` (state-dependent) and ``param_noise``
    (``param_noise_scope``: on the action unit's, the output units' or all
    weights) replace or add to the action noise; ``latest_gate`` and
    ``population_phi`` grade the trials just collected (``train_latest``);
    ``gate_lambda`` and ``gate_normalize`` shape Eq. 13's gate.

    The config is frozen and checks every field (type and range) when it is
    made: ``config.replace(phi=20.0)`` (or :func:`dataclasses.replace`) makes
    a changed, checked copy, and the :data:`PRESETS` cannot be changed in place.

    Examples:
        >>> cfg = PRESETS["default"].replace(phi=20.0)
        >>> cfg.phi, PRESETS["default"].phi, PRESETS["default"].trials_per_update
        (20.0, 50.0, 8)
        >>> LearnerConfig(epochs=2.5)
        Traceback (most recent call last):
        ...
        ValueError: epochs must be an int >= 1, got 2.5.
    """

    hidden_size: int = 10
    context_size: int = 3
    tau: float | list[float] = 5.0  # one value, or one per output then context unit
    tau_feedback: float | None = None  # the V and U units' own tau (with a one-value tau)
    psi: float = 10.0
    learn_tau: bool = False
    tau_value: float = 10.0
    phi: float = 50.0
    gate_lambda: float = 0.0
    gate_normalize: bool = False
    recompute_targets: bool = True
    prediction_coeff: float = 1.0
    value_coeff: float = 1.0
    action_coeff: float = 3.0
    sigma_start: float = 0.2
    sigma_end: float = 0.05
    sigma_decay_trials: int = 800
    sigma_after_hold: float | None = None
    sigma_spread: float = 1.0
    noise_correlation: float = 5.0
    sde_noise: float = 0.0
    sde_noise_end: float | None = None
    param_noise: float = 0.0
    param_noise_end: float | None = None
    param_noise_scope: str = "action"
    threshold_ratio: float = 0.8
    threshold_window: int | None = 100
    epochs: int = 30
    lr: float = 1e-2
    lr_end: float | None = None
    lr_decay_trials: int = 1000
    train_trials: int = 10
    train_on: str = "best"
    train_latest: bool = False
    latest_gate: str = "td"
    population_phi: float = 3.0
    keep_balance: bool = False
    keep_best_margin: float | None = None
    trials_per_update: int = 1
    capacity: int = 2000
    failure_penalty_steps: int = 5
    reward_power: float = 1.0
    full_observation: bool = False
    angle_mapping: str = "linear"
    max_steps: int = 120
    integrator: str = "rk4"


    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "tau" and isinstance(value, list):
                object.__setattr__(self, "tau", tuple(value))  # frozen all the way down
            _check(f.name, getattr(self, f.name))
        if isinstance(self.tau, tuple) and self.tau_feedback is not None:
            raise ValueError(
                f"tau_feedback goes with a one-value tau, got tau_feedback={self.tau_feedback}, tau={list(self.tau)}."
            )
        if self.latest_gate != "td" and not self.train_latest:
            raise ValueError(f"latest_gate={self.latest_gate!r} grades the trials just collected: it needs train_latest=True.")
        if self.latest_gate == "population" and self.trials_per_update < 2:  # (train_latest: checked above)
            raise ValueError("latest_gate='population' grades the trials just collected against each other: it needs "
                             f"train_latest=True and trials_per_update > 1, got {self.train_latest}, "
                             f"{self.trials_per_update}.")
        if self.lr_end is not None and not self.lr_end <= self.lr:
            raise ValueError(f"lr_end must lie in (0, lr={self.lr}], got {self.lr_end}.")
        if isinstance(self.tau, tuple) and self.learn_tau and min(self.tau) <= 1.0:
            raise ValueError(f"a learnt tau must start above dt=1, got tau={list(self.tau)}.")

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
    "train_trials", "reward_power", "param_noise", "param_noise_end", "gate_lambda", "sigma_after_hold", "sde_noise", "sde_noise_end", "sigma_spread",
    "population_phi",
)

_PRESETS: dict[str, LearnerConfig] = {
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
    # The best setting of the search (docs/results.md, docs/readings.md "The default preset"):
    # 8 trials per update and 200 Adam epochs on the database, an update undone
    # when it loses a noise-free balance (keep_balance), the angle observed
    # wrapped (upright is one input, 0.5, whichever way the pendulum swung up),
    # OU noise of correlation time 3 steps;
    # the value and action units without leak (tau 1; the paper has 5 for every
    # output and context unit), noise decaying to 0.02 and the learning rate to
    # 1e-3 over 12,800 and 16,000 trials.
    "default": LearnerConfig(
        trials_per_update=8,
        epochs=200,
        keep_balance=True,
        angle_mapping="wrapped",
        noise_correlation=3.0,
        tau_feedback=1.0,
        sigma_end=0.02,
        sigma_decay_trials=12_800,
        lr_end=1e-3,
        lr_decay_trials=16_000,
    ),
}

#: The named presets (read-only: ``PRESETS["default"].replace(...)`` makes a changed copy).
PRESETS = MappingProxyType(_PRESETS)

_missing = {f.name for f in dataclasses.fields(LearnerConfig)} ^ set(_RULES)
if _missing:  # every field is checked: a new field needs its rule
    raise RuntimeError(f"LearnerConfig fields without a rule in _RULES (or rules without a field): {sorted(_missing)}")
