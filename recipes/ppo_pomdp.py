"""TorchRL PPO with a recurrent trunk (CTRNN, GRU or LSTM) on POMDPs: Gymnasium tasks with entries hidden, or the swing-up.

The agent is TorchRL's recurrent PPO, only the memory differs:

    env (batched, --num-envs) + the core's TensorDictPrimer -> Collector (--frames-per-batch)
    -> GAE on the whole collected sequences (recurrent mode, time last)
    -> --epochs x --minibatches of ClipPPOLoss on chunks of --seq-len steps
       (recurrent mode: each chunk starts from the state stored at its first step,
        and the core resets its state wherever "is_init" is set)

The trunk is ``--core ctrnn`` (:class:`~ctrnn_torchrl.modules.CTRNNModule`),
``gru`` (:class:`~torchrl.modules.GRUModule`) or ``lstm``
(:class:`~torchrl.modules.LSTMModule`) with the same number of recurrent
units ``--hidden H`` (matched in units, not in parameters: GRU and LSTM hold
``h`` of H values (the LSTM also ``c``), the CTRNN's ``u`` holds H leaky units,
all fed back through a hidden layer of H units; ``metrics.json`` gives each
core's parameter count). The actor and the critic each have their own core
(as rl-zoo's ``enable_critic_lstm=True``) and an MLP head; the actor is a
``TanhNormal`` for box actions and a ``OneHotCategorical`` for discrete ones.

Evaluation (``--evals`` points spread over the budget, the last at the end):
``--eval-episodes`` noise-free episodes of the deterministic policy (the
distribution's mode; ``TanhNormal``: tanh of the Gaussian's mean) in a fresh
env seeded apart from training, the recurrent state reset at each episode
start. For ``--env swingup`` it also runs the paper's test after every batch:
a noise-free 120-step trial from rest that ends balanced
(:func:`~ctrnn_torchrl.analysis.metrics.is_balanced`).

    python recipes/ppo_pomdp.py --env-id Pendulum-v1 --hide 2 --core ctrnn gru lstm --seeds 0-2 --out runs/ppo_pendulum
    python recipes/ppo_pomdp.py --env-id CartPole-v1 --hide 1,3 --core ctrnn --set learn_tau=True --out runs/ppo_cartpole
    python recipes/ppo_pomdp.py --env swingup --core ctrnn gru --frames 600000 --out runs/ppo_swingup

Per core and seed it writes ``OUT/<core>/seed<N>/metrics.json`` and a CSV log
(TorchRL ``CSVLogger``); over them ``OUT/summary.md`` and ``OUT/learning_curve.png``
(``python recipes/ppo_pomdp.py --report OUT`` rebuilds these two from the
``metrics.json`` files, e.g. after running the cores as separate commands).
Defaults per task (``TASK_DEFAULTS``) start from rl-baselines3-zoo's ``ppo_lstm``
settings for PendulumNoVel-v1 and CartPoleNoVel-v1.
"""
from __future__ import annotations

import argparse
import ast
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.envs import (
    ExplorationType, ObservationNorm, RewardScaling, RewardSum, TransformedEnv, set_exploration_type,
)
from torchrl.modules import (
    GRUModule, LSTMModule, OneHotCategorical, ProbabilisticActor, TanhNormal, ValueOperator, set_recurrent_mode,
)
from torch.distributions import Categorical as CategoricalDist
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.record.loggers import CSVLogger

from ctrnn_torchrl.analysis.metrics import is_balanced, trial_mask
from ctrnn_torchrl.envs import gym_spec, make_gym_env, make_swingup_env
from ctrnn_torchrl.learners.cli import parse_ints
from ctrnn_torchrl.modules import CTRNNModule

CORES = ("ctrnn", "gru", "lstm")

