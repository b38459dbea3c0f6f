"""TorchRL's SAC with a recurrent memory (CTRNN, GRU, LSTM; or an MLP on the full observation), trained on replayed sequences.

The actor and the twin critics have a core each (the twins share theirs); the
replay buffer holds the collected steps in order and a ``SliceSampler`` draws
``--slices`` slices of ``--slice-len`` steps that never cross an episode's end
(an episode shorter than that, cut short by a termination, whole and padded)::

    env (one task, entries hidden) + the actor core's primer -> Collector (--frames-per-batch; on the swing-up
    the actor's TanhNormal sampled with OU noise over --explore-correlation steps)
    -> TensorDictReplayBuffer(LazyTensorStorage, SliceSampler(slice_len))
    -> per collected step, --utd updates: a batch of slices [slices, L] -> SACLoss in recurrent mode
       (twin Q, target critics by SoftUpdate, learnt entropy coefficient) on steps >= --burn-in

Every core starts each slice from the zero state and the first ``--burn-in``
steps only warm it. On the swing-up, ``--keep`` (its default) runs the 20 s
test after each balanced check, and ``policy.pt`` is the last policy that
passed it if the final one fails it.

    ctrnn-sac --env swingup --core ctrnn --seeds 0-4 --frames 96000 --out runs/sac_swingup
    ctrnn-sac --env swingup --core mlp --full-observation --out runs/sac_swingup
    ctrnn-sac --env-id Pendulum-v1 --core ctrnn gru lstm --frames 50000 --out runs/sac_pendulum
    ctrnn-play runs/sac_swingup/ctrnn/seed0/policy.pt

A run's checkpoint holds its replay buffer: a resumed run replays what it collected.
"""
from __future__ import annotations

import inspect
import functools
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SliceSampler
from torchrl.objectives import SoftUpdate

from .._constants import TRIAL_STEPS
from ..agents import Agent, AgentConfig, collector_devices, main as agent_main, setting
from ..agents.cli import build_parser as agent_parser
from ..data import pad_slices
from ..envs.pomdp import SWINGUP
from ..modules.agents import QHead, primers_of as primers, tanh_actor
from ..modules.cores import get_core, make_core
from ..modules.exploration import OUTanhNormalSample
from ..objectives.recurrent_sac import RecurrentSACLoss, sb3_target_entropy

__all__ = ["SACAgent", "SACConfig", "TASK_DEFAULTS", "build_parser", "main", "sb3_target_entropy"]


@dataclass(frozen=True)
class SACConfig(AgentConfig):
    """SAC's settings (sb3's defaults at 256 transitions a batch: 8 slices x 32 steps); ``None``: the task's."""

    frames: int = setting(96_000, "environment steps per run (the swing-up's 96000: 800 trials)", low=1)
    head: int = setting(256, "units of each of the two hidden layers of the heads", low=1)
    frames_per_batch: int = setting(200, "steps collected between rounds of updates, over all envs", low=1)
    num_envs: int = setting(1, "envs collected at once (one batched env; --utd counts every env's steps)", low=1)
    init_random_frames: int = setting(5000, "steps of uniformly random actions first", low=0)
    slices: int = setting(8, "slices per update", low=1)
    slice_len: int = setting(32, "steps per slice (L)", low=1)
    burn_in: int = setting(8, "first steps of a slice that only warm the state (< L; none for an mlp)", low=0)
    utd: float = setting(1.0, "updates per collected step", low=0, strict=True)
    lr: float = setting(3e-4, "Adam learning rate (actor, critics, alpha)", low=0, strict=True)
    gamma: float = setting(0.99, "discount", low=0, high=1)
    tau: float = setting(0.005, "target critics' soft-update rate", low=0, strict=True, high=1)
    buffer: int = setting(500_000, "replay capacity in steps", low=1)
    target_entropy: float | None = setting(None, "the entropy the learnt coefficient aims at, in nats of the "
                                                 "action box (default: sb3's, -dim(A) on the box scaled to [-1, 1])")
    alpha_init: float = setting(1.0, "the entropy coefficient's start (sb3's 1.0)", low=0, strict=True)
    obs_to_heads: bool = setting(False, "the heads read the current observation beside the core's features")
    explore_correlation: float = setting(0.0, "collect with the policy's noise correlated over this many steps "
                                              "(an OU sequence); 0: white, TorchRL's own sampling", low=0)

    def check(self) -> None:
        super().check()
        if self.burn_in >= self.slice_len:
            raise ValueError(f"burn_in: {self.burn_in} must lie in [0, slice_len {self.slice_len})")
        if self.buffer < self.slices * self.slice_len:
            raise ValueError(f"buffer: {self.buffer} must hold one batch of slices x slice_len steps")
        if self.frames_per_batch % self.num_envs:
            raise ValueError(f"frames_per_batch: {self.frames_per_batch} must be a whole number of steps of each of "
                             f"the {self.num_envs} envs (num_envs)")


