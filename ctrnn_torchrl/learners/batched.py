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
from ..analysis.metrics import is_balanced, is_hold, trial_mask
from ..data import ConsolidationReplayBuffer, apply_failure_penalty
from ..envs import make_swingup_env, swingup_env_kwargs
from ..envs.native import cell_weights, native_rollout, rollout_layout, swingup_kernel_env
from ..modules import ActorCriticHead, CTRNNModule, TrialOUNoise
from ..objectives import CTRNNActorCriticLoss
from ..objectives.native_train import native_train_epochs
from .config import PER_LEARNER, LearnerConfig

__all__ = ["BatchedLearners", "LearnerSchedules"]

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
            update's results (``"evaluation"``, ``"balanced"``); always on with
            ``config.keep_balance``.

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
        self._make_loss_and_optimizer()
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
        needs_truth = [name for name, on in (("keep_balance", self.config.keep_balance),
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
            modules.append(CTRNNModule(obs_size, cfg.hidden_size, cfg.context_size, obs_size + 2,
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
            action_coeff=config.action_coeff, recompute_targets=config.recompute_targets, prediction_index=0,
            **self._units, ensemble_params=self.params, fused=True,
        )
        self.optimizer = torch.optim.Adam(self.params.parameters(), lr=config.lr)
        # Stepped once a trial; a constant factor 1 unless lr_end is set.
        self.scheduler = torch.optim.lr_scheduler.LinearLR(
            self.optimizer, start_factor=1.0, end_factor=(config.lr_end or config.lr) / config.lr,
            total_iters=config.lr_decay_trials,
        )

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
        ``evaluation``, whether it is ``balanced``, and ``eval_s``. :attr:`trial`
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
        if self.evaluate_every_update or self.config.keep_balance:
            t3 = time.perf_counter()
            evaluation = self.evaluate()
            balanced = self.balanced(evaluation)
            if self.config.keep_balance:
                evaluation, balanced = self._keep_balance(evaluation, balanced)
            out.update(evaluation=evaluation, balanced=balanced, eval_s=time.perf_counter() - t3)
        return out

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
        if self.native:
            spec = {**self._kernel_env, "batch_size": (self.n,), "max_steps": steps}
            rollout = self._rollout(None, spec, steps, self._noise_free_policy, torch.zeros(self.n, 1))
        else:
            rollout = self._rollout(self._eval_env(steps), None, steps, self._noise_free_policy, None)
        return self._trials(rollout)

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

    def _keep_balance(self, evaluation: TensorDictBase, balanced: torch.Tensor):
        """``keep_balance``: undo an update that loses a learner's noise-free balance.

        Each learner keeps a copy of its best network: the latest balanced one,
        else the best by noise-free return. An update after which a learner
        that had balanced no longer does is undone: its weights and Adam
        moments go back to the kept copy, whose noise-free trial is reported
        for that update.
        """
        if self._kept is None:
            self._kept = [None] * self.n
        evaluation, balanced = evaluation.clone(), balanced.clone()
        reward = evaluation.get(("next", "reward")).squeeze(-1)
        score = (reward * evaluation.get("mask")).sum(-1) + 1e3 * balanced.to(reward.dtype)
        for k, kept in enumerate(self._kept):
            if kept is not None and kept["balanced"] and not balanced[k]:
                self._restore(k, kept)
                evaluation[k], balanced[k] = kept["trial"], kept["balanced"]
            elif balanced[k] or float(score[k]) >= (kept["score"] if kept is not None else -float("inf")):
                self._kept[k] = {"params": self.params[k].detach().clone(), "moments": self._moments(k),
                                 "trial": evaluation[k].clone(), "score": float(score[k]), "balanced": bool(balanced[k])}
        return evaluation, balanced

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