#: Defaults per task; a flag overrides them. Pendulum-v1 and CartPole-v1 follow rl-zoo's ppo_lstm
#: settings (n_envs x n_steps per batch, epochs, gamma, lambda, lr, clip); "swingup" is the paper's task.
TASK_DEFAULTS = {
    "Pendulum-v1": dict(num_envs=4, frames_per_batch=4096, seq_len=64, epochs=10, minibatches=8, gamma=0.9,
                        lmbda=0.95, lr=1e-3, clip=0.2, entropy_coef=0.0, reward_scale=0.1, obs_norm="stats"),
    "CartPole-v1": dict(num_envs=8, frames_per_batch=256, seq_len=32, epochs=20, minibatches=1, gamma=0.98,
                        lmbda=0.8, lr=1e-3, clip=0.2, entropy_coef=0.0, reward_scale=1.0, obs_norm="stats"),
    "swingup": dict(num_envs=16, frames_per_batch=1920, seq_len=120, epochs=10, minibatches=4, gamma=0.98,
                    lmbda=0.95, lr=1e-3, clip=0.2, entropy_coef=0.0, reward_scale=1.0, obs_norm="none"),
}
GENERIC_DEFAULTS = dict(num_envs=8, frames_per_batch=1024, seq_len=64, epochs=10, minibatches=4, gamma=0.99,
                        lmbda=0.95, lr=3e-4, clip=0.2, entropy_coef=0.0, reward_scale=1.0,
                        obs_norm="stats")

#: CTRNN settings ``--set NAME=VALUE`` may change (CTRNNModule keyword arguments).
CTRNN_SETTINGS = {"tau": 2.0, "learn_tau": False, "psi": 4.0, "init_gain": 4.0}

#: Gymnasium seeds of the evaluation episodes (episode j of every evaluation starts from EVAL_SEED + j).
EVAL_SEED = 1_000_000
#: Random steps per env used to fit the observation normalisation (ObservationNorm.init_stats).
NORM_STEPS = 1000


# ----------------------------------------------------------------------------- command line


def parse_set(items: list[str], hidden: int) -> dict:
    """``["tau=5", "learn_tau=True", "tau=[1,2,...]"]`` -> CTRNNModule keyword arguments (ValueError on bad input)."""
    out = dict(CTRNN_SETTINGS)
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in CTRNN_SETTINGS:
            raise ValueError(f"expected NAME=VALUE with NAME one of {', '.join(CTRNN_SETTINGS)}, got {item!r}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise ValueError(f"{name}: not a Python literal: {text!r}") from None
        if name == "learn_tau":
            if not isinstance(value, bool):
                raise ValueError(f"learn_tau: expected True or False, got {text!r}")
        elif name == "tau":
            values = list(value) if isinstance(value, (list, tuple)) else [value]
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 1
                       for v in values):
                raise ValueError(f"tau: expected numbers >= 1 (control steps), got {text!r}")
            if len(values) not in (1, hidden):
                raise ValueError(f"tau: expected one value or one per unit (--hidden {hidden}), got {len(values)}")
            value = float(values[0]) if len(values) == 1 else [float(v) for v in values]
        elif name == "psi":
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0:
                raise ValueError(f"psi: expected a number > 0, got {text!r}")
            value = float(value)
        else:  # init_gain
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not value >= 0:
                raise ValueError(f"init_gain: expected a number >= 0, got {text!r}")
            value = float(value)
        out[name] = value
    if out["learn_tau"] and min(out["tau"] if isinstance(out["tau"], list) else [out["tau"]]) <= 1:
        raise ValueError("learn_tau=True needs every starting tau > 1 (the CTRNN's dt)")
    return out


