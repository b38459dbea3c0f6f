"""Many independent swing-up learners trained together as one batched computation."""
from __future__ import annotations

import copy
import dataclasses
import functools
import os
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase

from .. import _native
from ..analysis.metrics import ROBUST_LAST, ROBUST_STEPS, is_balanced, is_hold, trial_mask
from ..data import ConsolidationReplayBuffer, apply_failure_penalty
from ..envs import make_swingup_env, swingup_env_kwargs
from ..envs.native import cell_weights, native_rollout, rollout_layout, swingup_kernel_env
from ..lifecycle.limits import check_memory
from ..modules import ActorCriticHead, CTRNNModule, TrialOUNoise
from ..objectives import CTRNNActorCriticLoss
from ..objectives.native_train import native_train_epochs
from .config import PER_LEARNER, LearnerConfig

__all__ = ["BatchedLearners", "DIVERGENCE_BOUND", "LearnerSchedules", "database_bytes"]

#: A learner diverged when a weight or a loss term is non-finite, or a weight's magnitude exceeds this: a
#: sigmoid network whose weights reach it is saturated through (``--set lr=1e6`` drives them to 6e6).
DIVERGENCE_BOUND = 1e6


def database_bytes(config: LearnerConfig, n: int, obs_size: int = 1) -> int:
    """What ``n`` learners' databases of ``config.capacity`` trials take once full (the storage is allocated at once).

    Per step: the observation and the next one, the action, V, the context units, the reward, the true
    angle and speed (float32), the termination and the mask.
    """
    per_step = 4 * (2 * obs_size + 5 + config.context_size) + 2
    return n * config.capacity * config.max_steps * per_step

# What a stored trial keeps: what the loss reads, plus the true state for the figures (where the env has it).
TRIAL_KEYS = ("observation", "action", "state_value", "ctrnn_context", ("next", "observation"), ("next", "reward"),
              ("next", "terminated"), ("next", "truth", "theta"), ("next", "truth", "theta_dot"))

# What the loss reads of a stored trial.
LOSS_KEYS = ("observation", ("next", "observation"), "action", ("next", "reward"), "mask", "state_value")


@dataclass(frozen=True)
class LearnerSchedules:
    """The settings of the update that may differ between the learners of a batch, one value each (``[N]``).

    ``phi`` and ``tau_value`` go to the loss (Eqs. 5, 13); the exploration
    noise's std falls linearly from ``sigma_start`` to ``sigma_end`` over
    ``sigma_decay_trials`` trials (:meth:`sigma`). The learning rate's
    schedule is shared (``BatchedLearners.scheduler``).
    """

    phi: torch.Tensor
    tau_value: torch.Tensor
    sigma_start: torch.Tensor
    sigma_end: torch.Tensor
    sigma_decay_trials: torch.Tensor

    @classmethod
    def of(cls, configs: Sequence[LearnerConfig]) -> "LearnerSchedules":
        """Each learner's values, read from its config."""
        return cls(*(torch.tensor([getattr(c, f.name) for c in configs], dtype=torch.float32)
                     for f in dataclasses.fields(cls)))

    def sigma(self, trial: int) -> torch.Tensor:
        """Each learner's exploration std (output units) at ``trial``."""
        frac = (trial / self.sigma_decay_trials).clamp(max=1.0)
        return self.sigma_start + frac * (self.sigma_end - self.sigma_start)


