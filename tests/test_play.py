"""Watching a controller: ``write_swingup_gif`` and ``recipes/play.py``."""
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from PIL import Image
from tensordict.nn import TensorDictModule, TensorDictSequential

from ctrnn_torchrl.analysis.animation import write_swingup_gif
from ctrnn_torchrl.envs import make_swingup_env
from ctrnn_torchrl.learners import BatchedLearners, LearnerConfig, SwingUpRun
from ctrnn_torchrl.modules import load_policy, save_policy

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
PLAY = ROOT / "recipes" / "play.py"


from ctrnn_torchrl.recipes import play  # noqa: E402  (recipes/play.py, PLAY, runs its main)


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("policy") / "policy.pt"
    save_policy(BatchedLearners([0], LearnerConfig(epochs=1)).policy_of(0), path, metadata={"seed": 0})
    return path


def _printed(out: str, key: str) -> str:
    line = next(line for line in out.splitlines() if line.startswith(f"{key}: "))
    return line.split()[1]


def test_play_writes_a_gif_and_prints_the_return_of_the_noise_free_run(tmp_path, capsys, policy_file):
    gif = tmp_path / "swingup.gif"
    assert play.main([str(policy_file), "--seconds", "2", "--out", str(gif)]) == 0
    out = capsys.readouterr().out
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 20  # 2 s at 10 frames a second
        assert im.info["duration"] == 100 and im.info["loop"] == 0  # real time, looping
    env = make_swingup_env(max_steps=40)
    policy = load_policy(policy_file)
    env.append_transform(policy[0].make_tensordict_primer())
    with torch.no_grad():
        direct = float(env.rollout(40, policy)["next", "reward"].sum())
    assert _printed(out, "return") == f"{direct:.6f}"
    assert _printed(out, "balanced") == "n/a" and _printed(out, "robust") == "n/a"  # shorter than a trial