def build_parser() -> argparse.ArgumentParser:
    """The recipe's flags; ``None`` defaults come from :data:`TASK_DEFAULTS`."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--report", type=Path, metavar="OUT",
                   help="only rebuild OUT/summary.md and OUT/learning_curve.png from OUT/*/seed*/metrics.json")
    p.add_argument("--core", nargs="+", default=["ctrnn"], help=f"recurrent core(s): {', '.join(CORES)}")
    p.add_argument("--env", choices=("gym", "swingup"), default="gym",
                   help="gym: a Gymnasium id (--env-id); swingup: the paper's task from the angle alone")
    p.add_argument("--env-id", default="Pendulum-v1", help="Gymnasium id, or module:EnvId (default Pendulum-v1)")
    p.add_argument("--hide", type=parse_ints, default=None,
                   help="observation entries to hide, e.g. 2 or 1,3 (default: 2 for Pendulum-v1, 1,3 for CartPole-v1)")
    p.add_argument("--seeds", type=parse_ints, default=[0], help="seeds, e.g. 0-2 (default 0)")
    p.add_argument("--frames", type=int, default=100_000, help="environment steps per run (default 100000)")
    p.add_argument("--out", type=Path, default=Path("runs/ppo_pomdp"), help="output folder")
    p.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                   help="CTRNN settings: tau=5, tau=[...] (one per unit), learn_tau=True, psi=4")
    p.add_argument("--hidden", type=int, default=64, help="recurrent units per core (default 64)")
    p.add_argument("--head", type=int, default=64, help="units of the actor's and the critic's MLP head (default 64)")
    p.add_argument("--num-envs", type=int, default=None, help="envs collected in parallel")
    p.add_argument("--frames-per-batch", type=int, default=None, help="steps collected per PPO update")
    p.add_argument("--seq-len", type=int, default=None, help="training chunk length (divides the steps per env)")
    p.add_argument("--epochs", type=int, default=None, help="passes over each batch")
    p.add_argument("--minibatches", type=int, default=None, help="minibatches per epoch")
    p.add_argument("--lr", type=float, default=None, help="Adam learning rate (decays linearly to 0)")
    p.add_argument("--constant-lr", action="store_true", help="keep the learning rate constant")
    p.add_argument("--gamma", type=float, default=None, help="discount")
    p.add_argument("--lmbda", type=float, default=None, help="GAE lambda")
    p.add_argument("--clip", type=float, default=None, help="PPO clip epsilon")
    p.add_argument("--entropy-coef", type=float, default=None, help="entropy bonus coefficient")
    p.add_argument("--critic-coef", type=float, default=0.5, help="value loss coefficient (default 0.5)")
    p.add_argument("--max-grad-norm", type=float, default=0.5, help="gradient clipping norm (default 0.5)")
    p.add_argument("--reward-scale", type=float, default=None, help="training reward multiplier")
    p.add_argument("--obs-norm", choices=("stats", "none"), default=None,
                   help="stats: ObservationNorm fitted on random-action steps (default for Gymnasium ids); none")
    p.add_argument("--shared-core", action="store_true", help="one core for actor and critic (default: one each)")
    p.add_argument("--evals", type=int, default=10, help="evaluation points over the budget (default 10)")
    p.add_argument("--eval-episodes", type=int, default=20, help="noise-free episodes per evaluation (default 20)")
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parses and checks the flags; every error is an argparse error (exit 2) before any folder is made."""
    parser = build_parser()
    args = parser.parse_args(argv)
    bad = [c for c in args.core if c not in CORES]
    if bad or len(set(args.core)) != len(args.core):
        parser.error(f"--core: expected distinct names among {', '.join(CORES)}, got {' '.join(args.core)}")
    if len(set(args.seeds)) != len(args.seeds):
        parser.error(f"--seeds: a seed is given twice: {args.seeds}")
    task = "swingup" if args.env == "swingup" else args.env_id
    if args.env == "gym":
        try:
            spec = gym_spec(args.env_id)
        except ValueError as err:
            parser.error(f"--env-id: {err}")
        task = spec.id
        if args.hide is None:
            args.hide = {"Pendulum-v1": [2], "CartPole-v1": [1, 3]}.get(spec.id, [])
    elif args.hide:
        parser.error("--hide: the swing-up observes the angle alone already; --hide is for --env gym")
    else:
        args.hide = []
    args.task = task
    for name, value in {**GENERIC_DEFAULTS, **TASK_DEFAULTS.get(task, {})}.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    for name in ("frames", "hidden", "head", "num_envs", "frames_per_batch", "seq_len", "epochs", "minibatches",
                 "evals", "eval_episodes"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("lr", "clip", "reward_scale", "max_grad_norm"):
        if not getattr(args, name) > 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in ("gamma", "lmbda"):
        if not 0 <= getattr(args, name) <= 1:
            parser.error(f"--{name} must lie in [0, 1], got {getattr(args, name)}")
    if args.entropy_coef < 0 or args.critic_coef < 0:
        parser.error("--entropy-coef and --critic-coef must be >= 0")
    if args.frames_per_batch % args.num_envs:
        parser.error(f"--frames-per-batch {args.frames_per_batch} must be a multiple of --num-envs {args.num_envs}")
    steps = args.frames_per_batch // args.num_envs
    if steps % args.seq_len:
        parser.error(f"--seq-len {args.seq_len} must divide the steps per env and batch ({steps})")
    chunks = args.frames_per_batch // args.seq_len
    if args.minibatches > chunks:
        parser.error(f"--minibatches {args.minibatches} exceeds the {chunks} chunks of --seq-len {args.seq_len}")
    if args.frames < args.frames_per_batch:
        parser.error(f"--frames {args.frames} is below one batch (--frames-per-batch {args.frames_per_batch})")
    try:
        args.ctrnn = parse_set(args.set, args.hidden)
    except ValueError as err:
        parser.error(f"--set: {err}")
    return args


# ----------------------------------------------------------------------------- env and agent


def make_env(args, num_envs: int, seed: int, obs_norm: tuple[torch.Tensor, torch.Tensor] | None) -> TransformedEnv:
    """The task batched ``(num_envs,)``, seeded ``seed, seed+1, ...``, the observation normalised by ``obs_norm``."""
    if args.env == "swingup":
        env = make_swingup_env(num_envs)
        env.set_seed(seed)
    else:
        env = make_gym_env(args.env_id, num_envs, hide=args.hide, seeds=seed)
        env.append_transform(RewardSum())  # "episode_reward", on the task's own scale
    if obs_norm is not None:
        loc, scale = obs_norm
        env.append_transform(ObservationNorm(loc=loc.clone(), scale=scale.clone(), in_keys=["observation"],
                                             standard_normal=True))
    return env


def fit_obs_norm(args, seed: int) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(loc, scale)`` of the observation over random-action steps (:meth:`ObservationNorm.init_stats`)."""
    if args.obs_norm == "none":
        return None
    env = make_env(args, args.num_envs, seed, None)
    norm = ObservationNorm(in_keys=["observation"], standard_normal=True)
    env.append_transform(norm)
    norm.init_stats(num_iter=max(1, NORM_STEPS // args.num_envs), reduce_dim=(0, 1), cat_dim=1)
    loc, scale = norm.loc.detach().clone(), norm.scale.detach().clone().clamp_min(1e-3)
    env.close()
    return loc, scale


def make_core(kind: str, args, input_size: int, name: str) -> TensorDictModule:
    """One recurrent core reading ``"observation"`` and writing ``f"{name}_embed"``, its state under ``f"{name}_state"``."""
    h = args.hidden
    if kind == "gru":
        return GRUModule(input_size=input_size, hidden_size=h, in_keys=["observation", f"{name}_state", "is_init"],
                         out_keys=[f"{name}_embed", ("next", f"{name}_state")])
    if kind == "lstm":
        return LSTMModule(input_size=input_size, hidden_size=h,
                          in_keys=["observation", f"{name}_h", f"{name}_c", "is_init"],
                          out_keys=[f"{name}_embed", ("next", f"{name}_h"), ("next", f"{name}_c")])
    c = args.ctrnn
    core = CTRNNModule(input_size, h, 0, h, feedback=range(h), tau=c["tau"], learn_tau=c["learn_tau"], psi=c["psi"],
                       out_key=f"{name}_embed", context_key=None, recurrent_state=f"{name}_state", fused=True)
    if c["init_gain"] > 0:
        init_ctrnn(core.cell, c["init_gain"])
    return core


def init_ctrnn(cell, gain: float) -> None:
    """Weights ``N(0, gain^2 / fan_in)`` and biases that centre each sigmoid layer at its inputs' midpoint.

    :class:`~ctrnn_torchrl.modules.CTRNNCell`'s own init (uniform, ``1/sqrt(fan_in)``)
    leaves every sigmoid near 0.5, so the features barely move with the input;
    sigmoid's slope is 1/4 at 0, hence a gain of about 4 for unit-slope layers.
    The recurrent inputs and the hidden units sit near 0.5, so the biases
    subtract ``0.5 * W.sum(0)`` to start each pre-activation near 0.
    """
    with torch.no_grad():
        for w in (cell.w_in, cell.w_rec, cell.w_out):
            w.normal_(0.0, gain / math.sqrt(w.shape[0]))
        cell.b_hidden.copy_(-0.5 * cell.w_rec.sum(0))
        cell.b_out.copy_(-0.5 * cell.w_out.sum(0))


def mlp(n_in: int, n_hidden: int, n_out: int) -> nn.Sequential:
    """``n_in -> n_hidden (tanh) -> n_out``."""
    return nn.Sequential(nn.Linear(n_in, n_hidden), nn.Tanh(), nn.Linear(n_hidden, n_out))


def make_agent(kind: str, args, env):
    """``(actor, critic, cores)``: TorchRL's ProbabilisticActor and ValueOperator, each on a recurrent core."""
    obs_size = env.observation_spec_unbatched["observation"].shape[-1]
    spec = env.action_spec_unbatched
    actor_core = make_core(kind, args, obs_size, "actor")
    critic_core = actor_core if args.shared_core else make_core(kind, args, obs_size, "critic")
    a_embed, c_embed = actor_core.out_keys[0], critic_core.out_keys[0]
    if isinstance(spec, Bounded):
        head = TensorDictModule(nn.Sequential(mlp(args.hidden, args.head, 2 * spec.shape[-1]), NormalParamExtractor()),
                                [a_embed], ["loc", "scale"])
        dist_keys, dist, dist_kwargs = ["loc", "scale"], TanhNormal, {"low": spec.space.low, "high": spec.space.high}
    elif isinstance(spec, (OneHot, Categorical)):
        n = spec.space.n
        head = TensorDictModule(mlp(args.hidden, args.head, n), [a_embed], ["logits"])
        dist_keys, dist, dist_kwargs = ["logits"], (OneHotCategorical if isinstance(spec, OneHot) else CategoricalDist), {}
    else:
        raise ValueError(f"--env-id {args.env_id}: needs a box or discrete action, got {spec}")
    actor = ProbabilisticActor(TensorDictSequential(actor_core, head), in_keys=dist_keys, spec=spec,
                               distribution_class=dist, distribution_kwargs=dist_kwargs, return_log_prob=True)
    value = ValueOperator(mlp(args.hidden, args.head, 1), in_keys=[c_embed])
    critic = TensorDictSequential(critic_core, value)
    cores = [actor_core] if args.shared_core else [actor_core, critic_core]
    return actor, critic, cores


def core_parameters(cores) -> int:
    """Parameters of the recurrent cores alone."""
    return sum(p.numel() for core in cores for p in core.parameters())


# ----------------------------------------------------------------------------- evaluation


def eval_rollout(args, actor, cores, obs_norm, episodes: int):
    """One noise-free rollout of the deterministic policy over a fresh batch of ``episodes`` envs, ``[episodes, T]``.

    Env ``j`` is seeded ``EVAL_SEED + j`` (the same starts at every evaluation
    and for every core). The cores' primers zero the recurrent state at every
    reset and ``"is_init"`` makes the cores restart from it, so each episode
    starts from the zero state. ``T`` is the task's episode length; an env whose
    episode ends early is reset and runs on (outside its first episode).
    """
    env = make_env(args, episodes, EVAL_SEED, obs_norm)
    for core in cores:
        env.append_transform(core.make_tensordict_primer())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False):
        rollout = env.rollout(_episode_steps(args), actor, break_when_any_done=False)
    env.close()
    return rollout


