"""TorchRL's recurrent PPO on POMDPs with a CTRNN, GRU, LSTM or MLP core: Gymnasium tasks with entries hidden, or the swing-up.

Only the memory differs between the cores; the rest is rl-baselines3-zoo's
``ppo_lstm`` recipe (the settings sb3-contrib's ``RecurrentPPO`` reaches its
benchmark with), written with TorchRL's pieces::

    env: the task, entries hidden -> VecNormV2 on the observation (frozen after --norm-freeze of the budget)
         -> DiscountedReturnScaling of the reward -> the cores' primers (+ the gSDE noise)
    Collector (num_envs x steps; the actor and the critic's core run, so every step stores both
    cores' states) -> GAE on the whole collected sequences (recurrent mode)
    -> epochs x minibatches of batch_size steps (chunks of seq_len, each from the state
       stored at its first step; "is_init" restarts it) of ClipPPOLoss -> Adam

The actor and the critic have a core each and an MLP head (one hidden layer);
the actor is a Gaussian whose noise is gSDE's (state-dependent, redrawn every
``--gsde`` steps) for box actions, a categorical for discrete ones.

    ctrnn-ppo --env-id Pendulum-v1 --core ctrnn gru lstm --seeds 0-4 --out runs/ppo_pendulum
    ctrnn-ppo --env-id CartPole-v1 --core ctrnn --seeds 0-4 --out runs/ppo_cartpole
    ctrnn-ppo --env swingup --core ctrnn --frames 600000 --out runs/ppo_swingup
    ctrnn-ppo --report runs/ppo_pendulum     # summary.md + learning_curve.png over all runs there
    ctrnn-play runs/ppo_swingup/ctrnn/seed0/policy.pt   # a swing-up controller, played

``policy.pt`` holds the actor noise-free, with its observation normalisation.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import VecNormV2, gSDENoise
from torchrl.modules import MLP, ValueOperator, set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from .._constants import TRIAL_STEPS
from ..agents import Agent, AgentConfig, collector_devices, main as agent_main, setting
from ..agents.cli import build_parser as agent_parser
from ..envs.pomdp import SWINGUP, DiscountedReturnScaling, gSDEResample
from ..modules.agents import ACTIVATIONS, NormalizeObservation, mean_actor, ppo_actor
from ..modules.cores import get_core, make_core, tau_spread

__all__ = ["PPOAgent", "PPOConfig", "TASK_DEFAULTS", "build_parser", "main"]


@dataclass(frozen=True)
class PPOConfig(AgentConfig):
    """PPO's settings (rl-zoo's names); ``None``: the task's (:data:`TASK_DEFAULTS`)."""

    num_envs: int = setting(8, "envs collected in parallel", low=1)
    steps: int = setting(128, "steps per env and batch", low=1)
    batch_size: int = setting(256, "steps per minibatch", low=1)
    seq_len: int = setting(128, "chunk length (divides --steps and --batch-size)", low=1)
    epochs: int = setting(10, "passes over each batch", low=1)
    lr: float = setting(3e-4, "Adam learning rate", low=0, strict=True)
    lr_schedule: str = setting("constant", "the rate constant or falling linearly to 0", choices=("constant", "linear"))
    gamma: float = setting(0.99, "discount", low=0, high=1)
    lmbda: float = setting(0.95, "GAE lambda", low=0, high=1)
    clip: float = setting(0.2, "PPO clip epsilon", low=0, strict=True)
    clip_schedule: str = setting("constant", "clip constant or falling linearly to 0", choices=("constant", "linear"))
    ent_coef: float = setting(0.0, "entropy bonus coefficient", low=0)
    vf_coef: float = setting(0.5, "value loss coefficient", low=0)
    max_grad_norm: float = setting(0.5, "gradient clipping norm", low=0, strict=True)
    gsde: int = setting(0, "steps between gSDE noise draws (box actions; 0: a state-independent std)", low=0)
    log_std_init: float = setting(0.0, "the initial log std of the exploration noise")
    norm_obs: bool = setting(True, "running normalisation of the observation (VecNormV2)")
    norm_reward: bool = setting(True, "the reward scaled by the running std of the discounted return")
    activation: str = setting("tanh", "the heads' hidden layer", choices=tuple(ACTIVATIONS))
    norm_freeze: float = setting(1.0, "the fraction of --frames after which the observation's statistics stop "
                                      "updating (1: never, as sb3's VecNormalize)", low=0, strict=True, high=1)

    def check(self) -> None:
        super().check()
        if self.steps % self.seq_len or self.batch_size % self.seq_len:
            raise ValueError(f"seq_len: {self.seq_len} must divide steps {self.steps} and batch_size {self.batch_size}")
        if (self.num_envs * self.steps) % self.batch_size:
            raise ValueError(f"batch_size: {self.batch_size} must divide the batch of num_envs x steps = "
                             f"{self.num_envs * self.steps}")
        if self.frames < self.num_envs * self.steps:
            raise ValueError(f"frames: {self.frames} is below one batch (num_envs x steps = {self.num_envs * self.steps})")


