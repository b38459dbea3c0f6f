"""TorchRL's SAC with a recurrent memory (CTRNN, GRU, LSTM; or an MLP on the full observation), trained on replayed sequences.

The actor and each of the twin critics have a core of their own; the replay
buffer holds the collected steps in order and a :class:`~torchrl.data.SliceSampler`
draws ``--slices`` slices of ``--slice-len`` steps that never cross an episode's
end (an episode shorter than that, cut short by a termination, whole and padded,
its padding out of the losses)::

    env (one task, entries hidden) + the actor core's primer -> Collector (--frames-per-batch; the actor's
    TanhNormal sampled with OU noise over --explore-correlation steps, OUTanhNormalSample: the swing-up's default)
    -> TensorDictReplayBuffer(LazyTensorStorage, SliceSampler(slice_len))
    -> per collected step, --utd updates: a batch of slices [slices, L] -> SACLoss in recurrent mode
       (twin Q, target critics by SoftUpdate, learnt entropy coefficient) on steps >= --burn-in

Every core of every network starts each slice from the zero state: the
sampler marks its first step ``"is_init"``, and the first ``--burn-in`` steps only warm the state —
their loss terms are masked out (an MLP has no state to warm: all its steps
count). Stored states are not used: the critics never act, so they have none,
and the actor's are those of an older policy. The swing-up's observation is in
rad (``make_swingup_env(radians=True)``; ``--no-radians``: the paper's ``[0, 1]``).

Evaluation (:mod:`ctrnn_torchrl.analysis.evaluation`): ``--eval-episodes``
noise-free episodes of the deterministic action from the seeded starts, the
state reset at each start, at ``--evals`` points; for the swing-up also the
balance test after every trial and the 20 s robust test at the end (``--keep``, the swing-up's default:
also after each balanced check, ``policy.pt`` then the last policy that passed it if the final one fails).

    python recipes/sac_pomdp.py --env swingup --core ctrnn --seeds 0-4 --frames 96000 --out runs/sac_swingup
    python recipes/sac_pomdp.py --env swingup --core mlp --full-observation --out runs/sac_swingup
    python recipes/sac_pomdp.py --env-id Pendulum-v1 --core ctrnn gru lstm --frames 50000 --out runs/sac_pendulum
"""
from __future__ import annotations

import argparse
import copy
import inspect
import json
import math
import sys
import time
from pathlib import Path

import torch
import torchrl
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SliceSampler
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode
from torchrl.modules.utils import get_primers_from_module
from torchrl.objectives import SoftUpdate
from torchrl.record.loggers import CSVLogger

from ..analysis.agents import report
from ..analysis.animation import TRIAL_STEPS
from ..analysis.evaluation import EVAL_EPISODES, evaluate_policy, summarize_returns
from ..analysis.metrics import ROBUST_LAST, ROBUST_STEPS, is_balanced, trial_mask
from ..data import pad_slices
from ..envs import check_hide, gym_spec, make_swingup_env
from ..envs.pomdp import DEFAULT_HIDE, SWINGUP, make_task_env
from ..envs.transforms import LastAction
from ..learners.cli import parse_ints
from ..modules.agents import QHead, tanh_actor
from ..modules.cores import KINDS, SET_HELP, core_parameters, make_core, parse_ctrnn_settings
from ..modules.exploration import OUTanhNormalSample
from ..modules.policy import save_agent_policy
from ..objectives.recurrent_sac import RecurrentSACLoss
from .ppo_pomdp import TASK_DEFAULTS as PPO_DEFAULTS

__all__ = ["TASK_DEFAULTS", "build_parser", "main", "make_loss", "parse_args", "sb3_target_entropy", "train"]