def evaluate(args, actor, cores, obs_norm, episodes: int) -> dict:
    """The returns (task's own reward) and lengths of the first episode of each env of :func:`eval_rollout`.

    For the swing-up, also whether each trial ends balanced (:func:`~ctrnn_torchrl.analysis.metrics.is_balanced`).
    """
    rollout = eval_rollout(args, actor, cores, obs_norm, episodes)
    done = rollout["next", "done"].squeeze(-1)
    mask = trial_mask(done)
    returns = (rollout["next", "reward"].squeeze(-1) * mask).sum(-1)
    out = {"returns": returns.tolist(), "lengths": mask.sum(-1).tolist()}
    if args.env == "swingup":
        theta = rollout["next", "truth", "theta"].squeeze(-1)
        terminated = rollout["next", "terminated"].squeeze(-1)
        out["balanced"] = is_balanced(theta, mask, terminated).tolist()
    return out


def _episode_steps(args) -> int:
    """The task's episode length (its time limit)."""
    if args.env == "swingup":
        return 120
    return gym_spec(args.env_id).max_episode_steps or 1000


# ----------------------------------------------------------------------------- training


def train(args, kind: str, seed: int, out: Path) -> dict:
    """One PPO run of core ``kind`` with ``seed``; writes ``out/metrics.json`` and ``out/logs``; returns the metrics."""
    torch.manual_seed(seed)
    obs_norm = fit_obs_norm(args, 10_000 + seed)
    env = make_env(args, args.num_envs, 1000 * seed, obs_norm)
    actor, critic, cores = make_agent(kind, args, env)
    for core in cores:
        env.append_transform(core.make_tensordict_primer())
    if args.reward_scale != 1.0:
        env.append_transform(RewardScaling(loc=0.0, scale=args.reward_scale))
    advantage = GAE(gamma=args.gamma, lmbda=args.lmbda, value_network=critic, shifted=True, average_gae=False)
    loss_fn = ClipPPOLoss(actor, critic, clip_epsilon=args.clip, entropy_coeff=args.entropy_coef,
                          critic_coeff=args.critic_coef, loss_critic_type="l2", normalize_advantage=True)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=args.lr)
    batches = -(-args.frames // args.frames_per_batch)  # whole batches, at least --frames (as SB3 counts)
    frames_total = batches * args.frames_per_batch
    if not args.constant_lr:
        sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda k: 1 - k / (batches * args.epochs * args.minibatches))
    collector = Collector(env, actor, frames_per_batch=args.frames_per_batch, total_frames=frames_total)
    logger = CSVLogger(exp_name="ppo", log_dir=str(out / "logs"))
    eval_at = sorted({max(1, round(batches * k / args.evals)) for k in range(1, args.evals + 1)})
    evals, balances, first_balance = [], [], None
    train_s = collect_s = eval_s = 0.0
    frames = 0
    t_start = t_collect = time.perf_counter()
    chunks = args.frames_per_batch // args.seq_len
    for i, batch in enumerate(collector):
        t0 = time.perf_counter()
        collect_s += t0 - t_collect
        frames += batch.numel()
        done = batch["next", "done"].squeeze(-1)
        ep_returns = batch["next", "episode_reward"][done] if ("next", "episode_reward") in batch.keys(True) else None
        with set_recurrent_mode(True):
            with torch.no_grad():
                advantage(batch)
            data = batch.reshape(args.num_envs, -1, args.seq_len).reshape(chunks, args.seq_len)
            stats = []
            for _ in range(args.epochs):
                for idx in torch.randperm(chunks).chunk(args.minibatches):
                    losses = loss_fn(data[idx])
                    total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                    optim.zero_grad()
                    total.backward()
                    grad = nn.utils.clip_grad_norm_(loss_fn.parameters(), args.max_grad_norm)
                    optim.step()
                    if not args.constant_lr:
                        sched.step()
                    stats.append([losses["loss_objective"].item(), losses["loss_critic"].item(),
                                  losses["entropy"].item(), grad.item()])
        collector.update_policy_weights_()
        t1 = time.perf_counter()
        train_s += t1 - t0
        mean = torch.tensor(stats).mean(0).tolist()
        for key, v in zip(("loss_objective", "loss_critic", "entropy", "grad_norm"), mean):
            logger.log_scalar(key, v, step=frames)
        logger.log_scalar("reward", batch["next", "reward"].mean().item() / args.reward_scale, step=frames)
        if ep_returns is not None and ep_returns.numel():
            logger.log_scalar("train_episode_return", ep_returns.mean().item(), step=frames)
        if args.env == "swingup":
            trial = evaluate(args, actor, cores, obs_norm, 1)
            balanced = bool(trial["balanced"][0])
            balances.append({"frames": frames, "return": trial["returns"][0], "balanced": balanced})
            logger.log_scalar("eval_trial_return", trial["returns"][0], step=frames)
            if balanced and first_balance is None:
                first_balance = frames
        if i + 1 in eval_at:
            ev = evaluate(args, actor, cores, obs_norm, args.eval_episodes)
            r = ev["returns"]
            evals.append({"frames": frames, "return_mean": statistics.fmean(r), "return_std": statistics.pstdev(r)})
            logger.log_scalar("eval_return", evals[-1]["return_mean"], step=frames)
            print(f"{kind} seed {seed}: {frames} frames, eval return {evals[-1]['return_mean']:.1f} "
                  f"± {evals[-1]['return_std']:.1f}", file=sys.stderr, flush=True)
        t_collect = time.perf_counter()
        eval_s += t_collect - t1
    collector.shutdown()
    wall = time.perf_counter() - t_start
    taus = None
    if kind == "ctrnn":
        taus = [core.cell.tau.detach().tolist() for core in cores]
    metrics = {
        "core": kind, "seed": seed, "task": args.task, "hidden": args.hide, "frames": frames,
        "final_eval_return": evals[-1]["return_mean"], "final_eval_std": evals[-1]["return_std"],
        "final_eval_episodes": args.eval_episodes, "evals": evals,
        "steps_per_s": frames / (collect_s + train_s), "wall_s": wall,
        "collect_s": collect_s, "train_s": train_s, "eval_s": eval_s,
        "s_per_1k_steps": 1000 * (collect_s + train_s) / frames,
        "core_parameters": core_parameters(cores),
        "parameters": sum(p.numel() for p in loss_fn.parameters()),
        "ctrnn_tau": taus,
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                     if k not in ("core", "seeds", "out", "set")},
    }
    if args.env == "swingup":
        metrics["first_balance_frames"] = first_balance
        metrics["first_balance_trials"] = None if first_balance is None else first_balance // 120
        metrics["balance_checks"] = balances
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics


