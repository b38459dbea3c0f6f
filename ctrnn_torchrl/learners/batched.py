"""Many independent swing-up learners trained together as one batched computation."""
from __future__ import annotations

import copy
import dataclasses
import functools
import os
import time
from typing import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase

from .. import _native
from ..analysis.metrics import is_balanced, is_hold, trial_mask
from ..data import ConsolidationReplayBuffer, apply_failure_penalty
from ..envs import make_swingup_env, swingup_env_kwargs
from ..modules import ActorCriticHead, CTRNNModule, TrialOUNoise
from ..objectives import CTRNNActorCriticLoss
from ..objectives.native_train import native_train_epochs
from .config import PER_LEARNER, LearnerConfig
from ..envs.native import cell_weights, native_rollout, rollout_layout, swingup_kernel_env

__all__ = ["BatchedLearners"]

# What a stored trial keeps: what the loss reads, plus the true state for the figures (where the env has it).
TRIAL_KEYS = (
    "observation",
    "action",
    "state_value",
    "ctrnn_context",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
    ("next", "truth", "theta"),
    ("next", "truth", "theta_dot"),
)

# What the loss reads of a stored trial.
LOSS_KEYS = ("observation", ("next", "observation"), "action", ("next", "reward"), "mask", "state_value")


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
        >>> result = learners.run_trial()
        >>> result["returns"].shape
        torch.Size([2])
    """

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
        config = config or LearnerConfig()
        n = len(seeds)
        if n < 1:
            raise ValueError("need at least one seed.")
        overrides = list(overrides) if overrides is not None else [{} for _ in seeds]
        if len(overrides) != n:
            raise ValueError(f"need one override dict per seed ({n}), got {len(overrides)}.")
        for o in overrides:
            bad = set(o) - set(PER_LEARNER)
            if bad:
                raise ValueError(f"only {PER_LEARNER} may differ per learner, got {sorted(bad)}.")
        self.seeds = [int(s) for s in seeds]
        self.config = config
        self.configs = [config.replace(**o) for o in overrides]
        self.n = n
        self.trials_per_update = config.trials_per_update
        self.trial = 0  # trials collected per learner

        def per(name):
            return torch.tensor([getattr(c, name) for c in self.configs], dtype=torch.float32)

        self._default_env = env_factory is None
        if env_factory is None:
            env_factory = functools.partial(
                make_swingup_env, max_steps=config.max_steps, **swingup_env_kwargs(config),
            )
        self._env_factory = env_factory
        batch = (n,) if self.trials_per_update == 1 else (n, self.trials_per_update)
        self.env = env_factory(batch[0] if len(batch) == 1 else batch)
        if self.env.batch_size != batch:
            raise ValueError(f"env_factory must return an env of batch size {batch}, got {tuple(self.env.batch_size)}.")
        obs_size = self.env.observation_spec["observation"].shape[-1]
        spec = self.env.action_spec
        if spec.shape[-1:] != (1,):
            raise ValueError(f"the learners drive a one-dimensional action, the env's is of shape {tuple(spec.shape)}.")
        low, high = float(spec.space.low.min()), float(spec.space.high.max())
        self.action_range = (low, high)
        needs_truth = [name for name, on in (("keep_balance", config.keep_balance),
                                             ("evaluate_every_update", evaluate_every_update)) if on]
        if needs_truth and ("truth", "theta") not in self.env.observation_spec.keys(True, True):
            raise ValueError(
                f"{', '.join(needs_truth)} test(s) the noise-free balance, which reads the true angle "
                "('truth', 'theta'): the env has none (a swing-up env from make_swingup_env has it); "
                "set keep_balance=False."
            )
        # Output units: the predicted observation, then V, then U (Sec. 2.3); V and U are fed back.
        value_index, action_index = obs_size, obs_size + 1
        modules = []
        for seed, cfg in zip(self.seeds, self.configs):
            torch.manual_seed(seed)
            modules.append(
                CTRNNModule(
                    obs_size, cfg.hidden_size, cfg.context_size, obs_size + 2, tau=cfg.unit_tau(obs_size),
                    learn_tau=cfg.learn_tau, psi=cfg.psi, feedback=(value_index, action_index),
                )
            )
        self.params = TensorDict.from_modules(*[m.cell for m in modules], as_module=True)
        self.module = modules[0]
        self.noise = TrialOUNoise(config.max_steps, batch, correlation_steps=config.noise_correlation, low=low, high=high)
        head = ActorCriticHead(0, value_index, action_index, prediction_size=obs_size, low=low, high=high)
        self.policy = TensorDictSequential(self.module, head, self.noise)
        self._noise_free_policy = TensorDictSequential(self.module, head)
        self.env.append_transform(self.module.make_tensordict_primer())
        self._kernel_env = swingup_kernel_env(self.env) if native and _native.available() else None
        self.native = self._kernel_env is not None
        self._eval_envs: dict[int, EnvBase] = {}
        self.evaluate_every_update = evaluate_every_update
        self._kept: list | None = None  # keep_balance: each learner's last balanced (params, Adam moments, trial)
        self.loss = CTRNNActorCriticLoss(
            self.module,
            phi=per("phi"),
            tau_value=per("tau_value"),
            action_low=low,
            action_high=high,
            prediction_coeff=config.prediction_coeff,
            value_coeff=config.value_coeff,
            action_coeff=config.action_coeff,
            recompute_targets=config.recompute_targets,
            prediction_index=0,
            value_index=value_index,
            action_index=action_index,
            ensemble_params=self.params,
            fused=True,
        )
        self.optimizer = torch.optim.Adam(self.params.parameters(), lr=config.lr)
        # Stepped once a trial; a constant factor 1 unless lr_end is set.
        self.scheduler = torch.optim.lr_scheduler.LinearLR(
            self.optimizer, start_factor=1.0, end_factor=(config.lr_end or config.lr) / config.lr,
            total_iters=config.lr_decay_trials,
        )
        self.buffers = [
            ConsolidationReplayBuffer(
                capacity=config.capacity, ratio=config.threshold_ratio, window=config.threshold_window,
                max_steps=config.max_steps,
            )
            for _ in range(n)
        ]
        # Noise streams apart from the weight initialisation, one per learner.
        self.generators = [torch.Generator().manual_seed(10_000_019 + s) for s in self.seeds]
        self.native_train = self._native_train_ok()
        self.sigma_start, self.sigma_end = per("sigma_start"), per("sigma_end")
        self.sigma_decay_trials = per("sigma_decay_trials")

    def sigma(self, trial: int) -> torch.Tensor:
        """Each learner's exploration std (output units) at ``trial``: ``sigma_start`` -> ``sigma_end`` linearly."""
        frac = (trial / self.sigma_decay_trials).clamp(max=1.0)
        return self.sigma_start + frac * (self.sigma_end - self.sigma_start)

    @torch.no_grad()
    def collect(self, sigma: torch.Tensor | float) -> TensorDictBase:
        """One trial of every learner (K with ``trials_per_update``), noise std ``sigma`` (output units).

        Returns the trials ``[N, T]`` (``[N, K, T]``) with a ``"mask"`` key.
        """
        low, high = self.action_range
        sigma = torch.as_tensor(sigma, dtype=torch.float32)
        self.noise.resample(sigma * (high - low), self.generators)  # output -> action units
        rollout = self._rollout(self.env, self._kernel_env, self.config.max_steps, self.policy, self.noise.noise)
        return self._trials(rollout)

    @property
    def _indices(self) -> dict:
        """The output units the head reads (``value_index``, ``action_index``, ``prediction_index``)."""
        return rollout_layout(self.module, self.policy[1])[1]

    def _rollout(self, env, spec, steps, policy, noise) -> TensorDictBase:
        """``env.rollout(steps, policy)`` with every learner's network, or the same in one native call."""
        with self.params.to_module(self.module.cell):
            if spec is not None:
                low, high = self.action_range
                keys, indices = rollout_layout(self.module, self.policy[1])
                return native_rollout(spec, self.module.cell, steps, noise, action_low=low,
                                      action_high=high, keys=keys, **indices)
            return env.rollout(steps, policy, break_when_any_done=False)

    def _trials(self, rollout: TensorDictBase) -> TensorDictBase:
        """A rollout as stored trials: the kept keys, the mask, the failure penalty (Sec. 3)."""
        rollout = rollout.select(*TRIAL_KEYS, strict=False)
        rollout.set("mask", trial_mask(rollout.get(("next", "terminated")).squeeze(-1)))
        if self.config.failure_penalty_steps:
            rollout = apply_failure_penalty(rollout, steps=self.config.failure_penalty_steps)
        return rollout

    def _own(self, trials: TensorDictBase, k: int) -> TensorDictBase:
        """Learner ``k``'s trials of a :meth:`collect` result, as a batch of trials ``[K, T]``."""
        return trials[k : k + 1] if self.trials_per_update == 1 else trials[k]

    def _training_batch(self) -> TensorDictBase:
        """Each learner's chosen stored trials, padded (mask false) to one width: ``[N, M, T]``."""
        parts = []
        for buf, cfg in zip(self.buffers, self.configs):
            chosen = buf.best(cfg.train_trials) if cfg.train_on == "best" else buf.recent(cfg.train_trials)
            parts.append(chosen.select(*LOSS_KEYS))
        width = max(p.shape[0] for p in parts)
        padded = []
        for p in parts:
            if p.shape[0] < width:
                pad = p[:1].expand(width - p.shape[0], p.shape[1]).clone()
                pad.set("mask", torch.zeros_like(pad.get("mask")))
                p = torch.cat([p, pad], 0)
            padded.append(p)
        return torch.stack(padded, 0)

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
            return self._train_native(batch)
        for _ in range(self.config.epochs):
            out = self.loss(batch)
            total = out["loss_prediction"] + out["loss_value"] + out["loss_action"]
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            self.optimizer.step()
        return {k: float(v.detach()) for k, v in out.items()}

    _WEIGHTS = ("w_in", "w_rec", "b_hidden", "w_out", "b_out")

    def _native_train_ok(self) -> bool:
        group = self.optimizer.param_groups[0]
        plain_adam = (
            type(self.optimizer) is torch.optim.Adam and len(self.optimizer.param_groups) == 1
            and group["weight_decay"] == 0 and not group["amsgrad"] and not group["maximize"]
            and not group.get("capturable", False)
        )
        trainable = {k for k, v in self.params.items(True, True) if isinstance(v, torch.nn.Parameter)}
        return self.native and plain_adam and trainable == set(self._WEIGHTS) and self.loss.fused

    def _train_native(self, batch: TensorDictBase) -> dict:
        """All epochs of one update in the native kernels (see :meth:`train`)."""
        params = [self.params.get(name) for name in self._WEIGHTS]
        with self.params.to_module(self.module.cell):
            coef = cell_weights(self.module.cell)[5:]
        return native_train_epochs(self.loss, params, coef, batch, self.optimizer, self.config.epochs)

    def run_trial(self) -> dict:
        """Collect -> penalise -> offer to the databases -> train, for every learner.

        With ``trials_per_update`` K > 1, each learner collects K trials, offers
        them to its database in turn and trains once; the per-trial results
        (``returns``, ``stored``, ``holds``, ``rollout``) are then ``[N, K]``
        instead of ``[N]``, and :attr:`trial` advances by K.
        """
        t0 = time.perf_counter()
        rollout = self.collect(self.sigma(self.trial))
        stored = torch.zeros(rollout.shape[:-1], dtype=torch.bool)
        for k, buf in enumerate(self.buffers):
            buf.extend(self._own(rollout, k))
            stored[k] = buf.last_stored.reshape(stored[k].shape)
        t1 = time.perf_counter()
        losses = self.train()
        for _ in range(self.trials_per_update):  # the schedules count trials
            self.scheduler.step()
        t2 = time.perf_counter()
        self.trial += self.trials_per_update
        reward = rollout.get(("next", "reward")).squeeze(-1)
        mask = rollout.get("mask")
        returns = (reward * mask).sum(-1)
        holds = is_hold(reward, mask, rollout.get(("next", "terminated")).squeeze(-1), max_steps=self.config.max_steps)
        out = {
            "returns": returns, "stored": stored, "holds": holds, "rollout": rollout, "losses": losses,
            "collect_s": t1 - t0, "train_s": t2 - t1,
        }
        if self.evaluate_every_update or self.config.keep_balance:
            t3 = time.perf_counter()
            evaluation = self.evaluate()
            balanced = self.balanced(evaluation)
            if self.config.keep_balance:
                evaluation, balanced = self._keep_balance(evaluation, balanced)
            out.update(evaluation=evaluation, balanced=balanced, eval_s=time.perf_counter() - t3)
        return out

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
        evaluation = evaluation.clone()
        balanced = balanced.clone()
        reward = evaluation.get(("next", "reward")).squeeze(-1)
        score = (reward * evaluation.get("mask")).sum(-1) + 1e3 * balanced.to(reward.dtype)
        state = self.optimizer.state
        named = [(key, p) for key, p in self.params.items(True, True) if isinstance(p, torch.nn.Parameter)]
        for k in range(self.n):
            kept = self._kept[k]
            best = kept["score"] if kept is not None else -float("inf")
            if kept is not None and kept["balanced"] and not balanced[k]:
                with torch.no_grad():
                    self.params[k].update_(kept["params"])
                    for key, p in named:
                        for name in state.get(p, {}):
                            if (key, name) in kept["moments"]:
                                state[p][name][k].copy_(kept["moments"][(key, name)])
                evaluation[k] = kept["trial"]
                balanced[k] = kept["balanced"]
            elif balanced[k] or float(score[k]) >= best:
                moments = {
                    (key, name): v[k].clone()
                    for key, p in named for name, v in state.get(p, {}).items() if torch.is_tensor(v) and v.dim()
                }
                self._kept[k] = {"params": self.params[k].detach().clone(), "moments": moments,
                                 "trial": evaluation[k].clone(), "score": float(score[k]), "balanced": bool(balanced[k])}
        return evaluation, balanced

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
        spec = None
        if self.native:
            spec = {**self._kernel_env, "batch_size": (self.n,), "max_steps": steps}
            noise = torch.zeros(self.n, 1)
            env = None
        else:
            env = self._eval_env(steps)
            noise = None
        rollout = self._rollout(env, spec, steps, self._noise_free_policy, noise)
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

    def policy_of(self, k: int) -> TensorDictSequential:
        """Learner ``k``'s current network as a stand-alone, noise-free TorchRL policy.

        A copy: training the learners further leaves it unchanged. It reads and
        writes the same keys as the learners' policy; an env it runs in needs
        its recurrent state, ``env.append_transform(policy[0].make_tensordict_primer())``.
        """
        if not 0 <= k < self.n:
            raise IndexError(f"learner index {k} out of range for {self.n} learners.")
        module = copy.deepcopy(self.module)
        self.params[k].detach().to_module(module.cell, inplace=True)
        return TensorDictSequential(module, copy.deepcopy(self.policy[1]))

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