#: Settings per task: sb3's SAC defaults (lr 3e-4, two hidden layers of 256 in each head, one update
#: per collected step, 256 transitions a batch: here 8 slices x 32 steps, the first 8 a burn-in; tau
#: 0.005, gamma 0.99), the recurrent cores of 64 units. frames_per_batch: steps collected between rounds
#: of updates (the swing-up: one 6 s trial); utd: updates per collected step. radians (the swing-up's
#: observation in rad and rad/s, centred, not the paper's [0, 1]): on [0, 1] neither sb3's SAC nor this
#: recipe's learnt it with the speed observed (docs/sac_pomdp.md), in rad sb3's did. explore_correlation
#: (the swing-up's 5 steps, not sb3's white noise): white noise at 20 Hz barely moves the torque-limited
#: pendulum, and the recurrent agents' trials paid below 0.7 of ~85 for 160 trials with it; with OU noise
#: over 5 steps (the paper learner's) the CTRNN agent's paid 12-47 from trial 21 on (docs/sac_pomdp.md).
#: keep (the swing-up's; sb3 saves the final policy): every run that balanced lost it again before its end,
#: so after each balanced check the 20 s test runs, and policy.pt is the last policy that passed it when the
#: final one fails it, as the package's own learner undoes the updates that lose a balance.
#: ctrnn (the CTRNN's settings over CTRNN_DEFAULTS; --set overrides them): the swing-up's features centred,
#: as PPO's Pendulum and MountainCar CTRNNs: chosen on seed 0 (above the uncentred run at every evaluation
#: from trial 200 to 400), measured once on seeds 5-9; and psi 8, not 4 (as PPO's Pendulum CTRNN): on seeds 6
#: and 8 of that block, to 300 trials, seed 6 balanced at trial 217 (psi 4: none in 500) and seed 8 was ahead
#: to trial 240, level at 280; then measured once on fresh seeds 10-14: 3 of 5 balanced by trial 500 (221, 454,
#: 492), a fourth at 503 (docs/sac_pomdp.md).
#: Pendulum-v1: gamma 0.9 (the peer's, rl-zoo's PendulumNoVel RecurrentPPO, and pomdp-baselines' recurrent SAC
#: on Pendulum-V), not sb3's SAC default 0.99, and the CTRNN as the PPO recipe's Pendulum one (centred, psi 8):
#: at 0.99 seeds 0-1 ended at -599 and -323 after 50k frames; tuned on seeds 5-6, measured once on fresh
#: seeds 10-14 (docs/sac_pomdp.md).
TASK_DEFAULTS = {
    SWINGUP: dict(frames_per_batch=120, init_random_frames=1200, slices=8, slice_len=32, burn_in=8, utd=1.0,
                  lr=3e-4, gamma=0.99, tau=0.005, buffer=200_000, hidden=64, head=256, eval_every=4800,
                  radians=True, explore_correlation=5.0, keep=True, ctrnn=dict(centred=True, psi=8.0)),
    "Pendulum-v1": dict(frames_per_batch=200, init_random_frames=2000, slices=8, slice_len=32, burn_in=8, utd=1.0,
                        lr=3e-4, gamma=0.9, tau=0.005, buffer=200_000, hidden=64, head=256, eval_every=5000,
                        explore_correlation=0.0, keep=False, ctrnn=dict(PPO_DEFAULTS["Pendulum-v1"]["ctrnn"])),
}
GENERIC_DEFAULTS = dict(frames_per_batch=200, init_random_frames=5000, slices=8, slice_len=32, burn_in=8, utd=1.0,
                        lr=3e-4, gamma=0.99, tau=0.005, buffer=500_000, hidden=64, head=256, eval_every=10_000,
                        explore_correlation=0.0, keep=False)