# ----------------------------------------------------------------------------- report


def _mean_std(values) -> str:
    values = list(values)
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"{statistics.fmean(values):.1f} ± {statistics.pstdev(values):.1f}"


def write_summary(args, results: dict[str, list[dict]]) -> str:
    """``OUT/summary.md``: per core, mean ± std over seeds (population std)."""
    task = "the swing-up from the angle alone" if args.env == "swingup" else f"{args.task}, entries {args.hide} hidden"
    lines = [f"# PPO with a recurrent core on {task}", "",
             f"{next(iter(results.values()))[0]['frames']} frames per run, seeds {args.seeds}, {args.hidden} recurrent units per core; "
             f"final eval: {args.eval_episodes} noise-free episodes; mean ± std over seeds.", ""]
    head = "| core | seeds | final eval return | per seed | steps/s | s per 1k steps | core params |"
    sep = "|---|---|---|---|---|---|---|"
    if args.env == "swingup":
        head += " first balance (frames), per seed |"
        sep += "---|"
    lines += [head, sep]
    for kind, runs in results.items():
        finals = [m["final_eval_return"] for m in runs]
        row = (f"| {kind} | {len(runs)} | {_mean_std(finals)} | {', '.join(f'{v:.1f}' for v in finals)} | "
               f"{statistics.fmean(m['steps_per_s'] for m in runs):.0f} | "
               f"{statistics.fmean(1000 / m['steps_per_s'] for m in runs):.2f} | {runs[0]['core_parameters']} |")
        if args.env == "swingup":
            row += f" {', '.join(str(m['first_balance_frames']) for m in runs)} |"
        lines.append(row)
    text = "\n".join(lines) + "\n"
    (args.out / "summary.md").write_text(text)
    return text


