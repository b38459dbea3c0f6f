"""TorchRL's recurrent PPO on POMDPs with a CTRNN, GRU or LSTM core: Gymnasium tasks with entries hidden, or the swing-up.

Only the memory differs between the cores; the rest is rl-baselines3-zoo's
``ppo_lstm`` recipe (the settings sb3-contrib's ``RecurrentPPO`` reaches its
benchmark with), written with TorchRL's pieces::

    env: the task (``make_task_env``, entries hidden) -> VecNormV2 on the observation (its statistics
         frozen after ``--norm-freeze`` of the budget: Pendulum's half)
         -> DiscountedReturnScaling of the reward -> the cores' primers (+ the gSDE noise)
    Collector (num_envs x steps; the actor and the critic's core run, so every step stores both
    cores' states) -> GAE on the whole collected sequences (recurrent mode)
    -> epochs x minibatches of batch_size steps (chunks of seq_len, each from the state
       stored at its first step; "is_init" restarts it) of ClipPPOLoss -> Adam

The actor and the critic have a core each (rl-zoo's ``enable_critic_lstm=True``)
and an MLP head (one hidden layer); the actor is a Gaussian whose noise is gSDE's
(state-dependent, redrawn every ``gsde`` steps) for box actions, a categorical
for discrete ones. Evaluation (:mod:`ctrnn_torchrl.analysis.evaluation`):
``--eval-episodes`` noise-free episodes from the seeded starts, the recurrent
state reset at each start, at ``--evals`` points; for the swing-up also the
balance test after every batch.

    python recipes/ppo_pomdp.py --env-id Pendulum-v1 --core ctrnn gru lstm --seeds 0-4 --out runs/ppo_pendulum
    python recipes/ppo_pomdp.py --env-id CartPole-v1 --core ctrnn --seeds 0-4 --out runs/ppo_cartpole
    python recipes/ppo_pomdp.py --env swingup --core ctrnn --frames 600000 --out runs/ppo_swingup
    python recipes/ppo_pomdp.py --report runs/ppo_pendulum   # summary.md + learning_curve.png over all runs there

Per core and seed it writes ``OUT/<core>/seed<N>/metrics.json`` and a CSV log;
``OUT/summary.md`` and ``OUT/learning_curve.png`` over every run in ``OUT``
(``benchmarks/peers.py`` adds sb3's rows there).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.envs import VecNormV2, gSDENoise
from torchrl.modules import MLP, IndependentNormal, OneHotCategorical, ProbabilisticActor, ValueOperator, set_recurrent_mode
from torchrl.modules.models.exploration import gSDEModule
from torch.distributions import Categorical as CategoricalDist
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.record.loggers import CSVLogger

from ..analysis.agents import report
from ..analysis.evaluation import EVAL_EPISODES, evaluate_policy, summarize_returns
from ..envs import check_hide, gym_spec
from ..envs.pomdp import DEFAULT_HIDE, SWINGUP, DiscountedReturnScaling, gSDEResample, make_task_env
from ..learners.cli import parse_ints
from ..modules.cores import CORES, SET_HELP, core_parameters, make_core, parse_ctrnn_settings, tau_spread

__all__ = ["TASK_DEFAULTS", "build_parser", "main", "parse_args", "train"]

#: The settings per task, rl-baselines3-zoo's ppo_lstm.yml (commit 22e3ff2) unless a comment says why not.
#: steps: per env and batch (rl-zoo's n_steps); batch_size: steps per minibatch; seq_len: the chunks a
#: minibatch is cut in (sb3 cuts sequences at batch_size or at an episode start, padding them; here
#: fixed chunks, each from its stored state, reset inside at an episode start); gsde: steps between noise
#: draws (sb3's sde_sample_freq; 0: a state-independent std instead); lr/clip_schedule "linear": rl-zoo's lin_;
#: activation: of the actor's and the critic's hidden layer (rl-zoo's activation_fn, else sb3's default tanh);
#: ctrnn: the CTRNN's settings for the task over CTRNN_DEFAULTS (not rl-zoo's: it has no CTRNN), tau_spread
#: (low, high) for one tau per unit log-evenly between them, hidden for its units (unless --hidden is given).
TASK_DEFAULTS = {
    "Pendulum-v1": dict(  # PendulumNoVel-v1; lr_schedule "linear", not rl-zoo's constant: on tuning seeds
        # 5-7 the constant rate's final policy dips (docs/ppo_pomdp.md), the linear decay steadies it;
        # norm_freeze 0.5, not sb3's 1 (VecNormalize updates to the end): the observation's statistics still
        # moved under a policy whose rate had decayed, and the last evaluations dipped (CTRNN on tuning seeds
        # 5-9: -175.8 +- 6.9 frozen at half the budget, -196.2 +- 24.3 not); ctrnn: its features centred (as
        # MountainCar's), above uncentred on 4 of 5 tuning seeds 5-9 (mean +14); psi 8, not 4: under the freeze
        # on tuning seeds 5-9 -165.7 +- 3.1 against -175.8 +- 6.9, ahead on 5 of 5 (psi 12 level, 2 and tau 1 or 4 behind)
        num_envs=4, steps=1024, batch_size=128, seq_len=128, epochs=10, gamma=0.9, lmbda=0.95, lr=1e-3,
        lr_schedule="linear", clip=0.2, clip_schedule="constant", ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
        gsde=4, log_std_init=0.0, norm_obs=True, norm_reward=True, hidden=64, head=64, activation="relu",
        norm_freeze=0.5, ctrnn=dict(centred=True, psi=8.0)),
    "CartPole-v1": dict(  # CartPoleNoVel-v1; ctrnn: the CTRNN's tau spread log-evenly over 1.5-10 steps, one
        # per unit (not rl-zoo's: the CTRNN's own), which did better than one tau of 2 on tuning seeds 5-7
        num_envs=8, steps=32, batch_size=256, seq_len=32, epochs=20, gamma=0.98, lmbda=0.8, lr=1e-3,
        lr_schedule="linear", clip=0.2, clip_schedule="linear", ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
        gsde=0, log_std_init=0.0, norm_obs=True, norm_reward=True, hidden=64, head=64, activation="relu",
        norm_freeze=1.0, ctrnn=dict(tau_spread=(1.5, 10.0))),
    "MountainCarContinuous-v0": dict(  # MountainCarContinuousNoVel-v0 (no activation_fn: sb3's tanh); ctrnn: its
        # features centred (gSDE's noise scales with them: uncentred, 2.5x the LSTM's) and 46 units (the LSTM's
        # parameters at 32), which left the full-force phase on 5 of 5 tuning seeds 5-9 (uncentred at 32: 2 of 5)
        num_envs=8, steps=1024, batch_size=256, seq_len=256, epochs=10, gamma=0.9999, lmbda=0.9, lr=7.77e-5,
        lr_schedule="constant", clip=0.1, clip_schedule="constant", ent_coef=0.00429, vf_coef=0.19, max_grad_norm=5.0,
        gsde=8, log_std_init=0.0, norm_obs=True, norm_reward=True, hidden=32, head=64, activation="tanh",
        norm_freeze=1.0, ctrnn=dict(centred=True, hidden=46)),
    SWINGUP: dict(  # the paper's task; not in rl-zoo: Pendulum's settings on 16 whole 120-step trials per batch
        num_envs=16, steps=120, batch_size=480, seq_len=120, epochs=10, gamma=0.98, lmbda=0.95, lr=1e-3,
        lr_schedule="constant", clip=0.2, clip_schedule="constant", ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
        gsde=4, log_std_init=0.0, norm_obs=False, norm_reward=True, hidden=64, head=64, activation="relu",
        norm_freeze=1.0),
}
#: Other Gymnasium ids: sb3's PPO defaults, with rl-zoo's recurrent layout.
GENERIC_DEFAULTS = dict(
    num_envs=8, steps=128, batch_size=256, seq_len=128, epochs=10, gamma=0.99, lmbda=0.95, lr=3e-4,
    lr_schedule="constant", clip=0.2, clip_schedule="constant", ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
    gsde=0, log_std_init=0.0, norm_obs=True, norm_reward=True, hidden=64, head=64, activation="tanh",
    norm_freeze=1.0)
#: The heads' activations by name.
ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}


# ----------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    """The recipe's flags; a ``None`` default comes from the task's row of :data:`TASK_DEFAULTS`."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--report", type=Path, metavar="OUT", help="only rebuild OUT/summary.md and OUT/learning_curve.png")
    p.add_argument("--core", nargs="+", default=["ctrnn"], help=f"recurrent core(s): {', '.join(CORES)}")
    p.add_argument("--env", choices=("gym", SWINGUP), default="gym",
                   help="gym: a Gymnasium id (--env-id); swingup: the paper's task from the angle alone")
    p.add_argument("--env-id", default="Pendulum-v1", help="Gymnasium id, or module:EnvId (default Pendulum-v1)")
    p.add_argument("--hide", type=parse_ints, default=None,
                   help="observation entries to hide, e.g. 2 or 1,3 (default: the velocities of Pendulum, CartPole, MountainCarContinuous)")
    p.add_argument("--seeds", type=parse_ints, default=[0], help="seeds, e.g. 0-4 (default 0)")
    p.add_argument("--frames", type=int, default=100_000, help="environment steps per run (default 100000)")
    p.add_argument("--out", type=Path, default=Path("runs/ppo_pomdp"), help="output folder")
    p.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                   help=SET_HELP)
    for name, kind, text in (
        ("hidden", int, "recurrent units of every core (a task may give the CTRNN its own)"),
        ("head", int, "units of the actor's and the critic's MLP head"),
        ("num-envs", int, "envs collected in parallel"), ("steps", int, "steps per env and batch"),
        ("batch-size", int, "steps per minibatch"), ("seq-len", int, "chunk length (divides --steps and --batch-size)"),
        ("epochs", int, "passes over each batch"), ("lr", float, "Adam learning rate"),
        ("gamma", float, "discount"), ("lmbda", float, "GAE lambda"), ("clip", float, "PPO clip epsilon"),
        ("ent-coef", float, "entropy bonus coefficient"), ("vf-coef", float, "value loss coefficient"),
        ("max-grad-norm", float, "gradient clipping norm"),
        ("gsde", int, "steps between gSDE noise draws (box actions; 0: a state-independent std)"),
        ("log-std-init", float, "the initial log std of the exploration noise"),
        ("norm-freeze", float, "the fraction of --frames after which the observation's statistics stop "
                               "updating (1: never, as sb3's VecNormalize)"),
    ):
        p.add_argument(f"--{name}", type=kind, default=None, help=f"{text} (default: the task's)")
    p.add_argument("--activation", choices=tuple(ACTIVATIONS), default=None,
                   help="the actor's and the critic's hidden layer (default: the task's)")
    for name in ("lr", "clip"):
        p.add_argument(f"--{name}-schedule", choices=("constant", "linear"), default=None,
                       help=f"{name} constant or falling linearly to 0 over the run (default: the task's)")
    for name, text in (("norm-obs", "running normalisation of the observation (VecNormV2)"),
                       ("norm-reward", "the reward scaled by the running std of the discounted return")):
        p.add_argument(f"--{name}", action=argparse.BooleanOptionalAction, default=None, help=f"{text} (default: the task's)")
    p.add_argument("--evals", type=int, default=10, help="evaluation points over the budget (default 10)")
    p.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES,
                   help=f"noise-free episodes per evaluation (default {EVAL_EPISODES})")
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parses and checks the flags; every error is an argparse error (exit 2) before any folder is made."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.report is not None:
        parser.error("--report takes one folder and no other flag: --report OUT")
    bad = [c for c in args.core if c not in CORES]
    if bad or len(set(args.core)) != len(args.core):
        parser.error(f"--core: expected distinct names among {', '.join(CORES)}, got {' '.join(args.core)}")
    if len(set(args.seeds)) != len(args.seeds):
        parser.error(f"--seeds: a seed is given twice: {args.seeds}")
    if args.env == SWINGUP:
        if args.hide:
            parser.error("--hide: the swing-up observes the angle alone already; --hide is for --env gym")
        args.task, args.hide = SWINGUP, []
    else:
        try:
            args.task = gym_spec(args.env_id).id
            args.hide = check_hide(args.task, DEFAULT_HIDE.get(args.task, []) if args.hide is None else args.hide)
        except ValueError as err:
            parser.error(f"--{'hide' if str(err).startswith('hide') else 'env-id'}: {err}")
    hidden_given = args.hidden is not None
    defaults = TASK_DEFAULTS.get(args.task, GENERIC_DEFAULTS)
    for name, value in defaults.items():
        if name != "ctrnn" and getattr(args, name) is None:
            setattr(args, name, value)
    for name in ("frames", "hidden", "head", "num_envs", "steps", "batch_size", "seq_len", "epochs", "evals", "eval_episodes"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("lr", "clip", "max_grad_norm"):
        if not (getattr(args, name) > 0 and math.isfinite(getattr(args, name))):
            parser.error(f"--{name.replace('_', '-')} must be a finite number > 0, got {getattr(args, name)}")
    for name in ("gamma", "lmbda"):
        if not 0 <= getattr(args, name) <= 1:
            parser.error(f"--{name} must lie in [0, 1], got {getattr(args, name)}")
    if not 0 < args.norm_freeze <= 1:
        parser.error(f"--norm-freeze must lie in (0, 1], got {args.norm_freeze}")
    if args.ent_coef < 0 or args.vf_coef < 0 or args.gsde < 0:
        parser.error("--ent-coef, --vf-coef and --gsde must be >= 0")
    if args.steps % args.seq_len or args.batch_size % args.seq_len:
        parser.error(f"--seq-len {args.seq_len} must divide --steps {args.steps} and --batch-size {args.batch_size}")
    if (args.num_envs * args.steps) % args.batch_size:
        parser.error(f"--batch-size {args.batch_size} must divide the batch of --num-envs x --steps = {args.num_envs * args.steps}")
    if args.frames < args.num_envs * args.steps:
        parser.error(f"--frames {args.frames} is below one batch (--num-envs x --steps = {args.num_envs * args.steps})")
    try:
        base = dict(defaults.get("ctrnn", {}))
        units = base.pop("hidden", args.hidden)
        args.ctrnn_hidden = args.hidden if hidden_given else units  # --hidden sets every core's units
        if "tau_spread" in base:
            base["tau"] = tau_spread(args.ctrnn_hidden, *base.pop("tau_spread"))
        args.ctrnn = parse_ctrnn_settings(args.set, args.ctrnn_hidden, base)
    except ValueError as err:
        parser.error(f"--set: {err}")
    return args


# ----------------------------------------------------------------------------- env and agent


def make_env(args, seed: int) -> tuple:
    """The training env (``args.num_envs`` tasks seeded ``1000 * seed + k``) and its observation normalisation (or None)."""
    env = make_task_env(args.task, args.num_envs, hide=args.hide, seed=1000 * seed)
    obs_norm = None
    if args.norm_obs:
        obs_norm = VecNormV2(in_keys=["observation"], decay=1.0, eps=1e-4, reduce_batch_dims=True)
        env.append_transform(obs_norm)
    if args.norm_reward:
        env.append_transform(DiscountedReturnScaling(args.gamma))
    return env, obs_norm


def make_agent(kind: str, args, env) -> dict:
    """The actor (``"policy"``), what collects (``"collect"``: the actor and the critic's core), the actor's twin for the loss (``"loss_actor"``), the critic, the cores.

``"primers"()`` makes the transforms an env needs to carry the agent's state:
the cores' primers and, with gSDE, the noise matrix's primer and redraws.

    With gSDE the policy's :class:`~torchrl.modules.gSDEModule` writes the noisy
    action; the loss actor is the same modules with that output moved aside,
    so that the loss scores the stored action under the current distribution.
    """
    obs_size = env.observation_spec_unbatched["observation"].shape[-1]
    spec = env.action_spec_unbatched
    units = args.ctrnn_hidden if kind == "ctrnn" else args.hidden
    actor_core = make_core(kind, obs_size, units, prefix="actor", ctrnn=args.ctrnn if kind == "ctrnn" else None)
    critic_core = make_core(kind, obs_size, units, prefix="critic", ctrnn=args.ctrnn if kind == "ctrnn" else None)
    noise = []  # the gSDE noise's primer and redraws
    # rl-zoo's net_arch=dict(pi=[head], vf=[head]) with its activation_fn: one hidden layer a head; the
    # actor's is its own module (the latent gSDE's noise reads), the mean a Linear on it.
    activation = ACTIVATIONS[args.activation]
    latent = TensorDictModule(MLP(in_features=units, out_features=args.head, num_cells=[],
                                  activation_class=activation, activate_last_layer=True), ["actor_embed"], ["actor_latent"])
    if isinstance(spec, Bounded):
        n = spec.shape[-1]
        mean = TensorDictModule(nn.Linear(args.head, n), ["actor_latent"], ["loc"])
        if args.gsde:
            gsde = gSDEModule(n, args.head)
            with torch.no_grad():  # sb3's std = exp(log_std_init) per entry; TorchRL's = softplus(log_sigma)
                gsde.log_sigma.fill_(math.log(math.expm1(math.exp(args.log_std_init))))
            detach = TensorDictModule(lambda x: x.detach(), ["actor_latent"], ["actor_latent_sde"])  # sb3: learn_features=False
            keys = ["loc", "actor_latent_sde", "_eps_gSDE"]
            act = TensorDictModule(gsde, keys, ["loc", "scale", "action", "_eps_gSDE"])
            score = TensorDictModule(gsde, keys, ["loc", "scale", "_gsde_action", "_gsde_eps"])
            noise = [lambda: gSDENoise(state_dim=args.head, action_dim=n, expand_specs=True),
                     lambda: gSDEResample(args.gsde)]
            policy_modules, loss_modules = [actor_core, latent, mean, detach, act], [actor_core, latent, mean, detach, score]
        else:
            scale = TensorDictModule(AddStateIndependentNormalScale(n, init_value=args.log_std_init), ["loc"], ["loc", "scale"])
            policy_modules = loss_modules = [actor_core, latent, mean, scale]
        dist_keys, dist, dist_kwargs = ["loc", "scale"], IndependentNormal, {}
    elif isinstance(spec, (OneHot, Categorical)):
        head = TensorDictModule(nn.Linear(args.head, spec.space.n), ["actor_latent"], ["logits"])
        policy_modules = loss_modules = [actor_core, latent, head]
        dist_keys, dist_kwargs = ["logits"], {}
        dist = OneHotCategorical if isinstance(spec, OneHot) else CategoricalDist
    else:
        raise ValueError(f"{args.task}: needs a box or discrete action, got {spec}")

    def actor(modules):
        return ProbabilisticActor(TensorDictSequential(*modules), in_keys=dist_keys, spec=spec,
                                  distribution_class=dist, distribution_kwargs=dist_kwargs, return_log_prob=True)

    critic = TensorDictSequential(critic_core, ValueOperator(MLP(in_features=units, out_features=1, num_cells=[args.head],
                                                                activation_class=activation),
                                                            in_keys=["critic_embed"]))

    def primers():
        return [actor_core.make_tensordict_primer(), critic_core.make_tensordict_primer()] + [make() for make in noise]

    policy = actor(policy_modules)
    # The collector runs the critic's core too, so that every stored step carries the critic's state
    # (sb3-contrib's RecurrentPPO keeps both LSTMs' states): GAE and each training chunk start the
    # critic from it, not from zero in the middle of an episode.
    collect = TensorDictSequential(policy, critic_core)
    return {"policy": policy, "collect": collect, "loss_actor": actor(loss_modules), "critic": critic,
            "cores": [actor_core, critic_core], "primers": primers}


# ----------------------------------------------------------------------------- training


def train(args, kind: str, seed: int, out: Path) -> dict:
    """One PPO run of core ``kind`` with ``seed``; writes ``out/metrics.json`` and ``out/logs``; returns the metrics."""
    torch.manual_seed(seed)
    env, obs_norm = make_env(args, seed)
    agent = make_agent(kind, args, env)
    for primer in agent["primers"]():
        env.append_transform(primer)
    policy, critic = agent["policy"], agent["critic"]
    gae = GAE(gamma=args.gamma, lmbda=args.lmbda, value_network=critic, shifted=True, average_gae=False)
    loss_fn = ClipPPOLoss(agent["loss_actor"], critic, clip_epsilon=args.clip, entropy_coeff=args.ent_coef,
                          critic_coeff=args.vf_coef, loss_critic_type="l2", normalize_advantage=True)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=args.lr, eps=1e-5)  # sb3's Adam eps
    frames_per_batch = args.num_envs * args.steps
    batches = -(-args.frames // frames_per_batch)  # whole batches, at least --frames (as sb3 counts)
    collector = Collector(env, agent["collect"], frames_per_batch=frames_per_batch, total_frames=batches * frames_per_batch)
    logger = CSVLogger(exp_name="ppo", log_dir=str(out / "logs"))
    eval_at = {max(1, round(batches * k / args.evals)) for k in range(1, args.evals + 1)}
    chunks, per_minibatch = frames_per_batch // args.seq_len, args.batch_size // args.seq_len
    evals, balances, first_balance, frames, norm_frozen_at = [], [], None, 0, None
    clock = {"collect": 0.0, "train": 0.0, "eval": 0.0}

    def evaluate(episodes: int) -> dict:
        norm = [obs_norm.frozen_copy()] if obs_norm is not None else []
        return evaluate_policy(args.task, policy, hide=args.hide, transforms=norm, primers=agent["primers"](),
                               episodes=episodes)

    t_start = t_collect = time.perf_counter()
    for i, batch in enumerate(collector, 1):
        t0 = time.perf_counter()
        clock["collect"] += t0 - t_collect
        frames += batch.numel()
        # rl-zoo's schedules: the progress remaining after this batch's frames, 1 -> 0.
        progress = max(0.0, 1.0 - frames / args.frames)
        for group in optim.param_groups:
            group["lr"] = args.lr * (progress if args.lr_schedule == "linear" else 1.0)
        loss_fn.clip_epsilon.fill_(args.clip * (progress if args.clip_schedule == "linear" else 1.0))
        if obs_norm is not None and args.norm_freeze < 1 and not obs_norm.frozen and frames >= args.norm_freeze * args.frames:
            obs_norm.freeze()  # the later batches are collected, trained on and evaluated with these statistics
            norm_frozen_at = frames
        stats = []
        with set_recurrent_mode(True):
            with torch.no_grad():
                gae(batch)
            data = batch.reshape(args.num_envs, -1, args.seq_len).reshape(chunks, args.seq_len)
            for _ in range(args.epochs):
                for idx in torch.randperm(chunks).split(per_minibatch):
                    losses = loss_fn(data[idx])
                    total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                    optim.zero_grad()
                    total.backward()
                    grad = nn.utils.clip_grad_norm_(loss_fn.parameters(), args.max_grad_norm)
                    optim.step()
                    stats.append(torch.stack([losses["loss_objective"].detach(), losses["loss_critic"].detach(),
                                              losses["entropy"].detach(), grad]))
        collector.update_policy_weights_()
        t1 = time.perf_counter()
        clock["train"] += t1 - t0
        for key, v in zip(("loss_objective", "loss_critic", "entropy", "grad_norm"), torch.stack(stats).mean(0).tolist()):
            logger.log_scalar(key, v, step=frames)
        done = batch["next", "done"].squeeze(-1)
        if done.any():
            logger.log_scalar("train_episode_return", batch["next", "episode_reward"][done].mean().item(), step=frames)
        if args.task == SWINGUP:
            trial = evaluate(1)
            balances.append({"frames": frames, "return": trial["returns"][0], "balanced": bool(trial["balanced"][0])})
            logger.log_scalar("eval_trial_return", trial["returns"][0], step=frames)
            if trial["balanced"][0] and first_balance is None:
                first_balance = frames
        if i in eval_at:
            evals.append(summarize_returns(frames, evaluate(args.eval_episodes)["returns"]))
            logger.log_scalar("eval_return", evals[-1]["return_mean"], step=frames)
            print(f"{kind} seed {seed}: {frames} frames, eval return {evals[-1]['return_mean']:.1f} "
                  f"± {evals[-1]['return_std']:.1f}", file=sys.stderr, flush=True)
        t_collect = time.perf_counter()
        clock["eval"] += t_collect - t1
    collector.shutdown()
    cores = agent["cores"]
    metrics = {
        "core": kind, "seed": seed, "task": args.task, "hidden": args.hide, "frames": frames,
        "final_eval_return": evals[-1]["return_mean"], "final_eval_std": evals[-1]["return_std"],
        "final_eval_episodes": args.eval_episodes, "evals": evals, "norm_frozen_at_frames": norm_frozen_at,
        "steps_per_s": frames / (clock["collect"] + clock["train"]), "wall_s": time.perf_counter() - t_start,
        "collect_s": clock["collect"], "train_s": clock["train"], "eval_s": clock["eval"],
        "s_per_1k_steps": 1000 * (clock["collect"] + clock["train"]) / frames,
        "core_parameters": core_parameters(cores),
        "parameters": sum(p.numel() for p in loss_fn.parameters()),
        "ctrnn_tau": [core.cell.tau.detach().tolist() for core in cores] if kind == "ctrnn" else None,
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                     if k not in ("core", "seeds", "out", "set", "report")},
    }
    if args.task == SWINGUP:
        metrics["first_balance_frames"] = first_balance
        metrics["first_balance_trials"] = None if first_balance is None else first_balance // 120
        metrics["balance_checks"] = balances
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics


def main(argv: list[str] | None = None) -> int:
    """The command line: train every ``--core`` x ``--seeds``, or ``--report OUT`` alone."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--report"]:
        if len(argv) != 2:
            build_parser().error("--report takes one folder and no other flag: --report OUT")
        try:
            print(report(Path(argv[1]), title="PPO"))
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
    print(report(args.out, title="PPO"))
    return 0