# ----------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--report", type=Path, metavar="OUT", help="only rebuild OUT/summary.md and OUT/learning_curve.png")
    p.add_argument("--core", nargs="+", default=["ctrnn"], help=f"memory: {', '.join(KINDS)} (mlp: none)")
    p.add_argument("--env", choices=("gym", SWINGUP), default="gym",
                   help="gym: a Gymnasium id (--env-id); swingup: the paper's task from the angle alone")
    p.add_argument("--env-id", default="Pendulum-v1", help="Gymnasium id, or module:EnvId (default Pendulum-v1)")
    p.add_argument("--hide", type=parse_ints, default=None, help="observation entries to hide (default: the velocities)")
    p.add_argument("--full-observation", action="store_true",
                   help="the swing-up with theta_dot observed, Gymnasium tasks with nothing hidden (the fully observed bar)")
    p.add_argument("--seeds", type=parse_ints, default=[0], help="seeds, e.g. 0-4 (default 0)")
    p.add_argument("--frames", type=int, default=96_000, help="environment steps per run (default 96000: 800 trials)")
    p.add_argument("--out", type=Path, default=Path("runs/sac_pomdp"), help="output folder")
    p.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                   help=SET_HELP)
    for name, kind, text in (
        ("hidden", int, "units of each core"), ("head", int, "units of each of the two hidden layers of the heads"),
        ("frames-per-batch", int, "steps collected between rounds of updates"),
        ("init-random-frames", int, "steps of uniformly random actions first"),
        ("slices", int, "slices per update"), ("slice-len", int, "steps per slice (L)"),
        ("burn-in", int, "first steps of a slice that only warm the state (B < L; none for --core mlp)"),
        ("utd", float, "updates per collected step"), ("lr", float, "Adam learning rate (actor, critics, alpha)"),
        ("gamma", float, "discount"), ("tau", float, "target critics' soft-update rate"),
        ("buffer", int, "replay capacity in steps"), ("eval-every", int, "steps between evaluations"),
    ):
        p.add_argument(f"--{name}", type=kind, default=None, help=f"{text} (default: the task's)")
    p.add_argument("--target-entropy", type=float, default=None,
                   help="the entropy the learnt coefficient aims at, in nats of the action box "
                        "(default: sb3's, -dim(A) on the box scaled to [-1, 1])")
    p.add_argument("--alpha-init", type=float, default=1.0,
                   help="the entropy coefficient's start (default 1.0, sb3's; pomdp-baselines' recurrent SAC: 0.01)")
    p.add_argument("--radians", action=argparse.BooleanOptionalAction, default=None,
                   help="the swing-up's observation in rad (and rad/s), centred; --no-radians: the paper's [0, 1] "
                        "(default: the task's)")
    p.add_argument("--obs-to-heads", action=argparse.BooleanOptionalAction, default=False,
                   help="the heads read the current observation beside the core's features, as pomdp-baselines' "
                        "recurrent SAC (default: off)")
    p.add_argument("--last-action", action=argparse.BooleanOptionalAction, default=False,
                   help="each core reads the previous action beside the observation (zero at a reset), as "
                        "pomdp-baselines' recurrent SAC; torchrl >= 0.15 (default: off)")
    p.add_argument("--explore-correlation", type=float, default=None, metavar="STEPS",
                   help="collect with the policy's noise correlated over STEPS steps (an OU sequence in place of "
                        "white noise, modules.OUTanhNormalSample); 0: white, TorchRL's own sampling "
                        "(default: the task's, 5 on the swing-up, else 0)")
    p.add_argument("--keep", action=argparse.BooleanOptionalAction, default=None,
                   help="the swing-up's: after each balanced check the 20 s test, and policy.pt the last policy that "
                        "passed it if the final one fails it (default: on for the swing-up; --no-keep: the final)")
    p.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES,
                   help=f"noise-free episodes per evaluation (default {EVAL_EPISODES})")
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parses and checks the flags; every error is an argparse error (exit 2) before any folder is made."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.report is not None:
        parser.error("--report takes one folder and no other flag: --report OUT")
    bad = [c for c in args.core if c not in KINDS]
    if bad or len(set(args.core)) != len(args.core):
        parser.error(f"--core: expected distinct names among {', '.join(KINDS)}, got {' '.join(args.core)}")
    if len(set(args.seeds)) != len(args.seeds):
        parser.error(f"--seeds: a seed is given twice: {args.seeds}")
    if args.env == SWINGUP:
        if args.hide:
            parser.error("--hide: the swing-up observes the angle alone already; --hide is for --env gym")
        args.task, args.hide = SWINGUP, []
    else:
        if args.radians:
            parser.error("--radians is the swing-up's (--env swingup)")
        if args.keep:
            parser.error("--keep is the swing-up's (--env swingup): it keeps a policy by the 20 s balance test")
        if args.full_observation and args.hide:
            parser.error("--full-observation hides nothing: drop --hide")
        try:
            args.task = gym_spec(args.env_id).id
            hide = [] if args.full_observation else (DEFAULT_HIDE.get(args.task, []) if args.hide is None else args.hide)
            args.hide = check_hide(args.task, hide)
        except ValueError as err:
            parser.error(f"--{'hide' if str(err).startswith('hide') else 'env-id'}: {err}")
    defaults = TASK_DEFAULTS.get(args.task, GENERIC_DEFAULTS)
    for name, value in defaults.items():
        if name != "ctrnn" and getattr(args, name) is None:
            setattr(args, name, value)
    args.radians = bool(args.radians)
    for name in ("frames", "hidden", "head", "frames_per_batch", "slices", "slice_len", "buffer", "eval_every",
                 "eval_episodes"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not 0 <= args.burn_in < args.slice_len:
        parser.error(f"--burn-in must lie in [0, --slice-len {args.slice_len}), got {args.burn_in}")
    if args.init_random_frames < 0 or not (args.utd > 0 and math.isfinite(args.utd)) or not args.lr > 0:
        parser.error("--init-random-frames must be >= 0, --utd and --lr > 0")
    if not 0 <= args.gamma <= 1 or not 0 < args.tau <= 1:
        parser.error("--gamma must lie in [0, 1] and --tau in (0, 1]")
    if args.buffer < args.slices * args.slice_len:
        parser.error(f"--buffer {args.buffer} must hold one batch of --slices x --slice-len steps")
    if not (math.isfinite(args.explore_correlation) and args.explore_correlation >= 0):
        parser.error(f"--explore-correlation must be a finite number of steps >= 0, got {args.explore_correlation}")
    if not (math.isfinite(args.alpha_init) and args.alpha_init > 0):
        parser.error(f"--alpha-init must be a finite number > 0, got {args.alpha_init}")
    if args.target_entropy is not None and not math.isfinite(args.target_entropy):
        parser.error(f"--target-entropy must be finite, got {args.target_entropy}")
    if args.last_action and LastAction is None:
        parser.error(f"--last-action needs torchrl >= 0.15 (torchrl.envs.transforms.LastAction); "
                     f"torchrl {torchrl.__version__} is installed")
    try:
        args.ctrnn = parse_ctrnn_settings(args.set, args.hidden, defaults.get("ctrnn"))
    except ValueError as err:
        parser.error(f"--set: {err}")
    return args


# ----------------------------------------------------------------------------- agent


def make_agent(kind: str, args, env) -> dict:
    """The policy (actor core + head, which collects), the loss's heads over features, the two cores, and the actor's spec.

    The actor is a ``TanhNormal`` over the action box
    (:func:`~ctrnn_torchrl.modules.agents.tanh_actor`); the twin Q heads (SACLoss
    makes the pair and their targets) share one critic core.
    """
    obs_size = env.observation_spec_unbatched["observation"].shape[-1]
    spec = env.action_spec_unbatched
    if not isinstance(spec, Bounded):
        raise ValueError(f"{args.task}: SAC here needs a box action, got {spec}")
    ctrnn = args.ctrnn if kind == "ctrnn" else None
    actor_spec = {"kind": kind, "obs_size": obs_size, "hidden": args.hidden, "head": args.head,
                  "low": spec.space.low.tolist(), "high": spec.space.high.tolist(), "ctrnn": ctrnn,
                  "obs_to_heads": args.obs_to_heads}
    actor_core = make_core(kind, obs_size, args.hidden, prefix="actor", ctrnn=ctrnn)
    critic_core = make_core(kind, obs_size, args.hidden, prefix="q", ctrnn=ctrnn)
    skip = {"skip_key": "observation", "skip_size": obs_size} if args.obs_to_heads else {}
    policy, head = tanh_actor(actor_core, args.hidden, args.head, spec.space.low, spec.space.high, **skip)
    q_in = ["q_embed", "observation", "action"] if args.obs_to_heads else ["q_embed", "action"]
    qvalue = TensorDictModule(QHead(args.hidden + (obs_size if args.obs_to_heads else 0), spec.shape[-1], args.head),
                              q_in, ["state_action_value"])
    return {"policy": policy, "actor_head": head, "qvalue": qvalue, "actor_core": actor_core,
            "critic_core": critic_core, "cores": [actor_core, critic_core], "spec": actor_spec}


def make_loss(kind: str, args, agent: dict, action_spec: Bounded) -> dict:
    """The recipe's SAC on ``agent``: ``"loss"`` (:class:`RecurrentSACLoss`, twin Q, TD(0) at ``--gamma``, alpha from ``--alpha-init``),
    ``"updater"`` (the targets' :class:`~torchrl.objectives.SoftUpdate`), ``"optims"`` (Adam for the actor,
    the critics, alpha), ``"params"`` (the trained ones) and ``"target_entropy"`` (``--target-entropy``, else sb3's)."""
    target_entropy = sb3_target_entropy(action_spec) if args.target_entropy is None else args.target_entropy
    loss = RecurrentSACLoss(agent["actor_head"], agent["qvalue"], actor_core=agent["actor_core"],
                            critic_core=agent["critic_core"], burn_in=0 if kind == "mlp" else args.burn_in,
                            num_qvalue_nets=2, loss_function="l2", alpha_init=args.alpha_init,
                            target_entropy=target_entropy)
    loss.make_value_estimator(gamma=args.gamma)
    actor_params = list(loss.actor_network_params.values(True, True)) + list(loss.actor_core.parameters())
    critic_params = list(loss.qvalue_network_params.values(True, True)) + list(loss.critic_core_params.values(True, True))
    optims = [torch.optim.Adam(actor_params, lr=args.lr), torch.optim.Adam(critic_params, lr=args.lr),
              torch.optim.Adam([loss.log_alpha], lr=args.lr)]
    return {"loss": loss, "updater": SoftUpdate(loss, tau=args.tau), "optims": optims,
            "params": actor_params + critic_params, "target_entropy": target_entropy}


def sb3_target_entropy(spec: Bounded) -> float:
    """sb3's SAC target entropy, ``-dim(A)`` on the action box scaled to ``[-1, 1]``, in the nats of ``spec``'s box.

    sb3 squashes its Gaussian into ``[-1, 1]`` and scores the entropy there;
    TorchRL's :class:`~torchrl.modules.TanhNormal` on ``[low, high]`` scores it on
    the box, ``sum(log((high - low) / 2))`` nats higher, so SACLoss's ``"auto"``
    target (``-dim(A)``) asks a ``[-2, 2]`` action for ``log 2`` nats less
    entropy than sb3 does. This is sb3's target on the box.

    Examples:
        >>> from torchrl.data import Bounded
        >>> round(sb3_target_entropy(Bounded(-2.0, 2.0, shape=(1,))), 4)  # -1 + log 2
        -0.3069
    """
    half = (spec.space.high - spec.space.low) / 2
    return float(-half.numel() + half.log().sum())


def primers(module) -> list:
    """The recurrent state's primers of ``module``'s cores (none for an MLP)."""
    primer = get_primers_from_module(module, warn=False)
    return [] if primer is None else [primer]


# ----------------------------------------------------------------------------- training


#: TorchRL >= 0.15's SliceSampler gives its slices as ``[S, L]``, short ones padded and masked
#: (``output_layout="batch_time"``); on 0.14 :func:`~ctrnn_torchrl.data.pad_slices` does it (the same losses).
BATCH_TIME = "output_layout" in inspect.signature(SliceSampler.__init__).parameters


def make_buffer(args) -> TensorDictReplayBuffer:
    """The replay of the collected steps in order; a sample is ``--slices`` slices of ``--slice-len`` steps within a trial.

    The :class:`~torchrl.data.SliceSampler` finds the trials by their ends
    (``("next", "done")``), draws slices within one and marks each slice's first
    step ``"is_init"``; a trial shorter than ``--slice-len`` (cut short by a
    termination: the swing-up's over-rotation) is drawn whole
    (``strict_length=False``) and padded: by the sampler's ``output_layout="batch_time"``
    (torchrl >= 0.15), else by :func:`sample_slices`.
    """
    layout = {"output_layout": "batch_time"} if BATCH_TIME else {}
    sampler = SliceSampler(slice_len=args.slice_len, end_key=("next", "done"), strict_length=False, **layout)
    return TensorDictReplayBuffer(storage=LazyTensorStorage(args.buffer), sampler=sampler,
                                  batch_size=args.slices * args.slice_len)


def sample_slices(buffer: TensorDictReplayBuffer, args) -> TensorDictBase:
    """A batch ``[--slices, --slice-len]`` of slices from ``buffer``, short ones padded, ``("collector", "mask")`` on the real steps."""
    sample = buffer.sample()
    if sample.ndim == 1:  # the flat layout of torchrl 0.14's sampler
        return pad_slices(sample, args.slices, args.slice_len)
    return sample


def update(loss_fn, optims, updater, batch) -> dict:
    """One SAC step on a batch of slices ``[S, L]`` (the loss masks the burn-in); then the targets' soft update."""
    out = loss_fn(batch)
    losses = {k: out[k] for k in ("loss_actor", "loss_qvalue", "loss_alpha")}
    for opt in optims:
        opt.zero_grad()
    sum(losses.values()).backward()
    for opt in optims:
        opt.step()
    updater.step()
    return {k: v.detach() for k, v in losses.items()}


def robust_test(actor, full_observation: bool = False, radians: bool = False, last_action: bool = False) -> bool:
    """The swing-up's 20 s test: noise-free from rest, the last 15 s within 10 degrees of upright (``docs/readings.md``)."""
    env = make_swingup_env(1, max_steps=ROBUST_STEPS, full_observation=full_observation, radians=radians,
                           last_action=last_action)
    for p in primers(actor):
        env.append_transform(p)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False):
        roll = env.rollout(ROBUST_STEPS, actor)
    theta = roll["next", "truth", "theta"].squeeze(-1)
    if theta.shape[-1] < ROBUST_STEPS:  # over-rotated
        return False
    mask = trial_mask(roll["next", "done"].squeeze(-1))
    return bool(is_balanced(theta, mask, roll["next", "terminated"].squeeze(-1), last=ROBUST_LAST)[0])