def plot_curves(args, results: dict[str, list[dict]]) -> None:
    """``OUT/learning_curve.png``: the evaluation return against frames, mean over seeds (band: ± std), one line per core."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for kind, runs in results.items():
        frames = [e["frames"] for e in runs[0]["evals"]]
        values = torch.tensor([[e["return_mean"] for e in m["evals"]] for m in runs])
        mean, std = values.mean(0), values.std(0, unbiased=False)
        ax.plot(frames, mean, label=kind)
        ax.fill_between(frames, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"noise-free return ({args.eval_episodes} episodes)")
    ax.set_title(f"PPO, {args.task}" + (f", hidden {args.hide}" if args.hide else ""))
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out / "learning_curve.png", dpi=100)
    plt.close(fig)


def report(out: Path) -> str:
    """Rebuilds ``summary.md`` and ``learning_curve.png`` from the ``metrics.json`` files under ``out``.

    For runs made by separate commands (or cut short), e.g. one core at a time into one ``--out``.
    """
    results: dict[str, list[dict]] = {}
    for path in sorted(out.glob("*/seed*/metrics.json")):
        m = json.loads(path.read_text())
        results.setdefault(m["core"], []).append(m)
    if not results:
        raise FileNotFoundError(f"no */seed*/metrics.json under {out}")
    first = next(iter(results.values()))[0]
    args = argparse.Namespace(**first["settings"])
    args.out = out
    args.frames = first["frames"]
    args.seeds = sorted({m["seed"] for runs in results.values() for m in runs})
    results = {c: sorted(results[c], key=lambda m: m["seed"]) for c in CORES if c in results}
    plot_curves(args, results)
    return write_summary(args, results)


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--report"]:
        if len(argv) != 2:
            build_parser().error("--report takes one folder and no other flag: --report OUT")
        try:
            print(report(Path(argv[1])))
        except FileNotFoundError as err:
            build_parser().error(f"--report: {err}")
        return 0
    args = parse_args(argv)
    if args.report is not None:
        build_parser().error("--report takes one folder and no other flag: --report OUT")
    torch.set_num_threads(1)
    results = {}
    for kind in args.core:
        results[kind] = []
        for seed in args.seeds:
            out = args.out / kind / f"seed{seed}"
            out.mkdir(parents=True, exist_ok=True)
            results[kind].append(train(args, kind, seed, out))
    print(write_summary(args, results))
    plot_curves(args, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
