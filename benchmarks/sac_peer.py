"""The SAC peer, side by side: stable-baselines3's SAC (its defaults, an MLP) on the package's swing-up.

``recipes/sac_pomdp.py --core mlp --full-observation`` is the fully observed bar
of the recurrent SAC recipe; this runs sb3's own ``SAC("MlpPolicy")`` with its
defaults (lr 3e-4, two layers of 256, batches of 256 uniform transitions, one
update per step after 100, tau 0.005, gamma 0.99, a learnt entropy coefficient)
on the same env (``make_swingup_env``: 6 s trials from rest, the speed observed
by default, in rad with ``--radians`` as the recipe's default) and scores it
with the recipe's protocol: after every trial one noise-free trial from rest
and the package's balance test (``analysis.evaluation``), every
``--eval-every`` steps an evaluation, the 20 s robust test at the end. Per seed
``OUT/sb3_sac/seed<N>/metrics.json`` holds the recipe's fields, so that
``python recipes/sac_pomdp.py --report OUT`` puts its row beside the recipe's::

    pip install -e ".[peers]"
    python benchmarks/sac_peer.py --seeds 0 --frames 48000 --out runs/sac_swingup
    python benchmarks/sac_peer.py --no-radians --out runs/sac_swingup_unit   # the paper's [0, 1] observation
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from ctrnn_torchrl.analysis.evaluation import evaluate_policy, summarize_returns  # noqa: E402
from ctrnn_torchrl.envs.pomdp import SWINGUP  # noqa: E402
from ctrnn_torchrl._constants import TRIAL_STEPS  # noqa: E402
from ctrnn_torchrl.lifecycle import write_json  # noqa: E402
from ctrnn_torchrl.lifecycle.cli import parse_ints  # noqa: E402

#: The name the peer's rows carry in ``metrics.json`` and the report.
CORE = "sb3_sac"
HINT = "benchmarks/sac_peer.py needs stable-baselines3: pip install -e '.[peers]'"
TRIAL = TRIAL_STEPS  # steps per swing-up trial


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=parse_ints, default=[0], help="seeds, e.g. 0-4 (default 0)")
    p.add_argument("--frames", type=int, default=48_000, help="environment steps per run (default 48000: 400 trials)")
    p.add_argument("--angle-only", action="store_true", help="observe the angle alone (default: the speed too)")
    p.add_argument("--radians", action=argparse.BooleanOptionalAction, default=True,
                   help="the observation in rad and rad/s, centred (default); --no-radians: the paper's [0, 1]")
    p.add_argument("--eval-every", type=int, default=4800, help="steps between evaluations (default 4800, as the recipe)")
    p.add_argument("--out", type=Path, default=Path("runs/sac_peer"), help="output folder")
    return p


def parse_args(argv=None) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.frames < TRIAL or args.eval_every < 1:
        parser.error(f"--frames must be >= {TRIAL} (one trial) and --eval-every >= 1")
    if len(set(args.seeds)) != len(args.seeds):
        parser.error(f"--seeds: a seed is given twice: {args.seeds}")
    return args


def gym_swingup(full_observation: bool, radians: bool):
    """The package's swing-up (``make_swingup_env``) as a Gymnasium env for sb3: one pendulum, the same observation."""
    import gymnasium
    import numpy as np
    import torch

    from ctrnn_torchrl.envs import make_swingup_env

    class SwingUp(gymnasium.Env):
        def __init__(self):
            self.env = make_swingup_env(None, full_observation=full_observation, radians=radians)
            spec = self.env.observation_spec["observation"]
            self.observation_space = gymnasium.spaces.Box(spec.space.low.numpy(), spec.space.high.numpy(),
                                                          dtype=np.float32)
            action = self.env.action_spec
            self.action_space = gymnasium.spaces.Box(action.space.low.numpy(), action.space.high.numpy(),
                                                     dtype=np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.td = self.env.reset()
            return self.td["observation"].numpy(), {}

        def step(self, action):
            self.td["action"] = torch.as_tensor(action, dtype=torch.float32).reshape(self.action_space.shape)
            self.td = self.env.step(self.td)["next"]
            return (self.td["observation"].numpy(), float(self.td["reward"]), bool(self.td["terminated"]),
                    bool(self.td["truncated"]), {})

    return SwingUp()


def as_policy(model):
    """An sb3 model as a TorchRL policy (``"observation"`` -> its deterministic ``"action"``) for the recipe's evaluation."""
    import torch
    from tensordict.nn import TensorDictModule

    class Deterministic(torch.nn.Module):
        def forward(self, observation):
            action, _ = model.predict(observation.numpy(), deterministic=True)
            return torch.as_tensor(action, dtype=torch.float32)

    return TensorDictModule(Deterministic(), ["observation"], ["action"])


def train(args, seed: int, out: Path) -> dict:
    """One sb3 SAC run; writes ``out/metrics.json`` and returns it."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    from ctrnn_torchrl.analysis.evaluation import robust_balance

    full = not args.angle_only
    env_kwargs = {"full_observation": full, "radians": args.radians}
    torch.set_num_threads(1)
    model = SAC("MlpPolicy", gym_swingup(full, args.radians), seed=seed, device="cpu", verbose=0)
    policy = as_policy(model)
    evals, balances, first = [], [], {"frames": None, "wall_s": None}
    clock = {"eval": 0.0, "start": time.perf_counter()}

    class Trials(BaseCallback):
        """After every trial the balance test from rest; every ``--eval-every`` steps an evaluation."""

        def _on_step(self):
            frames = self.num_timesteps
            if frames % TRIAL:
                return True
            t0 = time.perf_counter()
            trial = evaluate_policy(SWINGUP, policy, episodes=1, **env_kwargs)
            balances.append({"frames": frames, "return": trial["returns"][0], "balanced": bool(trial["balanced"][0])})
            if trial["balanced"][0] and first["frames"] is None:
                first.update(frames=frames, wall_s=t0 - clock["start"] - clock["eval"])
                print(f"{CORE} seed {seed}: first balance at trial {frames // TRIAL}", file=sys.stderr, flush=True)
            if frames % args.eval_every == 0 or frames == args.frames:
                evals.append(summarize_returns(frames, trial["returns"]))
                print(f"{CORE} seed {seed}: {frames} frames, eval return {evals[-1]['return_mean']:.1f}",
                      file=sys.stderr, flush=True)
            clock["eval"] += time.perf_counter() - t0
            return True

    frames = TRIAL * (args.frames // TRIAL)
    model.learn(total_timesteps=frames, callback=Trials())
    wall = time.perf_counter() - clock["start"]
    if not evals or evals[-1]["frames"] != frames:
        evals.append(summarize_returns(frames, evaluate_policy(SWINGUP, policy, episodes=1, **env_kwargs)["returns"]))
    train_s = wall - clock["eval"]
    metrics = {
        "core": CORE, "seed": seed, "task": SWINGUP, "hidden": [], "frames": frames, "full_observation": full,
        "final_eval_return": evals[-1]["return_mean"], "final_eval_std": evals[-1]["return_std"],
        "final_eval_episodes": 1, "evals": evals,
        "steps_per_s": frames / train_s, "wall_s": wall, "train_s": train_s, "eval_s": clock["eval"],
        "s_per_1k_steps": 1000 * train_s / frames, "core_parameters": 0,
        "parameters": sum(p.numel() for p in model.policy.parameters()),
        "first_balance_steps": first["frames"],
        "first_balance_trial": None if first["frames"] is None else first["frames"] // TRIAL,
        "first_balance_wall_s": first["wall_s"],
        "robust_balance": robust_balance(policy, **env_kwargs), "balance_checks": balances,
        "settings": {"source": "stable-baselines3 SAC defaults", "radians": args.radians, "env": SWINGUP},
    }
    metrics["first_balance_trials"] = metrics["first_balance_trial"]
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "metrics.json", metrics, what="metrics")  # strict JSON, atomically, as the recipes write theirs
    return metrics


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print(HINT, file=sys.stderr)
        return 0
    for seed in args.seeds:
        train(args, seed, args.out / CORE / f"seed{seed}")
    from ctrnn_torchrl.analysis.agents import report

    print(report(args.out, title="SAC"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