#: Per task, rl-baselines3-zoo's ppo_lstm.yml (commit 22e3ff2) where it departs from sb3's PPO defaults (PPOConfig's)
#: unless noted; why each departure of ours: docs/ppo_pomdp.md.
TASK_DEFAULTS = {
    "Pendulum-v1": dict(num_envs=4, steps=1024, batch_size=128, gamma=0.9, lr=1e-3, gsde=4, activation="relu",
                        lr_schedule="linear", norm_freeze=0.5),  # ours: rl-zoo's lr constant, no freeze
    "CartPole-v1": dict(steps=32, seq_len=32, epochs=20, gamma=0.98, lmbda=0.8, lr=1e-3, lr_schedule="linear",
                        clip_schedule="linear", activation="relu"),
    "MountainCarContinuous-v0": dict(steps=1024, seq_len=256, gamma=0.9999, lmbda=0.9, lr=7.77e-5, clip=0.1,
                                     ent_coef=0.00429, vf_coef=0.19, max_grad_norm=5.0, gsde=8, hidden=32),
    SWINGUP: dict(num_envs=16, steps=TRIAL_STEPS, batch_size=4 * TRIAL_STEPS, seq_len=TRIAL_STEPS, gamma=0.98, lr=1e-3,
                  gsde=4, norm_obs=False, activation="relu"),  # not in rl-zoo: Pendulum's settings on 16 whole 120-step trials per batch
}
#: Per task, the CTRNN's settings there (tuned on seeds apart from the reported ones: docs/ppo_pomdp.md).
CORE_DEFAULTS = {
    "Pendulum-v1": {"ctrnn": dict(centred=True, psi=8.0)},
    "CartPole-v1": {"ctrnn": dict(tau=lambda units: tau_spread(units, 1.5, 10.0))},  # one tau per unit, 1.5-10
    "MountainCarContinuous-v0": {"ctrnn": dict(centred=True, hidden=46)},  # 46 units: the LSTM's parameters at 32
    "FrozenLake-v1": {"ctrnn": dict(centred=True)},  # tuning seeds 5-9: every seed learns, 1 of 5 at the defaults
    # one tau per unit, 1.5-50, and psi 8: tuning seeds 5-6 both learn the cue, 0 of 2 at the defaults
    "cue50": {"ctrnn": dict(tau=lambda units: tau_spread(units, 1.5, 50.0), psi=8.0)},
}