def train(args, kind: str, seed: int, out: Path) -> dict:
    """One SAC run of memory ``kind`` with ``seed``; writes ``out/metrics.json`` and ``out/logs``; returns the metrics."""
    torch.manual_seed(seed)
    full = args.full_observation and args.task == SWINGUP
    # the env's keywords, for training, evaluation, the 20 s test and the policy file's config
    task_kw = {"full_observation": full, "radians": args.radians} if args.task == SWINGUP else {}
    task_kw["last_action"] = args.last_action
    env = make_task_env(args.task, 1, hide=args.hide, seed=1000 * seed, **task_kw)
    agent = make_agent(kind, args, env)
    actor = agent["policy"]
    collect = actor  # what acts in training: the actor, its noise correlated in time if asked
    if args.explore_correlation:
        space = env.action_spec_unbatched.space
        collect = TensorDictSequential(actor, OUTanhNormalSample(space.low, space.high, args.explore_correlation))
    for p in primers(collect):
        env.append_transform(p)
    sac = make_loss(kind, args, agent, env.action_spec_unbatched)
    loss_fn, updater, optims, target_entropy = sac["loss"], sac["updater"], sac["optims"], sac["target_entropy"]
    buffer = make_buffer(args)
    batches = -(-args.frames // args.frames_per_batch)
    collector = Collector(env, collect, frames_per_batch=args.frames_per_batch,
                          total_frames=batches * args.frames_per_batch, init_random_frames=args.init_random_frames)
    logger = CSVLogger(exp_name="sac", log_dir=str(out / "logs"))
    evals, balances, first_balance, first_balance_wall, frames, updates, debt = [], [], None, None, 0, 0, 0.0
    kept = None  # the last checked policy that held the 20 s test (--keep): its frames and weights
    clock = {"collect": 0.0, "train": 0.0, "eval": 0.0}
    next_eval = args.eval_every

    def evaluate(episodes: int) -> dict:
        return evaluate_policy(args.task, actor, hide=args.hide, primers=primers(actor), episodes=episodes, **task_kw)

    t_start = t_collect = time.perf_counter()
    for batch in collector:
        t0 = time.perf_counter()
        clock["collect"] += t0 - t_collect
        frames += batch.numel()
        buffer.extend(batch.reshape(-1))
        stats = []
        if frames >= args.init_random_frames and len(buffer) >= args.slices * args.slice_len:
            debt += args.utd * batch.numel()
            while debt >= 1:
                stats.append(update(loss_fn, optims, updater, sample_slices(buffer, args)))
                debt -= 1
                updates += 1
        t1 = time.perf_counter()
        clock["train"] += t1 - t0
        if stats:
            for key in stats[0]:
                logger.log_scalar(key, torch.stack([s[key] for s in stats]).mean().item(), step=frames)
            logger.log_scalar("alpha", loss_fn.log_alpha.exp().item(), step=frames)
        done = batch["next", "done"].squeeze(-1)
        if done.any():
            logger.log_scalar("train_episode_return", batch["next", "episode_reward"][done].mean().item(), step=frames)
        if args.task == SWINGUP and frames >= args.init_random_frames:
            trial = evaluate(1)
            balances.append({"frames": frames, "return": trial["returns"][0], "balanced": bool(trial["balanced"][0])})
            if trial["balanced"][0] and first_balance is None:
                first_balance, first_balance_wall = frames, time.perf_counter() - t_start
                print(f"{kind} seed {seed}: first balance at trial {frames // TRIAL_STEPS} ({frames} steps, "
                      f"{first_balance_wall:.0f} s)", file=sys.stderr, flush=True)
            if trial["balanced"][0] and args.keep and robust_test(actor, **task_kw):
                kept = {"frames": frames, "state": copy.deepcopy(actor.state_dict())}
                balances[-1]["robust"] = True
        if frames >= next_eval or frames >= batches * args.frames_per_batch:
            evals.append(summarize_returns(frames, evaluate(args.eval_episodes)["returns"]))
            logger.log_scalar("eval_return", evals[-1]["return_mean"], step=frames)
            print(f"{kind} seed {seed}: {frames} frames, eval return {evals[-1]['return_mean']:.1f} "
                  f"± {evals[-1]['return_std']:.1f} ({updates} updates, "
                  f"{frames / (clock['collect'] + clock['train']):.0f} steps/s)", file=sys.stderr, flush=True)
            next_eval += args.eval_every
        t_collect = time.perf_counter()
        clock["eval"] += t_collect - t1
    collector.shutdown()
    metrics = {
        "core": kind, "seed": seed, "task": args.task, "hidden": args.hide, "frames": frames, "updates": updates,
        "full_observation": bool(args.full_observation), "burn_in": loss_fn.burn_in,
        "target_entropy": target_entropy,
        "final_eval_return": evals[-1]["return_mean"], "final_eval_std": evals[-1]["return_std"],
        "final_eval_episodes": args.eval_episodes, "evals": evals,
        "steps_per_s": frames / (clock["collect"] + clock["train"]), "wall_s": time.perf_counter() - t_start,
        "collect_s": clock["collect"], "train_s": clock["train"], "eval_s": clock["eval"],
        "s_per_1k_steps": 1000 * (clock["collect"] + clock["train"]) / frames,
        "core_parameters": core_parameters(agent["cores"]),
        "parameters": sum(p.numel() for p in sac["params"]),
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                     if k not in ("core", "seeds", "out", "set", "report")},
    }
    frames_kept = frames  # of the weights policy.pt holds
    if args.task == SWINGUP:
        metrics["first_balance_steps"] = first_balance
        metrics["first_balance_trial"] = None if first_balance is None else first_balance // TRIAL_STEPS
        metrics["first_balance_trials"] = metrics["first_balance_trial"]
        metrics["first_balance_wall_s"] = first_balance_wall
        metrics["final_robust_balance"] = robust_test(actor, **task_kw)  # the last weights'
        if kept is not None and not metrics["final_robust_balance"]:  # policy.pt: the kept policy
            actor.load_state_dict(kept["state"])
            frames_kept = kept["frames"]
        metrics["kept_trial"] = frames_kept // TRIAL_STEPS  # the trial after which policy.pt's weights were checked
        metrics["robust_balance"] = metrics["final_robust_balance"] or kept is not None  # policy.pt's
        metrics["balance_checks"] = balances
    name = {"ctrnn": "CTRNN", "gru": "GRU", "lstm": "LSTM", "mlp": "MLP"}[kind]
    save_agent_policy(actor, agent["spec"], out / "policy.pt", metadata={
        "agent": f"SAC, {name}", "name": f"seed {seed}", "trials": metrics.get("kept_trial"),
        "task": args.task, "hide": args.hide, "seed": seed, "frames": frames_kept,
        "config": task_kw, "memory_key": None if kind == "mlp" else "actor_embed"})
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics


def main(argv: list[str] | None = None) -> int:
    """The command line: train every ``--core`` x ``--seeds``, or ``--report OUT`` alone."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--report"]:
        if len(argv) != 2:
            build_parser().error("--report takes one folder and no other flag: --report OUT")
        try:
            print(report(Path(argv[1]), title="SAC"))
        except FileNotFoundError as err:
            build_parser().error(f"--report: {err}")
        return 0
    args = parse_args(argv)
    torch.set_num_threads(1)
    for kind in args.core:
        for seed in args.seeds:
            out = args.out / kind / f"seed{seed}"
            out.mkdir(parents=True, exist_ok=True)
            train(args, kind, seed, out)
    print(report(args.out, title="SAC"))
    return 0