class BatchedLearners:
    """``N`` independent CTRNN actor-critic learners (Sec. 2.3-2.4) run as one computation.

    Each learner has its own network weights, Adam state, consolidation
    database, best total and noise stream; they share one batched pendulum
    (``make_swingup_env(batch_size=N)``), one CTRNN module run over the stacked
    weights (``TensorDict.from_modules`` + ``to_module``: plain batched
    matmuls, no ``vmap``), and one loss pass. Learner ``k`` sees exactly what a
    single learner with the same seed and settings would (up to float rounding).
    With ``config.trials_per_update`` K > 1, the pendulum's batch is ``(N, K)``:
    each learner runs K trials at once, then trains once.

    Args:
        seeds: one seed per learner (initial weights and noise stream).
        config: the shared settings.
        overrides: optional per-learner settings, one dict per learner, for the
            fields in :data:`~ctrnn_torchrl.learners.config.PER_LEARNER`.

    Keyword Args:
        env_factory: ``env_factory(n)`` returns the env of ``n`` batched tasks, a
            TorchRL env with an ``"observation"`` key, a ``StepCounter`` and an
            ``InitTracker``, rewards in about ``[0, 1]`` (V is a sigmoid unit) and
            a bounded action spec. With ``trials_per_update`` K > 1 it is called
            with the batch shape ``(n, K)`` instead. Default: :func:`~ctrnn_torchrl.envs.make_swingup_env`
            with the config's observation, trial length and integrator.
        native: run each rollout of the swing-up env as one call of the native
            kernels (:mod:`ctrnn_torchrl.envs.native`) and BPTT in them
            (default ``True`` where they are built and the env is one they
            reproduce; ``False`` runs ``env.rollout`` and the torch BPTT). The
            native paths compute each learner alone, so a learner's numbers do
            not depend on its batch-mates.
        evaluate_every_update: after every update, run each learner's network
            noise-free from rest (:meth:`evaluate`) and return it with the
            update's results (``"evaluation"``, ``"balanced"``; with
            ``config.keep_robust`` the run lasts 20 s and ``"robust"`` is
            returned too); always on with ``config.keep_balance`` and with
            populations (``config.population_size`` > 1).

    With ``config.population_size`` P > 1 the batch is populations of P
    consecutive learners (the last one holds what is left, ``N mod P``; a
    population of one is a learner alone); every ``config.exploit_every``
    trials each population's worst learners copy the state of its best
    (:meth:`_exploit`): a learner's numbers then depend on its population's
    members, never on another population's.

    Examples:
        >>> learners = BatchedLearners([0, 1], LearnerConfig(epochs=2))
        >>> result = learners.update()
        >>> result["returns"].shape
        torch.Size([2])
    """

    _WEIGHTS = ("w_in", "w_rec", "b_hidden", "w_out", "b_out")

    def __init__(
        self,
        seeds: Sequence[int],
        config: LearnerConfig | None = None,
        overrides: Sequence[dict] | None = None,
        *,
        env_factory: Callable[[int], EnvBase] | None = None,
        native: bool = True,
        evaluate_every_update: bool = False,
    ) -> None:
        self.config = config = config or LearnerConfig()
        self.configs = _learner_configs(seeds, config, overrides)
        self.seeds, self.n = [int(s) for s in seeds], len(self.configs)
        self.trials_per_update = config.trials_per_update
        self.trial = 0  # trials collected per learner
        self.evaluate_every_update = evaluate_every_update
        self.schedules = LearnerSchedules.of(self.configs)
        obs_size = self._make_env(env_factory)
        self._make_networks(obs_size)
        self._kernel_env = swingup_kernel_env(self.env) if native and _native.available() else None
        self.native = self._kernel_env is not None
        self._eval_envs: dict[int, EnvBase] = {}
        self._kept: list | None = None  # keep_balance: each learner's last balanced (params, Adam moments, trial)
        self._make_populations()
        self._make_loss_and_optimizer()
        check_memory(database_bytes(config, self.n, obs_size),
                     f"capacity={config.capacity} ({self.n} learners' databases of {config.max_steps}-step trials)")
        self.buffers = [
            ConsolidationReplayBuffer(capacity=config.capacity, ratio=config.threshold_ratio,
                                      window=config.threshold_window, max_steps=config.max_steps)
            for _ in range(self.n)
        ]
        # Noise streams apart from the weight initialisation, one per learner.
        self.generators = [torch.Generator().manual_seed(10_000_019 + s) for s in self.seeds]
        self.native_train = self._native_train_ok()

    # ------------------------------------------------------------------ construction

    def _make_env(self, env_factory) -> int:
        """The env of ``N`` (``N x K``) tasks, checked; returns the observation's size."""
        self._default_env = env_factory is None
        if env_factory is None:
            env_factory = functools.partial(make_swingup_env, max_steps=self.config.max_steps,
                                            **swingup_env_kwargs(self.config))
        self._env_factory = env_factory
        batch = (self.n,) if self.trials_per_update == 1 else (self.n, self.trials_per_update)
        self.env = env_factory(batch[0] if len(batch) == 1 else batch)
        if self.env.batch_size != batch:
            raise ValueError(f"env_factory must return an env of batch size {batch}, got {tuple(self.env.batch_size)}.")
        spec = self.env.action_spec
        if spec.shape[-1:] != (1,):
            raise ValueError(f"the learners drive a one-dimensional action, the env's is of shape {tuple(spec.shape)}.")
        self.action_range = (float(spec.space.low.min()), float(spec.space.high.max()))
        if self.config.keep_robust and not self._default_env and self.config.max_steps < ROBUST_STEPS:
            raise ValueError(f"keep_robust runs noise-free trials of {ROBUST_STEPS} steps, which needs the default "
                             f"swing-up env (or an env_factory's trials of config.max_steps >= {ROBUST_STEPS} steps).")
        needs_truth = [name for name, on in (("keep_balance", self.config.keep_balance),
                                             ("population_size", self.config.population_size > 1),
                                             ("evaluate_every_update", self.evaluate_every_update)) if on]
        if needs_truth and ("truth", "theta") not in self.env.observation_spec.keys(True, True):
            raise ValueError(
                f"{', '.join(needs_truth)} test(s) the noise-free balance, which reads the true angle "
                "('truth', 'theta'): the env has none (a swing-up env from make_swingup_env has it); "
                "set keep_balance=False."
            )
        return self.env.observation_spec["observation"].shape[-1]

    def _make_networks(self, obs_size: int) -> None:
        """Each learner's CTRNN (its seed's weights), stacked; the policy with its noise, and without."""
        # Output units: the predicted observation, then V, then U (Sec. 2.3); V and U are fed back.
        self._units = {"value_index": obs_size, "action_index": obs_size + 1}
        modules = []
        for seed, cfg in zip(self.seeds, self.configs):
            torch.manual_seed(seed)
            modules.append(CTRNNModule(obs_size, cfg.hidden_size, context_size=cfg.context_size,
                                       output_size=obs_size + 2,
                                       tau=cfg.unit_tau(obs_size), learn_tau=cfg.learn_tau, psi=cfg.psi,
                                       feedback=tuple(self._units.values())))
        self.params = TensorDict.from_modules(*[m.cell for m in modules], as_module=True)
        self.module = modules[0]
        low, high = self.action_range
        batch = tuple(self.env.batch_size)
        self.noise = TrialOUNoise(self.config.max_steps, batch, correlation_steps=self.config.noise_correlation,
                                  low=low, high=high)
        head = ActorCriticHead(0, *self._units.values(), prediction_size=obs_size, low=low, high=high)
        self.policy = TensorDictSequential(self.module, head, self.noise)
        self._noise_free_policy = TensorDictSequential(self.module, head)
        self.env.append_transform(self.module.make_tensordict_primer())

    def _make_loss_and_optimizer(self) -> None:
        """The loss of Eqs. 12-13 over the stacked weights, Adam, and the learning rate's schedule."""
        config = self.config
        low, high = self.action_range
        self.loss = CTRNNActorCriticLoss(
            self.module, phi=self.schedules.phi, tau_value=self.schedules.tau_value, action_low=low,
            action_high=high, prediction_coeff=config.prediction_coeff, value_coeff=config.value_coeff,
            action_coeff=config.action_coeff, recompute_targets=config.recompute_targets, td_lambda=config.td_lambda,
            prediction_index=0,
            **self._units, ensemble_params=self.params, fused=True,
        )
        self.optimizer = torch.optim.Adam(self.params.parameters(), lr=config.lr)
        # Stepped once a trial; a constant factor 1 unless lr_end is set.
        self.scheduler = torch.optim.lr_scheduler.LinearLR(
            self.optimizer, start_factor=1.0, end_factor=(config.lr_end or config.lr) / config.lr,
            total_iters=config.lr_decay_trials,
        )

    def _make_populations(self) -> None:
        """Populations of ``population_size`` consecutive learners: each one's generator and scores."""
        size = self.config.population_size
        #: The populations, as lists of learner indices: ``population_size`` consecutive learners each, the rest last.
        self.populations = [list(range(p, min(p + size, self.n))) for p in range(0, self.n, size)]
        # one generator per population, seeded by its first learner: its exploit draws are its own
        self.population_generators = [torch.Generator().manual_seed(20_000_003 + self.seeds[members[0]])
                                      for members in self.populations] if size > 1 else []
        self._score_sum = torch.zeros(self.n, dtype=torch.float64)  # noise-free returns since the last exploit
        self._score_count = 0
        #: The exploit steps so far: ``(trial, target, source)``, learner indices.
        self.exploits: list[tuple[int, int, int]] = []

    def _native_train_ok(self) -> bool:
        """Whether the native kernels can run the epochs: plain Adam on the five weights, the fused loss."""
        group = self.optimizer.param_groups[0]
        plain_adam = (
            type(self.optimizer) is torch.optim.Adam and len(self.optimizer.param_groups) == 1
            and group["weight_decay"] == 0 and not group["amsgrad"] and not group["maximize"]
            and not group.get("capturable", False)
        )
        trainable = {k for k, v in self.params.items(True, True) if isinstance(v, torch.nn.Parameter)}
        return self.native and plain_adam and trainable == set(self._WEIGHTS) and self.loss.fused

    # ------------------------------------------------------------------ one update

    def update(self) -> dict:
        """One update of every learner: collect K trials, offer them to its database in turn, train once.

        Returns the trials' ``returns``, ``stored`` and ``holds`` (``[N]``, or
        ``[N, K]`` with ``trials_per_update`` K > 1), the ``rollout``, the
        ``losses``, the seconds spent (``collect_s``, ``train_s``) and, with
        ``evaluate_every_update`` or ``keep_balance``, each network's noise-free
        ``evaluation``, whether it is ``balanced``, and ``eval_s``; with
        ``keep_robust`` whether its 20 s run is ``robust``; with populations the
        update's ``exploits`` (:meth:`_population_step`). :attr:`trial`
        advances by K; the noise and learning-rate schedules count trials.
        """
        t0 = time.perf_counter()
        rollout = self.collect(self.sigma(self.trial))
        stored = self._offer(rollout)
        t1 = time.perf_counter()
        losses = self.train()
        for _ in range(self.trials_per_update):
            self.scheduler.step()
        t2 = time.perf_counter()
        self.trial += self.trials_per_update
        reward, mask = rollout.get(("next", "reward")).squeeze(-1), rollout.get("mask")
        holds = is_hold(reward, mask, rollout.get(("next", "terminated")).squeeze(-1), max_steps=self.config.max_steps)
        out = {"returns": (reward * mask).sum(-1), "stored": stored, "holds": holds, "rollout": rollout,
               "losses": losses, "collect_s": t1 - t0, "train_s": t2 - t1}
        populations = self.config.population_size > 1
        if self.evaluate_every_update or self.config.keep_balance or populations:
            t3 = time.perf_counter()
            evaluation, robust = self._evaluations()
            balanced = self.balanced(evaluation)
            if self.config.keep_balance:
                evaluation, balanced, robust = self._keep_balance(evaluation, balanced, robust)
            if populations:
                out["exploits"] = self._population_step(evaluation, balanced, robust)
            out.update(evaluation=evaluation, balanced=balanced, eval_s=time.perf_counter() - t3)
            if robust is not None:
                out["robust"] = robust
        return out

    def _evaluations(self) -> tuple[TensorDictBase, torch.Tensor | None]:
        """The update's noise-free trial of every network, ``[N, max_steps]``, and with ``keep_robust``
        whether it is robust: one run of 20 s from rest, whose first ``max_steps`` steps are the trial."""
        if not self.config.keep_robust:
            return self.evaluate(), None
        steps = max(ROBUST_STEPS, self.config.max_steps)
        raw = self._evaluate_raw(steps)
        evaluation = self._trials(raw[..., : self.config.max_steps].clone())
        long = self._trials(raw)
        theta = long.get(("next", "truth", "theta")).squeeze(-1)
        robust = is_balanced(theta, long.get("mask"), long.get(("next", "terminated")).squeeze(-1),
                             last=min(ROBUST_LAST, steps))
        return evaluation, robust

    run_trial = update  # the name of earlier versions

    def sigma(self, trial: int) -> torch.Tensor:
        """Each learner's exploration std (output units) at ``trial`` (:class:`LearnerSchedules`)."""
        return self.schedules.sigma(trial)

    @torch.no_grad()
    def collect(self, sigma: torch.Tensor | float) -> TensorDictBase:
        """One trial of every learner (K with ``trials_per_update``), noise std ``sigma`` (output units).

        Returns the trials ``[N, T]`` (``[N, K, T]``) with a ``"mask"`` key.
        """
        low, high = self.action_range
        self.noise.resample(torch.as_tensor(sigma, dtype=torch.float32) * (high - low), self.generators)
        rollout = self._rollout(self.env, self._kernel_env, self.config.max_steps, self.policy, self.noise.noise)
        return self._trials(rollout)

    def _offer(self, trials: TensorDictBase) -> torch.Tensor:
        """Each learner's trials to its database in turn (Sec. 2.4); which were stored, shaped as the returns."""
        stored = torch.zeros(trials.shape[:-1], dtype=torch.bool)
        for k, buf in enumerate(self.buffers):
            buf.extend(trials[k : k + 1] if self.trials_per_update == 1 else trials[k])
            stored[k] = buf.last_stored.reshape(stored[k].shape)
        return stored

    def train(self) -> dict:
        """``epochs`` Adam steps of BPTT on each learner's chosen stored trials.

        Where the native kernels are built (and ``learn_tau`` is off), the
        epochs run as one native call per update: the loss of
        :class:`~ctrnn_torchrl.objectives.CTRNNActorCriticLoss` (the same
        terms, the same gradients to float rounding: ``tests/test_fused.py``)
        and :class:`torch.optim.Adam`'s update, whose state it keeps in
        ``self.optimizer``. Otherwise the loss module and the optimizer run
        once an epoch.
        """
        batch = self._training_batch()
        if self.native_train:
            params = [self.params.get(name) for name in self._WEIGHTS]
            with self.params.to_module(self.module.cell):
                coef = cell_weights(self.module.cell)[5:]
            return native_train_epochs(self.loss, params, coef, batch, self.optimizer, self.config.epochs)
        for _ in range(self.config.epochs):
            out = self.loss(batch)
            total = out["loss_prediction"] + out["loss_value"] + out["loss_action"]
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            self.optimizer.step()
        return {k: float(v.detach()) for k, v in out.items()}

    def _training_batch(self) -> TensorDictBase:
        """Each learner's chosen stored trials, padded (mask false) to one width: ``[N, M, T]``."""
        parts = [(buf.best(cfg.train_trials) if cfg.train_on == "best" else buf.recent(cfg.train_trials))
                 .select(*LOSS_KEYS) for buf, cfg in zip(self.buffers, self.configs)]
        width = max(p.shape[0] for p in parts)
        padded = []
        for p in parts:
            if p.shape[0] < width:
                pad = p[:1].expand(width - p.shape[0], p.shape[1]).clone()
                pad.set("mask", torch.zeros_like(pad.get("mask")))
                p = torch.cat([p, pad], 0)
            padded.append(p)
        return torch.stack(padded, 0)

    # ------------------------------------------------------------------ noise-free trials and the balance

    @torch.no_grad()
    def evaluate(self, steps: int | None = None) -> TensorDictBase:
        """A noise-free trial of every learner's current network from rest (no learning), ``[N, T]``.

        One trial per learner (one batched rollout of ``N`` pendulums, whatever
        ``trials_per_update`` is). ``steps`` (default ``config.max_steps``) sets
        its length: e.g. 400 steps (20 s) for the robust balance test. A longer
        trial than the config's needs the default swing-up env (or the native path).
        """
        steps = self.config.max_steps if steps is None else int(steps)
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}.")
        return self._trials(self._evaluate_raw(steps))

    @torch.no_grad()
    def _evaluate_raw(self, steps: int) -> TensorDictBase:
        """The rollout of :meth:`evaluate`, before :meth:`_trials`."""
        if self.native:
            spec = {**self._kernel_env, "batch_size": (self.n,), "max_steps": steps}
            return self._rollout(None, spec, steps, self._noise_free_policy, torch.zeros(self.n, 1))
        return self._rollout(self._eval_env(steps), None, steps, self._noise_free_policy, None)

    def _eval_env(self, steps: int) -> EnvBase:
        """The env of ``N`` pendulums, one per learner, for :meth:`evaluate` (built once per length)."""
        if steps not in self._eval_envs:
            if self._default_env:
                env = make_swingup_env(self.n, max_steps=steps, **swingup_env_kwargs(self.config))
            elif steps == self.config.max_steps:
                env = self._env_factory(self.n)
            else:
                raise ValueError(
                    f"a noise-free trial of {steps} steps needs the default swing-up env; the env_factory's "
                    f"trials have config.max_steps={self.config.max_steps} steps."
                )
            env.append_transform(self.module.make_tensordict_primer())
            self._eval_envs[steps] = env
        return self._eval_envs[steps]

    def _rollout(self, env, spec, steps, policy, noise) -> TensorDictBase:
        """``env.rollout(steps, policy)`` with every learner's network, or the same in one native call."""
        with self.params.to_module(self.module.cell):
            if spec is not None:
                low, high = self.action_range
                keys, units = rollout_layout(self.module, self.policy[1])
                return native_rollout(spec, self.module.cell, steps, noise, action_low=low, action_high=high,
                                      keys=keys, **units)
            return env.rollout(steps, policy, break_when_any_done=False)

    def _trials(self, rollout: TensorDictBase) -> TensorDictBase:
        """A rollout as stored trials: the kept keys, the mask, the failure penalty (Sec. 3)."""
        rollout = rollout.select(*TRIAL_KEYS, strict=False)
        rollout.set("mask", trial_mask(rollout.get(("next", "terminated")).squeeze(-1)))
        if self.config.failure_penalty_steps:
            rollout = apply_failure_penalty(rollout, steps=self.config.failure_penalty_steps)
        return rollout

    @staticmethod
    def balanced(trials: TensorDictBase) -> torch.Tensor:
        """Which noise-free trials ``[N, T]`` are balanced (:func:`~ctrnn_torchrl.analysis.metrics.is_balanced`)."""
        theta = trials.get(("next", "truth", "theta"), None)
        if theta is None:
            raise KeyError("the balance test reads the true angle ('next', 'truth', 'theta'): the env has none.")
        return is_balanced(theta.squeeze(-1), trials.get("mask"), trials.get(("next", "terminated")).squeeze(-1))

    def _keep_balance(self, evaluation: TensorDictBase, balanced: torch.Tensor, robust: torch.Tensor | None = None):
        """``keep_balance``: undo an update that loses a learner's noise-free balance.

        Each learner keeps a copy of its best network: the latest balanced one,
        else the best by noise-free return. An update after which a learner
        that had balanced no longer does is undone: its weights and Adam
        moments go back to the kept copy, whose noise-free trial is reported
        for that update. With ``robust`` (``keep_robust``) the levels are
        three: robust (balanced over the last 15 s of 20 s), balanced, neither;
        an update that lowers the level of a learner that had balanced is undone,
        and the kept copy is the latest network of the highest level reached.
        """
        if self._kept is None:
            self._kept = [None] * self.n
        evaluation, balanced = evaluation.clone(), balanced.clone()
        level = _levels(balanced, robust)
        if robust is not None:
            robust = robust.clone()
        reward = evaluation.get(("next", "reward")).squeeze(-1)
        score = (reward * evaluation.get("mask")).sum(-1) + 1e3 * level.to(reward.dtype)
        for k, kept in enumerate(self._kept):
            kept_level = kept.get("level", int(kept["balanced"])) if kept is not None else 0
            if kept_level >= 1 and int(level[k]) < kept_level:
                self._restore(k, kept)
                evaluation[k], balanced[k] = kept["trial"], kept["balanced"]
                if robust is not None:
                    robust[k] = kept_level == 2
            elif (int(level[k]) >= 1 and int(level[k]) >= kept_level) or float(score[k]) >= (
                    kept["score"] if kept is not None else -float("inf")):
                self._kept[k] = {"params": self.params[k].detach().clone(), "moments": self._moments(k),
                                 "trial": evaluation[k].clone(), "score": float(score[k]), "balanced": bool(balanced[k]),
                                 "level": int(level[k])}
        return evaluation, balanced, robust

    # ------------------------------------------------------------------ populations: exploit

    def _population_step(self, evaluation: TensorDictBase, balanced: torch.Tensor,
                         robust: torch.Tensor | None) -> list:
        """Adds the update's noise-free returns to each learner's score; at an exploit step, :meth:`_exploit`.

        Returns the update's exploit steps (``(trial, target, source)``); the
        evaluation, ``balanced`` and ``robust`` of a learner that copied become its
        source's (in place): the copied network's noise-free trial is the source's.
        """
        reward = evaluation.get(("next", "reward")).squeeze(-1)
        self._score_sum += (reward * evaluation.get("mask")).sum(-1).double()
        self._score_count += 1
        every, k = self.config.exploit_every, self.trials_per_update
        if self.trial // every == (self.trial - k) // every:
            return []
        level = _levels(balanced, robust)
        score = 1e3 * level.double() + self._score_sum / self._score_count
        done = 2 if robust is not None else 1  # a learner at this level is left to itself
        events = self._exploit(score, level, done)
        for _, target, source in events:
            evaluation[target] = evaluation[source]
            balanced[target] = balanced[source]
            if robust is not None:
                robust[target] = robust[source]
        self._score_sum.zero_()
        self._score_count = 0
        return events

    def _exploit(self, score: torch.Tensor, level: torch.Tensor, done: int) -> list:
        """Each population's worst copy its best: truncation selection.

        In each population of P > 1 learners, the ``max(1, int(exploit_fraction * P))`` learners
        of the lowest ``score`` (ties: the later learner) that have not reached
        level ``done`` copy the state of one of as many of the highest score
        (drawn from the population's generator) if its score is higher
        (:meth:`copy_learner`). The copy explores on its own noise stream; no
        setting is perturbed (a perturbation of the noise and of phi did no
        better: ``docs/results.md``).
        """
        events = []
        for members, gen in zip(self.populations, self.population_generators):
            if len(members) < 2:
                continue
            q = max(1, int(self.config.exploit_fraction * len(members)))
            order = sorted(members, key=lambda k: (-float(score[k]), k))
            top, bottom = order[:q], order[-q:]
            for target in reversed(bottom):  # the worst first
                source = top[int(torch.randint(len(top), (1,), generator=gen))]
                if int(level[target]) >= done or not float(score[source]) > float(score[target]):
                    continue
                self.copy_learner(source, target)
                self.exploits.append((self.trial, target, source))
                events.append(self.exploits[-1])
        return events

    @torch.no_grad()
    def copy_learner(self, source: int, target: int) -> None:
        """Learner ``target`` takes learner ``source``'s state, all but its noise stream.

        What a learner's state holds, and what is copied: its network's
        parameters and their Adam moments (the optimizer goes on where the
        source's was); its database, with the bar of the 80% rule (the weights
        were fit to these trials; trained on its own, worse ones, a copy would
        be pulled back to them); ``keep_balance``'s kept copy (what an undo
        returns to); its per-learner settings (``phi``, ``tau_value``, the
        noise schedule, ``train_trials``) and its exploit score. Not copied:
        its noise generator, so that the copy explores on its own from here,
        its seed and name. The lr schedule and trial count are shared.
        """
        if source == target:
            return
        self.params[target].update_(self.params[source].detach().clone())
        for p in self.optimizer.state.values():
            for v in p.values():
                if torch.is_tensor(v) and v.dim():
                    v[target].copy_(v[source])
        self.buffers[target].load_state_dict(copy.deepcopy(self.buffers[source].state_dict()))
        if self._kept is not None:
            self._kept[target] = copy.deepcopy(self._kept[source])
        for f in dataclasses.fields(LearnerSchedules):
            getattr(self.schedules, f.name)[target] = getattr(self.schedules, f.name)[source]
        self.loss.phi.view(-1)[target] = self.loss.phi.view(-1)[source]
        self.loss.tau_value.view(-1)[target] = self.loss.tau_value.view(-1)[source]
        self.configs[target] = self.configs[source]
        self._score_sum[target] = self._score_sum[source]


    def _trained(self) -> list:
        """``(key, parameter)`` of the stacked parameters Adam trains."""
        return [(key, p) for key, p in self.params.items(True, True) if isinstance(p, torch.nn.Parameter)]

    def _moments(self, k: int) -> dict:
        """A copy of learner ``k``'s Adam moments, by ``(parameter key, state name)``."""
        state = self.optimizer.state
        return {(key, name): v[k].clone() for key, p in self._trained() for name, v in state.get(p, {}).items()
                if torch.is_tensor(v) and v.dim()}

    @torch.no_grad()
    def _restore(self, k: int, kept: dict) -> None:
        """Learner ``k``'s weights and Adam moments back to a kept copy."""
        self.params[k].update_(kept["params"])
        state = self.optimizer.state
        for key, p in self._trained():
            for name in state.get(p, {}):
                if (key, name) in kept["moments"]:
                    state[p][name][k].copy_(kept["moments"][(key, name)])

    # ------------------------------------------------------------------ policies and checkpoints

    def policy_of(self, k: int) -> TensorDictSequential:
        """Learner ``k``'s current network as a stand-alone, noise-free TorchRL policy.

        A copy: training the learners further leaves it unchanged. It reads and
        writes the same keys as the learners' policy; an env it runs in needs
        its recurrent state, ``env.append_transform(policy[0].make_tensordict_primer())``.
        """
        if not 0 <= k < self.n:
            raise IndexError(f"learner index {k} out of range for {self.n} learners.")
        return self.policy_from(self.params[k])

    def policy_from(self, params: TensorDictBase) -> TensorDictSequential:
        """A stand-alone, noise-free policy with one learner's parameters ``params`` (e.g. ``self.params[k].clone()``)."""
        module = copy.deepcopy(self.module)
        params.detach().to_module(module.cell, inplace=True)
        return TensorDictSequential(module, copy.deepcopy(self.policy[1]))

    def divergence(self, losses: dict | None = None, *, bound: float = DIVERGENCE_BOUND) -> list[str | None]:
        """Per learner, why it diverged (``None``: it did not): a non-finite loss term or weight, or a weight beyond ``bound``.

        ``losses`` is an update's ``"losses"`` (each learner's own terms where the native kernels trained it).
        """
        out: list[str | None] = [None] * self.n
        per = (losses or {}).get("per_learner")
        for k in range(self.n):
            if per is not None:
                bad = [name for name, v in per.items() if not bool(torch.isfinite(torch.as_tensor(v[k])).all())]
                if bad:
                    out[k] = f"{bad[0]} non-finite"
                    continue
            for name, value in self.params.items(True, True):
                w = value[k].detach()
                if not bool(torch.isfinite(w).all()):
                    out[k] = f"weights {name} non-finite"
                    break
                if w.numel() and float(w.abs().max()) > bound:
                    out[k] = f"weights {name} beyond {bound:g} ({float(w.abs().max()):.3g})"
                    break
        return out

    def state_dict(self) -> dict:
        """Everything a resumed run needs: weights, Adam and lr-schedule state, databases, noise streams, trial count."""
        return {
            "trial": self.trial,
            "params": self.params.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "buffers": [b.state_dict() for b in self.buffers],
            "generators": [g.get_state() for g in self.generators],
            "kept": self._kept,
            "populations": {"generators": [g.get_state() for g in self.population_generators],
                            "score_sum": self._score_sum.clone(), "score_count": self._score_count,
                            "exploits": list(self.exploits),
                            "schedules": {f.name: getattr(self.schedules, f.name).clone()
                                          for f in dataclasses.fields(LearnerSchedules)},
                            "configs": [dataclasses.asdict(c) for c in self.configs]},
            "seeds": self.seeds,
            "config": dataclasses.asdict(self.config),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restores a :meth:`state_dict` of learners built with the same seeds and config."""
        if state["seeds"] != self.seeds:
            raise ValueError(f"checkpoint is of seeds {state['seeds']}, not {self.seeds}.")
        self.trial = state["trial"]
        self.params.load_state_dict(state["params"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        for b, s in zip(self.buffers, state["buffers"]):
            b.load_state_dict(s)
        for g, s in zip(self.generators, state["generators"]):
            g.set_state(s)
        self._kept = state.get("kept")
        populations = state.get("populations")
        if populations is not None:
            for g, s in zip(self.population_generators, populations["generators"]):
                g.set_state(s)
            self._score_sum.copy_(populations["score_sum"])
            self._score_count = populations["score_count"]
            self.exploits = list(populations["exploits"])
            self.configs = [LearnerConfig(**c) for c in populations["configs"]]
            for name, value in populations["schedules"].items():
                getattr(self.schedules, name).copy_(value)
            self.loss.phi.view(-1).copy_(self.schedules.phi)
            self.loss.tau_value.view(-1).copy_(self.schedules.tau_value)

    def save(self, path: str | os.PathLike, extra: dict | None = None) -> None:
        """Writes a checkpoint atomically (a kill during the write leaves the previous one)."""
        tmp = f"{path}.tmp"
        torch.save({"learners": self.state_dict(), **(extra or {})}, tmp)
        os.replace(tmp, path)


def _learner_configs(seeds: Sequence[int], config: LearnerConfig, overrides: Sequence[dict] | None) -> list:
    """Each learner's config: ``config`` with its overrides (checked: one per seed, only :data:`PER_LEARNER`)."""
    if len(seeds) < 1:
        raise ValueError("need at least one seed.")
    overrides = list(overrides) if overrides is not None else [{} for _ in seeds]
    if len(overrides) != len(seeds):
        raise ValueError(f"need one override dict per seed ({len(seeds)}), got {len(overrides)}.")
    for o in overrides:
        bad = set(o) - set(PER_LEARNER)
        if bad:
            raise ValueError(f"only {PER_LEARNER} may differ per learner, got {sorted(bad)}.")
    return [config.replace(**o) for o in overrides]


def _levels(balanced: torch.Tensor, robust: torch.Tensor | None) -> torch.Tensor:
    """Each learner's level in its noise-free test: 2 robust (and balanced), 1 balanced, 0 neither."""
    level = balanced.to(torch.int64)
    return level if robust is None else level + (balanced & robust).to(torch.int64)