@pytest.mark.parametrize("content", [b"", b"not a torch file", "other torch file", None])
def test_an_unreadable_or_missing_policy_file_is_an_argparse_error_naming_it(tmp_path, capsys, content):
    path = tmp_path / "policy.pt"
    if content == "other torch file":
        torch.save({"weights": torch.zeros(3)}, path)
    elif content is not None:
        path.write_bytes(content)
    gif = tmp_path / "swingup.gif"
    with pytest.raises(SystemExit) as exit_info:
        play.main([str(path), "--seconds", "2", "--out", str(gif)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert str(path) in err[-1] and ": error: " in err[-1]
    assert not gif.exists()


def test_play_on_the_command_line_exits_2_on_a_bad_file(tmp_path):
    path = tmp_path / "broken.pt"
    path.write_bytes(os.urandom(64))
    # this checkout's package, not whichever one the interpreter has installed (another worktree's)
    paths = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONPATH": paths}
    proc = subprocess.run([sys.executable, str(PLAY), str(path), "--out", str(tmp_path / "x.gif")],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 2
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("play.py: error: ") and str(path) in last and "not a readable policy file" in last
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("argv, flag", [
    (["--seconds", "0"], "--seconds"), (["--seconds", "1.01"], "--seconds"), (["--fps", "30"], "--fps"),
    (["--fps", "0"], "--fps"), (["--out", "no/such/folder/x.gif"], "--out"),
])
def test_bad_arguments_are_argparse_errors(tmp_path, capsys, policy_file, argv, flag):
    with pytest.raises(SystemExit) as exit_info:
        play.main([str(policy_file), *argv])
    assert exit_info.value.code == 2
    assert flag in capsys.readouterr().err.strip().splitlines()[-1]


def _controller(torque_law):
    """A policy of the loaded kind (CTRNN module and head, so the primer and V, context exist) whose torque is
    ``torque_law(theta, theta_dot)`` of the true state: a stand-in for a trained network in the scoring tests."""
    net = BatchedLearners([0], LearnerConfig(epochs=1)).policy_of(0)
    law = TensorDictModule(torque_law, in_keys=[("truth", "theta"), ("truth", "theta_dot")], out_keys=["action"])
    return TensorDictSequential(net[0], net[1], law)


def _swing_up_and_balance(theta, theta_dot):
    """Energy pumping, then PD within ~30 degrees of upright (full state; Eq. 14's rod, I = m l^2 / 3)."""
    m, g, l = 0.5, 9.8, 1.4
    inertia = m * l * l / 3
    err = torch.remainder(theta, 2 * math.pi) - math.pi
    energy = 0.5 * inertia * theta_dot**2 + 0.5 * m * g * l * (1 - torch.cos(theta))
    pump = 3.0 * (m * g * l - energy) * torch.sign(theta_dot + 1e-3)
    return torch.where(err.abs() < 0.5, -12 * err - 2.5 * theta_dot, pump).clamp(-2, 2)


def test_the_scores_are_the_balance_tests_of_the_run(tmp_path):
    balancer = write_swingup_gif(_controller(_swing_up_and_balance), tmp_path / "up.gif", seconds=20.0)
    assert balancer["balanced"] is True and balancer["robust_balanced"] is True
    assert balancer["frames"] == 200 and balancer["steps"] == 400 and not balancer["over_rotated"]
    assert balancer["return"] > 300  # ~17 s upright at r ~ 1
    limp = write_swingup_gif(_controller(lambda th, om: torch.zeros_like(th)), tmp_path / "down.gif", seconds=6.0)
    assert limp["balanced"] is False and limp["robust_balanced"] is None  # 6 s: a trial, but not 20 s
    assert limp["return"] == 0.0 and limp["frames"] == 60
    # the pendulum over-rotating (|theta| > 2 pi) ends the run: not balanced, and the GIF ends there
    spin = write_swingup_gif(_controller(_spin), tmp_path / "spin.gif", seconds=20.0)
    assert spin["over_rotated"] and spin["steps"] < 400
    assert spin["balanced"] is False and spin["robust_balanced"] is False
    with Image.open(tmp_path / "spin.gif") as im:
        assert im.n_frames == spin["frames"] == spin["steps"] // 2


def _spin(theta, theta_dot):
    """Pumps energy without ever stopping: the pendulum goes over the top and round."""
    return 2.0 * torch.sign(theta_dot + 1e-3)


def test_write_swingup_gif_refuses_bad_arguments(tmp_path, policy_file):
    policy = load_policy(policy_file)
    for kwargs, match in [({"seconds": 0.0}, "seconds"), ({"seconds": 1.03}, "multiple"), ({"fps": 21}, "fps"),
                          ({"dpi": -1}, "dpi")]:
        with pytest.raises(ValueError, match=match):
            write_swingup_gif(policy, tmp_path / "x.gif", **kwargs)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        write_swingup_gif(policy, tmp_path / "no" / "x.gif", seconds=1.0)


def test_a_run_with_gifs_writes_each_learners_swingup_gif(tmp_path):
    run = SwingUpRun(tmp_path, [0], LearnerConfig(epochs=1, trials_per_update=2), write_figures=False,
                     gifs=True, progress=False, robust_steps=0)
    run.open()
    run.run(2)
    run.finish()
    with Image.open(tmp_path / "swingup.gif") as im:
        assert im.n_frames == 200  # 20 s at 10 frames a second


@pytest.mark.parametrize("mapping", ["linear", "wrapped"])
def test_a_saved_policy_runs_in_the_env_it_learnt_in(tmp_path, mapping):
    """The file's config sets the angle's map: the rollout of the loaded policy is the learner's own evaluation."""
    from dataclasses import asdict

    from ctrnn_torchrl.analysis.animation import swingup_rollout

    learners = BatchedLearners([0], LearnerConfig(epochs=1, angle_mapping=mapping))
    learners.update()
    own = learners.evaluate()["next", "truth", "theta"][0]
    save_policy(learners.policy_of(0), tmp_path / "p.pt", metadata={"config": asdict(learners.config)})
    replay = swingup_rollout(load_policy(tmp_path / "p.pt"), 120)["next", "truth", "theta"]
    other = swingup_rollout(load_policy(tmp_path / "p.pt"), 120, mapping={"linear": "wrapped", "wrapped": "linear"}[mapping])
    assert torch.allclose(replay, own, atol=1e-6), mapping
    assert (other["next", "truth", "theta"] - own).abs().max() > 1e-3  # the other map is another trial
