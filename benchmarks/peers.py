"""The peer, side by side: sb3-contrib's RecurrentPPO with rl-baselines3-zoo's ``ppo_lstm`` settings, on the recipe's tasks.

It trains ``sb3_contrib.RecurrentPPO`` on the same Gymnasium tasks as
``recipes/ppo_pomdp.py`` (the same entries removed from the observation, the
same training-env seeds ``1000 * seed + k``, the same frame budget in whole
batches) and evaluates it with the recipe's own protocol
(:mod:`ctrnn_torchrl.analysis.evaluation`: ``EVAL_EPISODES`` noise-free episodes,
episode ``j`` from the Gymnasium seed ``EVAL_SEED + j``, the LSTM state reset
at the start, the deterministic action) at the recipe's evaluation points. Per
seed it writes ``OUT/sb3_lstm/seed<N>/metrics.json`` with the fields the recipe
writes, so that ``python recipes/ppo_pomdp.py --report OUT`` puts its rows
beside the cores'::

    pip install -e ".[peers]"
    python benchmarks/peers.py --env-id Pendulum-v1 --hide 2 --seeds 0-4 --frames 100000 --out runs/ppo_pendulum
    python benchmarks/peers.py --env-id CartPole-v1 --hide 1,3 --seeds 0-4 --frames 100000 --out runs/ppo_cartpole

Hyper-parameters: ``hyperparams/ppo_lstm.yml`` of rl-baselines3-zoo at commit
22e3ff2 (2026-04-23), the entries ``PendulumNoVel-v1``, ``CartPoleNoVel-v1`` and
``MountainCarContinuousNoVel-v0`` (:data:`RL_ZOO`), as rl-zoo applies them:
``normalize`` wraps the training envs in ``VecNormalize(gamma=gamma)`` (the
observation and the reward; evaluation normalises the observation with the
training statistics, frozen, and scores the raw reward), ``lin_X`` is a
schedule falling linearly from X to 0 over the run. One departure: rl-zoo's
NoVel tasks zero the velocities (``MaskVelocityWrapper``); here they are
removed, as the recipe's ``HideObservation`` does, so both see the same
observation (a zeroed entry carries nothing either way).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from ctrnn_torchrl.analysis.evaluation import EVAL_EPISODES, EVAL_SEED, summarize_returns  # noqa: E402
from ctrnn_torchrl.envs import gym_spec  # noqa: E402
from ctrnn_torchrl.lifecycle import write_json  # noqa: E402
from ctrnn_torchrl.lifecycle.cli import parse_ints  # noqa: E402

#: The core name the peer's rows carry in ``metrics.json`` and the report.
CORE = "sb3_lstm"
HINT = "benchmarks/peers.py needs sb3-contrib: pip install -e '.[peers]'"

#: rl-baselines3-zoo's ppo_lstm.yml (commit 22e3ff2) per task, keyed by the base Gymnasium id.
RL_ZOO = {
    "Pendulum-v1": dict(  # PendulumNoVel-v1
        normalize=True, n_envs=4, n_timesteps=100_000, n_steps=1024, batch_size=128, gae_lambda=0.95, gamma=0.9,
        n_epochs=10, ent_coef=0.0, learning_rate=1e-3, clip_range=0.2, use_sde=True, sde_sample_freq=4,
        policy_kwargs=dict(ortho_init=False, activation_fn="relu", lstm_hidden_size=64, enable_critic_lstm=True,
                           net_arch=dict(pi=[64], vf=[64]))),
    "CartPole-v1": dict(  # CartPoleNoVel-v1
        normalize=True, n_envs=8, n_timesteps=100_000, n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98,
        n_epochs=20, ent_coef=0.0, learning_rate="lin_0.001", clip_range="lin_0.2",
        policy_kwargs=dict(ortho_init=False, activation_fn="relu", lstm_hidden_size=64, enable_critic_lstm=True,
                           net_arch=dict(pi=[64], vf=[64]))),
    "MountainCarContinuous-v0": dict(  # MountainCarContinuousNoVel-v0
        normalize=True, n_envs=8, n_timesteps=300_000, batch_size=256, n_steps=1024, gamma=0.9999,
        learning_rate=7.77e-05, ent_coef=0.00429, clip_range=0.1, n_epochs=10, gae_lambda=0.9, max_grad_norm=5,
        vf_coef=0.19, use_sde=True, sde_sample_freq=8,
        policy_kwargs=dict(log_std_init=0.0, ortho_init=False, lstm_hidden_size=32, enable_critic_lstm=True,
                           net_arch=dict(pi=[64], vf=[64]))),
}
#: The hidden entries of rl-zoo's MaskVelocityWrapper, the recipe's defaults too.
HIDDEN = {"Pendulum-v1": [2], "CartPole-v1": [1, 3], "MountainCarContinuous-v0": [1]}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="Pendulum-v1", help=f"one of {', '.join(RL_ZOO)} (default Pendulum-v1)")
    p.add_argument("--hide", type=parse_ints, default=None, help="observation entries to remove (default: rl-zoo's)")
    p.add_argument("--seeds", type=parse_ints, default=[0], help="seeds, e.g. 0-4 (default 0)")
    p.add_argument("--frames", type=int, default=None, help="environment steps per run (default: rl-zoo's n_timesteps)")
    p.add_argument("--out", type=Path, default=Path("runs/peers"), help="output folder")
    p.add_argument("--evals", type=int, default=10, help="evaluation points over the budget (default 10, as the recipe)")
    p.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES, help=f"episodes per evaluation (default {EVAL_EPISODES})")
    return p


def parse_args(argv=None) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        spec = gym_spec(args.env_id)
    except ValueError as err:
        parser.error(f"--env-id: {err}")
    if spec.id not in RL_ZOO:
        parser.error(f"--env-id: rl-zoo's ppo_lstm settings are known for {', '.join(RL_ZOO)}, not {spec.id}")
    args.task = spec.id
    if args.hide is None:
        args.hide = HIDDEN[spec.id]
    if args.frames is None:
        args.frames = RL_ZOO[spec.id]["n_timesteps"]
    if args.frames < 1 or args.evals < 1 or args.eval_episodes < 1:
        parser.error("--frames, --evals and --eval-episodes must be >= 1")
    if len(set(args.seeds)) != len(args.seeds):
        parser.error(f"--seeds: a seed is given twice: {args.seeds}")
    return args


def hide_wrapper(env, hide):
    """``env`` with the observation entries ``hide`` removed (the peer's twin of :class:`~ctrnn_torchrl.envs.HideObservation`)."""
    import gymnasium
    import numpy as np

    n = env.observation_space.shape[0]
    bad = [i for i in hide if not -n <= i < n]
    if bad:
        raise ValueError(f"hide: index {bad[0]} is outside the observation of size {n}")
    keep = np.array([i for i in range(n) if i not in {h % n for h in hide}])
    space = gymnasium.spaces.Box(env.observation_space.low[keep], env.observation_space.high[keep],
                                 dtype=env.observation_space.dtype)
    return gymnasium.wrappers.TransformObservation(env, lambda obs: obs[keep], space)


def make_eval_env(task: str, hide, j: int):
    """Evaluation episode ``j``'s env and first observation: reset with the Gymnasium seed ``EVAL_SEED + j``."""
    import gymnasium

    env = hide_wrapper(gymnasium.make(task), hide)
    obs, _ = env.reset(seed=EVAL_SEED + j)
    return env, obs


def schedule(value):
    """rl-zoo's ``lin_X``: X times the progress remaining (1 -> 0); a number stays constant."""
    if isinstance(value, str) and value.startswith("lin_"):
        start = float(value[4:])
        return lambda progress_remaining: progress_remaining * start
    return value


def evaluate(model, venv, task: str, hide, episodes: int) -> list[float]:
    """The recipe's protocol on an sb3 model: the returns of ``episodes`` noise-free episodes from the seeded starts."""
    import numpy as np

    returns = []
    for j in range(episodes):
        env, obs = make_eval_env(task, hide, j)
        state, start, total, done = None, np.ones((1,), dtype=bool), 0.0, False
        while not done:
            x = venv.normalize_obs(obs[None]) if venv is not None else obs[None]
            action, state = model.predict(x, state=state, episode_start=start, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action[0])
            total += float(reward)
            start = np.zeros((1,), dtype=bool)
            done = terminated or truncated
        env.close()
        returns.append(total)
    return returns


def train(args, seed: int, out: Path) -> dict:
    """One RecurrentPPO run; writes ``out/metrics.json`` and returns it."""
    import gymnasium
    import torch
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    hp = dict(RL_ZOO[args.task])
    hp.pop("n_timesteps")
    normalize, n_envs = hp.pop("normalize"), hp.pop("n_envs")
    kwargs = dict(hp["policy_kwargs"])
    if kwargs.get("activation_fn") == "relu":
        kwargs["activation_fn"] = torch.nn.ReLU
    hp["policy_kwargs"] = kwargs
    for name in ("learning_rate", "clip_range"):
        hp[name] = schedule(hp[name])
    torch.set_num_threads(1)
    venv = DummyVecEnv([lambda: Monitor(hide_wrapper(gymnasium.make(args.task), args.hide))] * n_envs)
    norm = VecNormalize(venv, gamma=hp["gamma"]) if normalize else None
    model = RecurrentPPO("MlpLstmPolicy", norm or venv, seed=seed, device="cpu", verbose=0, **hp)
    venv.seed(1000 * seed)  # after the model's own seeding: env k gets 1000 * seed + k, as the recipe's training envs
    frames_per_batch = n_envs * hp["n_steps"]
    batches = -(-args.frames // frames_per_batch)
    eval_at = {frames_per_batch * max(1, round(batches * k / args.evals)) for k in range(1, args.evals + 1)}
    evals, clock = [], {"collect": 0.0, "train": 0.0, "eval": 0.0}

    def run_eval(frames):
        t0 = time.perf_counter()
        r = evaluate(model, norm, args.task, args.hide, args.eval_episodes)
        evals.append(summarize_returns(frames, r))
        clock["eval"] += time.perf_counter() - t0
        print(f"{CORE} seed {seed}: {frames} frames, eval return {evals[-1]['return_mean']:.1f} "
              f"± {evals[-1]['return_std']:.1f}", file=sys.stderr, flush=True)

    class Clock(BaseCallback):
        """Splits the wall time into collection and training and evaluates at the recipe's points."""

        def _on_rollout_start(self):
            now = time.perf_counter()
            if self._mark is not None:
                clock["train"] += now - self._mark
            if self.num_timesteps in eval_at:
                run_eval(self.num_timesteps)
            self._start = time.perf_counter()

        def _on_rollout_end(self):
            self._mark = time.perf_counter()
            clock["collect"] += self._mark - self._start

        def _on_step(self):
            return True

    cb = Clock()
    cb._mark = None
    t_start = time.perf_counter()
    model.learn(total_timesteps=args.frames, callback=cb)
    clock["train"] += time.perf_counter() - cb._mark
    frames = model.num_timesteps
    run_eval(frames)
    wall = time.perf_counter() - t_start
    lstm = [m for name, m in model.policy.named_modules() if isinstance(m, torch.nn.LSTM)]
    metrics = {
        "core": CORE, "seed": seed, "task": args.task, "hidden": args.hide, "frames": frames,
        "final_eval_return": evals[-1]["return_mean"], "final_eval_std": evals[-1]["return_std"],
        "final_eval_episodes": args.eval_episodes, "evals": evals,
        "steps_per_s": frames / (clock["collect"] + clock["train"]), "wall_s": wall,
        "collect_s": clock["collect"], "train_s": clock["train"], "eval_s": clock["eval"],
        "s_per_1k_steps": 1000 * (clock["collect"] + clock["train"]) / frames,
        "core_parameters": sum(p.numel() for m in lstm for p in m.parameters()),
        "parameters": sum(p.numel() for p in model.policy.parameters()),
        "settings": {"source": "rl-baselines3-zoo 22e3ff2 hyperparams/ppo_lstm.yml",
                     **{k: v for k, v in RL_ZOO[args.task].items() if k != "policy_kwargs"},
                     "policy_kwargs": RL_ZOO[args.task]["policy_kwargs"], "task": args.task,
                     "env": "gym", "env_id": args.task, "hide": args.hide, "eval_episodes": args.eval_episodes,
                     "evals": args.evals},
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "metrics.json", metrics, what="metrics")  # strict JSON, atomically, as the recipes write theirs
    return metrics


def main(argv=None) -> int:
    try:
        import sb3_contrib  # noqa: F401
    except ImportError:
        print(HINT, file=sys.stderr)
        return 0
    args = parse_args(argv)
    for seed in args.seeds:
        m = train(args, seed, args.out / CORE / f"seed{seed}")
        print(f"{CORE} seed {seed}: final {m['final_eval_return']:.1f} in {m['wall_s']:.0f} s "
              f"({m['s_per_1k_steps']:.2f} s per 1k steps)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
