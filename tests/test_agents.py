"""The agents' harness (ctrnn_torchrl.agents): a run killed and resumed ends as one never interrupted, a changed
setting / logger / second process is refused in one line, SIGINT and SIGTERM checkpoint and exit 130 / 143,
one CLI across the console scripts, a core of one's own through both agents, PPO's policy file."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers import flags
import torch

from ctrnn_torchrl.agents import plan
from ctrnn_torchrl.lifecycle import FolderLock
from ctrnn_torchrl.recipes import RECIPES
from ctrnn_torchrl.recipes.ppo_pomdp import PPOAgent
from ctrnn_torchrl.recipes.sac_pomdp import SACAgent

ROOT = Path(__file__).resolve().parents[1]
FAULTS = Path(__file__).with_name("faults.py")
TIMING = {"steps_per_s", "wall_s", "collect_s", "train_s", "eval_s", "s_per_1k_steps", "first_balance_wall_s"}

PPO_SWINGUP = ["--env", "swingup", "--core", "gru", "--num-envs", "2", "--steps", "120", "--batch-size", "120",
               "--seq-len", "120", "--epochs", "1", "--hidden", "8", "--head", "16", "--frames", "960", "--evals", "1",
               "--eval-episodes", "2", "--no-progress"]
SAC_SWINGUP = ["--env", "swingup", "--core", "gru", "--hidden", "8", "--head", "32", "--frames", "600",
               "--init-random-frames", "240", "--utd", "0.1", "--evals", "1", "--eval-episodes", "2", "--slices", "4",
               "--slice-len", "16", "--burn-in", "4", "--no-progress"]
PPO_PENDULUM = ["--env-id", "Pendulum-v1", "--core", "gru", "--num-envs", "2", "--steps", "64", "--batch-size", "64",
                "--seq-len", "32", "--epochs", "1", "--hidden", "8", "--head", "16", "--frames", "512", "--evals", "2",
                "--eval-episodes", "2", "--no-progress"]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def cli(script: str, *args, fault: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    """A console script (``ctrnn-ppo``) in a process of its own, through tests/faults.py."""
    cmd = [sys.executable, str(FAULTS), fault or "none", script, *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=_env())
    if check and proc.returncode:
        raise AssertionError(f"{cmd} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc


def metrics(folder: Path) -> dict:
    m = json.loads((folder / "metrics.json").read_text())
    return {k: v for k, v in m.items() if k not in TIMING}


def csv_rows(folder: Path) -> dict[str, list[str]]:
    return {p.stem: p.read_text().splitlines() for p in sorted((folder / "logs").rglob("*.csv"))}


@pytest.mark.parametrize("script, args, kill_after", [
    ("ctrnn-ppo", PPO_SWINGUP, 2), ("ctrnn-sac", SAC_SWINGUP, 2),
    # batches of half a trial, killed after the third: the checkpoint falls mid-trial, the pendulum's state in it
    ("ctrnn-ppo", flags(PPO_SWINGUP, steps=60, seq_len=60, batch_size=60, frames=600), 3),
], ids=["ppo", "sac", "ppo-mid-trial"])
def test_a_swingup_run_killed_and_resumed_ends_as_one_never_interrupted(tmp_path, script, args, kill_after, capsys):
    from ctrnn_torchrl.recipes import run as recipe

    assert recipe(RECIPES[script], [*args, "--out", str(tmp_path / "whole")]) == 0
    killed = cli(script, *args, "--out", str(tmp_path / "cut"), "--checkpoint-every", "0",
                 fault=f"kill-after-agent-save:{kill_after}", check=False)
    assert killed.returncode == -signal.SIGKILL
    run = tmp_path / "cut" / "gru" / "seed0"
    assert (run / "checkpoint.pt").exists() and not (run / "metrics.json").exists()
    capsys.readouterr()
    assert recipe(RECIPES[script], [*args, "--out", str(tmp_path / "cut")]) == 0
    assert "resuming" in capsys.readouterr().err
    whole = tmp_path / "whole" / "gru" / "seed0"
    assert metrics(run) == metrics(whole)
    assert csv_rows(run) == csv_rows(whole)  # every row once, the same numbers
    a, b = (torch.load(f / "policy.pt", weights_only=True)["weights"] for f in (run, whole))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert recipe(RECIPES[script], [*args, "--out", str(tmp_path / "cut")]) == 0  # finished: not run again
    assert csv_rows(run) == csv_rows(whole) and "resuming" not in capsys.readouterr().err


def test_a_gymnasium_run_killed_and_resumed_loses_and_repeats_no_log_row(tmp_path):
    from ctrnn_torchrl.recipes.ppo_pomdp import main

    killed = cli("ctrnn-ppo", *PPO_PENDULUM, "--out", str(tmp_path), "--checkpoint-every", "0",
                 fault="kill-after-agent-save:2", check=False)
    assert killed.returncode == -signal.SIGKILL
    assert main([*PPO_PENDULUM, "--out", str(tmp_path)]) == 0
    rows = csv_rows(tmp_path / "gru" / "seed0")
    steps = [int(r.split(",")[0]) for r in rows["loss_objective"]]
    assert steps == [128 * k for k in range(1, 5)]  # one row a batch, none twice
    assert [int(r.split(",")[0]) for r in rows["eval_return"]] == [256, 512]
    assert metrics(tmp_path / "gru" / "seed0")["frames"] == 512


def test_another_setting_or_logger_is_refused_in_one_line_and_changes_nothing(tmp_path, capsys):
    from ctrnn_torchrl.recipes.ppo_pomdp import main

    out = tmp_path / "run"
    args = flags(PPO_PENDULUM, frames=256, evals=1, out=out)
    assert main(args) == 0
    folder = out / "gru" / "seed0"
    before = {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file() and p.name != "run.lock"}
    capsys.readouterr()
    assert main([*args, "--lr", "0.01"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lr: checkpoint 0.001, command 0.01" in err[0]
    assert main([*args, "--logger", "tensorboard"]) == 2
    assert "logger: checkpoint 'csv', command 'tensorboard'" in capsys.readouterr().err
    from ctrnn_torchrl.recipes.sac_pomdp import main as sac_main

    assert sac_main(["--env-id", "Pendulum-v1", "--core", "gru", "--hidden", "8", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()  # another agent's run: said so, not as 20 settings' diff
    assert len(err) == 1 and "holds a ppo run (ctrnn-ppo), not a sac one" in err[0] and "version" not in err[0]
    after = {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file() and p.name != "run.lock"}
    assert after == before


def test_a_second_process_on_a_run_is_refused_naming_the_holder(tmp_path, capsys):
    from ctrnn_torchrl.recipes.ppo_pomdp import main

    lock = FolderLock(tmp_path / "gru" / "seed0")
    lock.acquire()
    try:
        assert main([*PPO_PENDULUM, "--out", str(tmp_path)]) == 2
    finally:
        lock.release()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"pid {os.getpid()}" in err[0] and "in use by another process" in err[0]


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_checkpoints_and_exits_leaving_no_finished_looking_outputs(tmp_path, sig, status):
    args = flags(SAC_SWINGUP, frames=96000, out=tmp_path)
    proc = subprocess.Popen([sys.executable, str(FAULTS), "none", "ctrnn-sac", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env())
    folder = tmp_path / "gru" / "seed0"
    deadline = time.monotonic() + 120
    while not (folder / "logs").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == status, err
    lines = [line for line in err.splitlines() if "stopped" in line]
    assert len(lines) == 1 and "resume with" in lines[0] and "Traceback" not in err
    assert (folder / "checkpoint.pt").exists()
    assert not (folder / "metrics.json").exists() and not (folder / "policy.pt").exists()
    assert not (tmp_path / "summary.md").exists()


@pytest.mark.parametrize("script, args, message", [
    ("ppo_pomdp", ["--out", "FILE/run"], "exists and is not a folder"),
    ("sac_pomdp", ["--env-id", "CartPole-v1", "--out", "NEW"], "SAC here needs a box action"),
    ("ppo_pomdp", ["--seeds", "0-1", "--seeds", "5", "--out", "NEW"], "--seeds is given twice"),
    ("ppo_pomdp", ["--core", "nope", "--out", "NEW"], "--core: expected distinct names among ctrnn, gru"),
    ("ppo_pomdp", ["--core", "gru", "--set", "tau=5", "--out", "NEW"], "no setting of the core(s) gru"),
    ("sac_pomdp", ["--buffer", str(10**12), "--out", "NEW"], "would need"),
])
def test_bad_commands_are_one_line_before_any_folder(tmp_path, capsys, script, args, message):
    import importlib

    (tmp_path / "FILE").write_text("")
    args = [a.replace("FILE", str(tmp_path / "FILE")).replace("NEW", str(tmp_path / "new")) for a in args]
    with pytest.raises(SystemExit) as exit_:
        importlib.import_module(f"ctrnn_torchrl.recipes.{script}").main(args)
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and not (tmp_path / "new").exists()


@pytest.mark.parametrize("script", ["ppo_pomdp", "sac_pomdp", "gym_pomdp"])
def test_a_task_whose_package_is_missing_is_one_line_naming_the_id(tmp_path, capsys, monkeypatch, script):
    """LunarLander without Box2D: gymnasium's ``DependencyNotInstalled`` and its 40-line traceback, before."""
    import importlib

    for name in [m for m in sys.modules if m == "Box2D" or m.startswith(("Box2D.", "gymnasium.envs.box2d"))]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "Box2D", None)  # import Box2D now raises ImportError
    with pytest.raises(SystemExit) as exit_:
        importlib.import_module(f"ctrnn_torchrl.recipes.{script}").main(
            ["--env-id", "LunarLanderContinuous-v3", "--out", str(tmp_path / "new")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "--env-id" in err[-1] and "'LunarLanderContinuous-v3' needs a package that is not installed" in err[-1]
    assert "box2d" in err[-1] and "Traceback" not in "".join(err) and not (tmp_path / "new").exists()


SHARED = ["--seed", "3", "--out", "OUT", "--threads", "1", "--device", "cpu", "--logger", "csv", "--no-progress",
          "--checkpoint-every", "5"]


@pytest.mark.parametrize("recipe", ["pendulum_swingup", "sweep", "ppo_pomdp", "sac_pomdp", "gym_pomdp"])
def test_every_training_script_takes_the_shared_flags_with_one_meaning(recipe, tmp_path):
    import importlib

    from ctrnn_torchrl.lifecycle.cli import run_seeds

    parser = importlib.import_module(f"ctrnn_torchrl.recipes.{recipe}").build_parser()
    flags = [a.replace("OUT", str(tmp_path)) for a in SHARED]
    if recipe == "gym_pomdp":  # it keeps no checkpoint
        flags = flags[:-2]
    args = parser.parse_args([*flags, "--set"])
    assert run_seeds(parser, args) == [3] and args.out == tmp_path and args.logger == "csv" and args.no_progress
    with pytest.raises(SystemExit):
        parser.parse_args(["--seed", "3", "--seed", "4"])
    with pytest.raises(SystemExit):
        parser.parse_args(["--seed", "3", "--seeds", "4-5"])


@pytest.mark.parametrize("script", sorted(RECIPES))
def test_help_texts_are_for_an_installed_user(script, capsys):
    import importlib

    module = importlib.import_module(f"ctrnn_torchrl.recipes.{RECIPES[script]}")
    with pytest.raises(SystemExit):
        module.main(["--help"])
    text = capsys.readouterr().out
    assert "python recipes/" not in text and "docs/" not in text and "benchmarks/" not in text
    assert f"{script} " in text  # its examples are the console script's


def test_a_core_of_ones_own_is_one_file_and_one_registration_and_trains_both_agents(tmp_path):
    from tests.toy_core import register

    from ctrnn_torchrl import load_policy
    from ctrnn_torchrl.modules.cores import unregister_core

    register()
    try:
        for agent, extra in ((PPOAgent, PPO_PENDULUM), (SACAgent, SAC_SWINGUP)):
            args = [a if a != "gru" else "toy" for a in extra] + ["--set", "leak=0.8", "--out", str(tmp_path / agent.name)]
            p = plan(agent, args)
            assert p.settings == {"toy": {"leak": 0.8}}
            for run in p.runs():
                m = run.execute()
                assert m["core"] == "toy" and m["core_parameters"] > 0 and m["frames"] >= 512
                policy = load_policy(run.out / "policy.pt")  # rebuilt by the registry, by name
                assert policy is not None
    finally:
        unregister_core("toy")


def test_ppos_policy_file_acts_as_the_trained_actor_with_its_normalisation(tmp_path):
    from torchrl.envs import ExplorationType, set_exploration_type

    from ctrnn_torchrl import load_policy
    from ctrnn_torchrl.envs.pomdp import make_task_env

    p = plan(PPOAgent, [*PPO_PENDULUM, "--out", str(tmp_path)])
    run = next(p.runs())
    run.execute()
    agent = run.agent
    loaded = load_policy(run.out / "policy.pt")
    assert loaded.metadata["agent"] == "PPO, GRU" and agent.obs_norm is not None

    def actions(policy, transforms):
        env = make_task_env("Pendulum-v1", 1, hide=[2], seed=123)
        for t in transforms:
            env.append_transform(t)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            return env.rollout(50, policy)["action"]

    trained = actions(agent.policy, [agent.obs_norm.frozen_copy(), *agent.primers()])
    played = actions(loaded, [loaded[1].make_tensordict_primer()])
    assert torch.allclose(trained, played, atol=1e-5)


def test_ppos_swingup_policy_plays(tmp_path, capsys):
    from ctrnn_torchrl.recipes.play import main as play

    p = plan(PPOAgent, flags(PPO_SWINGUP, frames=240, evals=1, out=tmp_path))
    for run in p.runs():
        run.execute()
    gif = tmp_path / "play.gif"
    assert play([str(tmp_path / "gru" / "seed0" / "policy.pt"), "--seconds", "1", "--out", str(gif)]) == 0
    assert gif.exists() and "return:" in capsys.readouterr().out


def test_the_td_lambda_advantage_is_torchrls_gae_on_the_papers_discount():
    """Eq. 12's TD(lambda) target computes what TorchRL's GAE does with gamma = 1 - dt/tau, rewards x dt/tau,
    a done at each trial's last step, and V = 0 after it: the two pinned together."""
    from torchrl.objectives.value.functional import generalized_advantage_estimate

    from ctrnn_torchrl.objectives.td import continuous_td_error, lambda_advantage

    torch.manual_seed(0)
    tau, lmbda, T = 10.0, 0.8, 120
    value, reward = torch.rand(3, T), torch.rand(3, T)  # float32, as the learners train
    mask = torch.ones(3, T, dtype=torch.bool)
    mask[1, 90:] = False  # a trial cut short (over-rotation): padding after it
    ours = lambda_advantage(continuous_td_error(value, reward, mask, tau_value=tau), mask, tau_value=tau, lmbda=lmbda)
    k = 1.0 / tau
    length = mask.sum(-1)
    done = torch.zeros(3, T, 1, dtype=torch.bool)
    done[torch.arange(3), length - 1] = True
    v = (value * mask).unsqueeze(-1)
    next_v = torch.nn.functional.pad(v[:, 1:], (0, 0, 0, 1))
    adv, _ = generalized_advantage_estimate(1 - k, lmbda, v, next_v, (reward * k * mask).unsqueeze(-1), done, done)
    assert (ours - adv.squeeze(-1) * mask).abs().max() < 1e-6  # float32 rounding, the two orders of the sums


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
@pytest.mark.parametrize("recipe, args", [("ppo_pomdp", PPO_PENDULUM), ("sac_pomdp", SAC_SWINGUP)])
def test_on_cuda_the_networks_train_there_and_the_envs_stay_on_the_cpu(tmp_path, recipe, args):
    import importlib

    module = importlib.import_module(f"ctrnn_torchrl.recipes.{recipe}")
    assert module.main([*args, "--device", "cuda", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "gru" / "seed0" / "metrics.json").read_text())["diverged"] is None


def test_without_cuda_the_device_flag_says_so_in_one_line(tmp_path, capsys):
    from ctrnn_torchrl.recipes.ppo_pomdp import main

    if torch.cuda.is_available():
        pytest.skip("CUDA is here")
    with pytest.raises(SystemExit) as exit_:
        main([*PPO_PENDULUM, "--device", "cuda", "--out", str(tmp_path / "new")])
    assert exit_.value.code == 2 and "CUDA is not available" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()