class PPOAgent(Agent):
    """Recurrent PPO: an actor and a critic, a core each, trained by ClipPPOLoss on GAE over whole sequences."""

    name = "ppo"
    config_class = PPOConfig
    task_defaults = TASK_DEFAULTS
    core_defaults = CORE_DEFAULTS

    def __init__(self, config: PPOConfig, task, core: str, settings: dict, units: int, seed: int, device) -> None:
        super().__init__(config, task, core, settings, units)
        env = task.make_env(config.num_envs, 1000 * seed)
        self.obs_norm = None
        if config.norm_obs:
            self.obs_norm = VecNormV2(in_keys=["observation"], decay=1.0, eps=1e-4, reduce_batch_dims=True)
            env.append_transform(self.obs_norm)
        self.return_scaling = DiscountedReturnScaling(config.gamma) if config.norm_reward else None
        if self.return_scaling is not None:
            env.append_transform(self.return_scaling)
        self._make_networks(env, device)
        for primer in self.primers():
            env.append_transform(primer)
        self.gae = GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=self.critic, shifted=True,
                       average_gae=False)
        self.loss = ClipPPOLoss(self.loss_actor, self.critic, clip_epsilon=config.clip, entropy_coeff=config.ent_coef,
                                critic_coeff=config.vf_coef, loss_critic_type="l2", normalize_advantage=True)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=config.lr, eps=1e-5)  # sb3's Adam eps
        self.frames_per_batch = fpb = config.num_envs * config.steps
        batches = -(-config.frames // fpb)  # whole batches, at least --frames (as sb3 counts)
        self.collector = Collector(env, self.collect, frames_per_batch=fpb, total_frames=batches * fpb,
                                   **collector_devices(device))
        self.norm_frozen_at = None

    def _make_networks(self, env, device) -> None:
        """The cores, the actor (and its twin the loss scores), the critic, in rl-zoo's layout."""
        c, units = self.config, self.units
        self.obs_size = obs_size = env.observation_spec_unbatched["observation"].shape[-1]
        self.actor_core = make_core(self.kind, obs_size, units, prefix="actor", settings=self.settings)
        self.critic_core = make_core(self.kind, obs_size, units, prefix="critic", settings=self.settings)
        try:
            self.actor = ppo_actor(self.actor_core, units, c.head, env.action_spec_unbatched, activation=c.activation,
                                   gsde=c.gsde, log_std_init=c.log_std_init)
        except ValueError as err:
            raise ValueError(f"{self.task.name}: {err}") from None
        self.policy, self.loss_actor = self.actor.policy, self.actor.loss_actor
        self.cores = [self.actor_core, self.critic_core]
        n = self.actor.n_actions
        self._noise = ([lambda: gSDENoise(state_dim=c.head, action_dim=n, expand_specs=True),
                        lambda: gSDEResample(c.gsde)] if c.gsde and self.actor.action == "box" else [])
        self.critic = TensorDictSequential(self.critic_core, ValueOperator(
            MLP(in_features=units, out_features=1, num_cells=[c.head], activation_class=ACTIVATIONS[c.activation]),
            in_keys=["critic_embed"]))
        # the collector runs the critic's core too: every stored step carries the critic's state (as sb3-contrib's
        # RecurrentPPO keeps both LSTMs'), and GAE and each training chunk start the critic from it
        self.collect = TensorDictSequential(self.policy, self.critic_core)
        for module in (self.policy, self.critic, self.loss_actor):
            module.to(device)

    def primers(self) -> list:
        cores = [self.actor_core, self.critic_core] if get_core(self.kind).recurrent else []
        return [core.make_tensordict_primer() for core in cores] + [make() for make in self._noise]

    def eval_transforms(self) -> list:
        return [self.obs_norm.frozen_copy()] if self.obs_norm is not None else []

    def update(self, batch, frames: int) -> dict:
        c = self.config
        progress = max(0.0, 1.0 - frames / c.frames)  # rl-zoo's schedules: the progress left after this batch, 1 -> 0
        for group in self.optim.param_groups:
            group["lr"] = c.lr * (progress if c.lr_schedule == "linear" else 1.0)
        self.loss.clip_epsilon.fill_(c.clip * (progress if c.clip_schedule == "linear" else 1.0))
        if self.obs_norm is not None and c.norm_freeze < 1 and not self.obs_norm.frozen and frames >= c.norm_freeze * c.frames:
            self.obs_norm.freeze()  # the later batches are collected, trained on and evaluated with these statistics
            self.norm_frozen_at = frames
        chunks, per_minibatch = c.num_envs * c.steps // c.seq_len, c.batch_size // c.seq_len
        stats = []
        with set_recurrent_mode(True):
            with torch.no_grad():
                self.gae(batch)
            data = batch.reshape(c.num_envs, -1, c.seq_len).reshape(chunks, c.seq_len)
            for _ in range(c.epochs):
                for idx in torch.randperm(chunks).split(per_minibatch):
                    losses = self.loss(data[idx])
                    total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                    self.optim.zero_grad()
                    total.backward()
                    grad = nn.utils.clip_grad_norm_(self.loss.parameters(), c.max_grad_norm)
                    self.optim.step()
                    stats.append(torch.stack([losses["loss_objective"].detach(), losses["loss_critic"].detach(),
                                              losses["entropy"].detach(), grad]))
        self.collector.update_policy_weights_()
        return dict(zip(("loss_objective", "loss_critic", "entropy", "grad_norm"), torch.stack(stats).mean(0).tolist()))

    def parameters(self):
        return self.loss.parameters()

    def state_dict(self) -> dict:
        scaling = self.return_scaling
        return {"loss": self.loss.state_dict(), "optim": self.optim.state_dict(), "norm_frozen_at": self.norm_frozen_at,
                "returns": None if scaling is None or scaling.returns is None else scaling.returns.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])
        self.norm_frozen_at = state["norm_frozen_at"]
        if self.norm_frozen_at is not None:
            self.obs_norm.freeze()
        if self.return_scaling is not None:
            self.return_scaling.returns = state["returns"]

    def playback(self):
        c, a = self.config, self.actor
        norm = None if self.obs_norm is None else NormalizeObservation.of_vecnorm(self.obs_norm, "observation")
        spec = {"policy": "mean", "kind": self.kind, "obs_size": self.obs_size, "hidden": self.units, "head": c.head,
                "n_actions": a.n_actions, "activation": c.activation, "action": a.action, "settings": self.settings,
                "obs_norm": norm, "memory_key": "actor_embed" if get_core(self.kind).recurrent else None}
        module = mean_actor(self.actor_core, self.units, c.head, a.n_actions, activation=c.activation, action=a.action,
                            obs_norm=norm, latent=a.latent.module, out=a.out.module)
        return spec, module

    def describe(self) -> dict:
        return {"norm_frozen_at_frames": self.norm_frozen_at}


#: ``ctrnn-ppo``'s flags, and ``ctrnn-ppo`` itself: ``main(argv)`` trains every ``--core`` x ``--seeds``.
build_parser = functools.partial(agent_parser, PPOAgent, doc=__doc__)
main = functools.partial(agent_main, PPOAgent, doc=__doc__, title="PPO")
