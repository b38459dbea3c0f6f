"""The settings of one learner, and the named presets (the readings of ``docs/readings.md``)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import math
from types import MappingProxyType

from .._constants import TRIAL_STEPS

__all__ = ["LearnerConfig", "PRESETS", "PER_LEARNER"]

#: The largest finite float32: a setting beyond it would be an infinity in the networks' tensors.
FLOAT32_MAX = 3.4028234663852886e38

# What each field takes: ("int", low), ("float", low, low_inclusive) for finite numbers, ("bool",),
# ("choice", values), ("opt", rule) for None or the rule, ("tau",) for a positive number or a list of them.
_RULES = {
    "hidden_size": ("int", 1), "context_size": ("int", 0), "tau": ("tau",), "tau_feedback": ("opt", ("float", 0, False)),
    "psi": ("float", 0, False), "learn_tau": ("bool",), "tau_value": ("float", 0, False), "phi": ("float", 0, False),
    "recompute_targets": ("bool",), "prediction_coeff": ("float", 0, True), "value_coeff": ("float", 0, True),
    "action_coeff": ("float", 0, True), "sigma_start": ("float", 0, True), "sigma_end": ("float", 0, True),
    "sigma_decay_trials": ("int", 1), "noise_correlation": ("float", 0, False),
    "threshold_ratio": ("float", 0, False, 1), "threshold_window": ("opt", ("int", 1)), "epochs": ("int", 1),
    "lr": ("float", 0, False), "lr_end": ("opt", ("float", 0, False)), "lr_decay_trials": ("int", 1),
    "train_trials": ("int", 1), "train_on": ("choice", ("best", "recent")), "keep_balance": ("bool",),
    "trials_per_update": ("int", 1), "capacity": ("int", 1), "failure_penalty_steps": ("int", 0),
    "full_observation": ("bool",), "angle_mapping": ("choice", ("linear", "wrapped")), "max_steps": ("int", 1),
    "integrator": ("choice", ("rk4", "euler")), "keep_robust": ("bool",), "population_size": ("int", 1),
    "exploit_every": ("int", 1), "exploit_fraction": ("float", 0, False, 0.5), "td_lambda": ("float", 0, True, 1),
}


def _describe(rule) -> str:
    kind = rule[0]
    if kind == "int":
        return f"an int >= {rule[1]}"
    if kind == "float":
        bound = f"{'>=' if rule[2] else '>'} {rule[1]}"
        upper = f" and <= {rule[3]}" if len(rule) > 3 else f" and <= {FLOAT32_MAX:.4g} (the networks' float32)"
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
        if abs(value) > FLOAT32_MAX:  # every setting ends up in a float32 tensor: beyond this it is inf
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
    """The settings of one swing-up learner; the defaults are the paper's where it states them.

    The fields fall in three groups: what the paper states (Secs. 2-4), how
    this code reads what it leaves open (``docs/readings.md``, under the
    section named), and what the search for a dependable learner found to
    help (``docs/results.md``; the ``default`` preset sets them).

    Args (the paper's, Secs. 2-4):
        hidden_size (int): hidden units, Eq. 6 (Sec. 3). Default 10.
        context_size (int): context units; ``0`` is the ablation without context. Default 3.
        tau (float or list of float): Eq. 10's time constant, or one per unit (prediction, V, U, context). Default 5.
        learn_tau (bool): learn ``tau = dt + exp(.)``, the self-determined tau of Sec. 5. Default False.
        threshold_ratio (float): store a trial whose total beats this times the best total (Sec. 2.4). Default 0.8.
        max_steps (int): control steps of 50 ms per trial (Sec. 3). Default 120.
        failure_penalty_steps (int): steps of ``r = -1`` ending an over-rotated trial (Sec. 3; 0: none). Default 5.
        full_observation (bool): observe ``theta_dot`` too: the ablation without a hidden state. Default False.

    Args (the readings, ``docs/readings.md`` under the section named):
        psi (float): the output gain of Eq. 9 ("Output gain"). Default 10.
        tau_value (float): Eq. 2's time constant in control steps ("Value time constant"). Default 10.
        phi (float): the gain of Eq. 13's gate ``sigma(phi r_hat)`` ("Eq. 13 as a loss, and phi"). Default 50.
        recompute_targets (bool): TD targets from the current values, not collection's ("TD targets"). Default True.
        prediction_coeff (float): the weight of the prediction loss ("The theta output"). Default 1.
        value_coeff (float): the weight of the value loss of Eq. 12. Default 1.
        action_coeff (float): the weight of the action loss of Eq. 13. Default 3.
        sigma_start (float): the OU noise's first std, in output units ("Exploration noise"). Default 0.2.
        sigma_end (float): its std after ``sigma_decay_trials`` trials, linear in between. Default 0.05.
        sigma_decay_trials (int): the trials over which the noise's std decays. Default 800.
        noise_correlation (float): the OU noise's correlation time in control steps. Default 5.
        threshold_window (int or None): the best of the last this many trials (``None``: all time). Default 100.
        capacity (int): the trials a database holds, the oldest overwritten. Default 2000.
        epochs (int): full-batch Adam steps of BPTT per update ("Optimiser, learning rate"). Default 30.
        lr (float): Adam's learning rate. Default 1e-2.
        lr_end (float or None): if set, the rate decays linearly to it over ``lr_decay_trials``. Default None.
        lr_decay_trials (int): the trials of that decay. Default 1000.
        train_trials (int): the stored trials trained on per update ("Which stored trials"). Default 10.
        train_on (str): train on the ``"best"`` totals or the most ``"recent"`` stored trials. Default "best".
        angle_mapping (str): ``"linear"``, (theta + 2 pi) / 4 pi, or ``"wrapped"``, theta mod 2 pi. Default "linear".
        integrator (str): ``"rk4"``, 10 substeps per control step, or the paper's ``"euler"``. Default "rk4".

    Args (the search's findings, ``docs/results.md``):
        tau_feedback (float or None): the V and U units' own tau (with a one-value ``tau``). Default None.
        trials_per_update (int): K trials with one network, offered in turn, then one training. Default 1.
        keep_balance (bool): undo an update after which the network, noise-free, no longer balances. Default False.
        keep_robust (bool): noise-free trials of 20 s, and keep_balance also undoes the loss of a 20 s balance. Default False.
        population_size (int): consecutive learners of a batch that form one population (1: independent). Default 1.
        exploit_every (int): trials between a population's exploit steps (its worst copy its best). Default 400.
        exploit_fraction (float): the share of a population that copies, and that is copied, at each step. Default 0.4.
        td_lambda (float): the TD(lambda) advantage for r_hat in Eq. 12's target and Eq. 13's gate (0: TD(0)). Default 0.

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
    keep_balance: bool = False
    trials_per_update: int = 1
    capacity: int = 2000
    failure_penalty_steps: int = 5
    full_observation: bool = False
    angle_mapping: str = "linear"
    max_steps: int = TRIAL_STEPS
    integrator: str = "rk4"
    keep_robust: bool = False
    population_size: int = 1
    exploit_every: int = 400
    exploit_fraction: float = 0.4
    td_lambda: float = 0.0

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
        if self.keep_robust and not self.keep_balance:
            raise ValueError("keep_robust judges what keep_balance keeps: set keep_balance=True too.")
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
PER_LEARNER = ("phi", "tau_value", "sigma_start", "sigma_end", "sigma_decay_trials", "psi", "tau", "tau_feedback",
               "train_trials")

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
    # 1e-3 over 12,800 and 16,000 trials; since issue 26, the TD(0.8) advantage
    # in Eq. 12's target and Eq. 13's gate (td_lambda) and the kept network
    # judged by the 20 s test too (keep_robust).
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
        td_lambda=0.8,
        keep_robust=True,
    ),
}
# The default preset with its learners in populations of five (docs/readings.md, "Populations"):
# every 400 trials the two worst of each five copy the state of one of the two best.
_PRESETS["population"] = _PRESETS["default"].replace(population_size=5)

#: The named presets (read-only: ``PRESETS["default"].replace(...)`` makes a changed copy).
PRESETS = MappingProxyType(_PRESETS)

_missing = {f.name for f in dataclasses.fields(LearnerConfig)} ^ set(_RULES)
if _missing:  # every field is checked: a new field needs its rule
    raise RuntimeError(f"LearnerConfig fields without a rule in _RULES (or rules without a field): {sorted(_missing)}")