#: Per task; why each departure from sb3's SAC (rad, OU noise, keep, gamma 0.9): docs/sac_pomdp.md.
TASK_DEFAULTS = {
    SWINGUP: dict(frames_per_batch=TRIAL_STEPS, init_random_frames=10 * TRIAL_STEPS, buffer=200_000, evals=20,
                  radians=True, explore_correlation=5.0, keep=True),
    "Pendulum-v1": dict(frames_per_batch=200, init_random_frames=2000, buffer=200_000, gamma=0.9, evals=10),
}
#: Per task, the CTRNN's settings there: centred, psi 8; on the swing-up 80 units, the GRU's parameters at 64 (each
#: tuned on seeds apart from the reported ones: docs/sac_pomdp.md).
CORE_DEFAULTS = {SWINGUP: {"ctrnn": dict(centred=True, psi=8.0, hidden=80)},
                 "Pendulum-v1": {"ctrnn": dict(centred=True, psi=8.0)}}
#: TorchRL >= 0.15's SliceSampler pads short slices itself (``output_layout="batch_time"``); on 0.14 pad_slices does.
BATCH_TIME = "output_layout" in inspect.signature(SliceSampler.__init__).parameters


class SACAgent(Agent):
    """Recurrent SAC: an actor core and a critic core shared by the twin Q heads, on replayed slices with a burn-in."""

    name = "sac"
    config_class = SACConfig
    task_defaults = TASK_DEFAULTS
    core_defaults = CORE_DEFAULTS
    actions = "box"
    replay_field = "buffer"

    def __init__(self, config: SACConfig, task, core: str, settings: dict, units: int, seed: int, device) -> None:
        super().__init__(config, task, core, settings, units)
        self._recurrent = get_core(core).recurrent
        env = task.make_env(config.num_envs, 1000 * seed)
        self.obs_size = env.observation_spec_unbatched["observation"].shape[-1]
        spec = env.action_spec_unbatched
        self.actor_core = make_core(core, self.obs_size, units, prefix="actor", settings=settings)
        self.critic_core = make_core(core, self.obs_size, units, prefix="q", settings=settings)
        self.cores = [self.actor_core, self.critic_core]
        skip = {"skip_key": "observation", "skip_size": self.obs_size} if config.obs_to_heads else {}
        self.policy, self.head = tanh_actor(self.actor_core, units, config.head, spec.space.low, spec.space.high, **skip)
        q_in = ["q_embed", "observation", "action"] if config.obs_to_heads else ["q_embed", "action"]
        self.qvalue = TensorDictModule(QHead(units + (self.obs_size if config.obs_to_heads else 0), spec.shape[-1],
                                             config.head), q_in, ["state_action_value"])
        self.spec = {"kind": core, "obs_size": self.obs_size, "hidden": units, "head": config.head,
                     "low": spec.space.low.tolist(), "high": spec.space.high.tolist(), "settings": settings,
                     "obs_to_heads": config.obs_to_heads, "memory_key": "actor_embed" if self._recurrent else None}
        collect = self.policy  # what acts in training: the actor, its noise correlated in time if asked
        if config.explore_correlation:
            collect = TensorDictSequential(self.policy, OUTanhNormalSample(spec.space.low, spec.space.high,
                                                                           config.explore_correlation))
        for p in primers(collect):
            env.append_transform(p)
        self.target_entropy = sb3_target_entropy(spec) if config.target_entropy is None else config.target_entropy
        self.loss = RecurrentSACLoss(self.head, self.qvalue, actor_core=self.actor_core, critic_core=self.critic_core,
                                     burn_in=config.burn_in if self._recurrent else 0, num_qvalue_nets=2,
                                     loss_function="l2", alpha_init=config.alpha_init, target_entropy=self.target_entropy)
        self.loss.make_value_estimator(gamma=config.gamma)
        actor_params = list(self.loss.actor_network_params.values(True, True)) + list(self.loss.actor_core.parameters())
        critic_params = (list(self.loss.qvalue_network_params.values(True, True))
                         + list(self.loss.critic_core_params.values(True, True)))
        self.optims = [torch.optim.Adam(actor_params, lr=config.lr), torch.optim.Adam(critic_params, lr=config.lr),
                       torch.optim.Adam([self.loss.log_alpha], lr=config.lr)]
        self.trained = actor_params + critic_params
        self.updater = SoftUpdate(self.loss, tau=config.tau)
        layout = {"output_layout": "batch_time"} if BATCH_TIME else {}
        # one env: a trajectory ends at its done; several: each batch stores env after env, so an episode's steps
        # are contiguous within a batch only, and a slice stays within one run of one trajectory id
        ends = {"end_key": ("next", "done")} if config.num_envs == 1 else {"traj_key": ("collector", "traj_ids")}
        sampler = SliceSampler(slice_len=config.slice_len, strict_length=False, **ends, **layout)
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(config.buffer, device=device), sampler=sampler,
                                             batch_size=config.slices * config.slice_len)
        self.frames_per_batch = fpb = config.frames_per_batch
        self.collector = Collector(env, collect, frames_per_batch=fpb, total_frames=-(-config.frames // fpb) * fpb,
                                   init_random_frames=config.init_random_frames, **collector_devices(device))
        self.learning_starts = config.init_random_frames
        self.debt, self.updates = 0.0, 0
        for module in (self.policy, self.loss):
            module.to(device)

    def primers(self) -> list:
        return primers(self.policy)

    def sample(self) -> TensorDictBase:
        """A batch ``[slices, slice_len]`` of slices, short ones padded, ``("collector", "mask")`` on the real steps."""
        sample = self.buffer.sample()
        return pad_slices(sample, self.config.slices, self.config.slice_len) if sample.ndim == 1 else sample

    def step(self, batch: TensorDictBase) -> dict:
        """One SAC step on a batch of slices ``[S, L]`` (the loss masks the burn-in); then the targets' soft update."""
        out = self.loss(batch)
        losses = {k: out[k] for k in ("loss_actor", "loss_qvalue", "loss_alpha")}
        for opt in self.optims:
            opt.zero_grad()
        sum(losses.values()).backward()
        for opt in self.optims:
            opt.step()
        self.updater.step()
        return {k: v.detach() for k, v in losses.items()}

    def update(self, batch, frames: int) -> dict:
        c = self.config
        self.buffer.extend(batch.reshape(-1))
        stats = []
        if frames >= c.init_random_frames and len(self.buffer) >= c.slices * c.slice_len:
            self.debt += c.utd * batch.numel()
            while self.debt >= 1:
                stats.append(self.step(self.sample()))
                self.debt -= 1
                self.updates += 1
        return {} if not stats else {**{key: torch.stack([s[key] for s in stats]).mean().item() for key in stats[0]},
                                     "alpha": self.loss.log_alpha.exp().item()}

    def parameters(self):
        return self.trained

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optims": [o.state_dict() for o in self.optims],
                "buffer": self.buffer.state_dict(), "debt": self.debt, "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        for o, s in zip(self.optims, state["optims"]):
            o.load_state_dict(s)
        self.buffer.load_state_dict(state["buffer"])
        self.debt, self.updates = state["debt"], state["updates"]

    def playback(self):
        return dict(self.spec), self.policy

    def describe(self) -> dict:
        return {"updates": self.updates, "burn_in": self.loss.burn_in, "target_entropy": self.target_entropy}


#: ``ctrnn-sac``'s flags, and ``ctrnn-sac`` itself: ``main(argv)`` trains every ``--core`` x ``--seeds``.
build_parser = functools.partial(agent_parser, SACAgent, doc=__doc__)
main = functools.partial(agent_main, SACAgent, doc=__doc__, title="SAC")
