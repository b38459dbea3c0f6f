"""The Gymnasium POMDP recipe: its env hides theta_dot, its Gym-scale returns are Gymnasium's, and it runs."""
import functools
import json
import math
from pathlib import Path

import gymnasium
import pytest
import torch

from ctrnn_torchrl.learners import BatchedLearners, LearnerConfig

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
from ctrnn_torchrl.recipes import gym_pomdp  # noqa: E402  (recipes/gym_pomdp.py runs its main)

TINY = LearnerConfig(max_steps=200, epochs=1, train_trials=2)


def test_env_hides_theta_dot_and_maps_to_unit_ranges():
    env = gym_pomdp.make_gym_pomdp_env(2, seeds=[0, 1])
    obs_spec = env.observation_spec["observation"]
    assert obs_spec.shape == (2, 2)  # [cos theta, sin theta]: theta_dot (index 2) is gone
    torch.testing.assert_close(obs_spec.space.low, torch.zeros(2, 2))
    torch.testing.assert_close(obs_spec.space.high, torch.ones(2, 2))
    td = env.reset()
    theta = torch.tensor([task.unwrapped.state[0] for task in env.base_env._env.envs], dtype=torch.float32)
    expected = (torch.stack([theta.cos(), theta.sin()], -1) + 1) / 2
    torch.testing.assert_close(td["observation"], expected)
    rollout = env.rollout(200, break_when_any_done=False)
    assert rollout.shape == (2, 200)
    assert rollout["next", "truncated"][:, -1].all() and not rollout["next", "done"][:, :-1].any()
    reward = rollout["next", "reward"]
    assert reward.min() >= 0 and reward.max() <= 1
    # A task's seed fixes its episodes, whatever batch it is in.
    alone = gym_pomdp.make_gym_pomdp_env(1, seeds=[1]).reset()
    torch.testing.assert_close(alone["observation"][0], td["observation"][1])


def test_gym_returns_are_gymnasiums_own():
    learners = BatchedLearners(
        [0], TINY, env_factory=functools.partial(gym_pomdp.make_gym_pomdp_env, seeds=[0])
    )
    rollout = learners.collect(0.1)
    ours, steps = gym_pomdp.gym_returns(learners.env, rollout)
    assert steps.tolist() == [200]
    # The same episode in plain Gymnasium: the factory's seeding reset, then the rollout's reset.
    task = gymnasium.make("Pendulum-v1")
    task.reset(seed=0)
    task.reset()
    total = sum(task.step(a.numpy())[1] for a in rollout["action"][0])
    assert ours.item() == pytest.approx(total, rel=1e-4)
    assert -16.2736044 * 200 <= total <= 0


def test_env_factory_errors():
    with pytest.raises(ValueError, match="reward range"):
        gym_pomdp.make_gym_pomdp_env(1, "MountainCarContinuous-v0", hide=[1])
    with pytest.raises(ValueError, match="one seed per task"):
        gym_pomdp.make_gym_pomdp_env(2, seeds=[0])
    with pytest.raises(ValueError, match="time limit"):
        gym_pomdp.make_gym_pomdp_env(1, max_steps=300)
    with pytest.raises(ValueError, match="one bounded action"):
        gym_pomdp.make_gym_pomdp_env(1, "CartPole-v1", hide=[1, 3], reward_range=(0.0, 1.0))


def test_recipe_smoke(tmp_path):
    argv = ["--seeds", "0-1", "--max-trials", "3", "--set", "epochs=1", "train_trials=2", "--eval-starts", "2",
            "--last", "2", "--out", str(tmp_path)]
    assert gym_pomdp.main(argv) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["env_id"] == "Pendulum-v1" and metrics["hidden"] == [2]
    assert metrics["env_steps_per_learner"] == 3 * 200 and metrics["env_steps_all_learners"] == 2 * 3 * 200
    assert metrics["config"]["epochs"] == 1 and metrics["config"]["max_steps"] == 200
    assert sorted(metrics["learners"]) == ["seed0", "seed1"]
    low = gym_pomdp.REWARD_RANGES["Pendulum-v1"][0] * 200
    for seed in metrics["learners"].values():
        assert len(seed["returns"]) == 3 and all(low <= r <= 0 for r in seed["returns"])
        assert seed["env_steps"] == 3 * 200
        assert seed["last_mean"] == pytest.approx(sum(seed["returns"][-2:]) / 2)
        assert len(seed["eval_returns"]) == 2 and all(low <= r <= 0 for r in seed["eval_returns"])
    assert math.isfinite(metrics["over_seeds"]["last_mean"]) and math.isfinite(metrics["over_seeds"]["eval_mean"])
    assert len(metrics["constant_action"]["eval_returns"]) == 2
    assert metrics["anchor"]["return_mean"] == pytest.approx(-217.933)
    summary = (tmp_path / "summary.md").read_text()
    assert "| seed0 |" in summary and "RecurrentPPO" in summary
    assert len(list((tmp_path / "logs").rglob("*.csv"))) >= 2


def test_recipe_cli_errors(tmp_path, capsys):
    for argv, message in [(["--set", "no_such_field=1"], "unknown LearnerConfig fields"),
                          (["--set", "epochs=ten"], "epochs must be an int"), (["--set", "epochs=1", "epochs=2"], "twice"),
                          (["--set", "trials_per_update=4"], "trials_per_update=4"),
                          (["--env-id", "NoSuchTask-v0"], "--env-id: env_id 'NoSuchTask-v0'"),
                          (["--seeds", "-1"], "--seeds"), (["--max-steps", "300"], "time limit")]:
        with pytest.raises(SystemExit) as exit_info:
            gym_pomdp.main([*argv, "--out", str(tmp_path / "never")])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert message in err[-1] and not any("Traceback" in line for line in err), (argv, err)
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("hide, message", [
    ("99", "index 99 is out of range for Pendulum-v1's observation of size 3"),
    ("-4", "index -4 is out of range for Pendulum-v1's observation of size 3"),
    ("0,1,2", "hides every entry of Pendulum-v1's observation of size 3"),
])
def test_a_bad_hide_is_an_argparse_error_before_anything_is_built(tmp_path, capsys, monkeypatch, hide, message):
    """5. --hide 99 or 0,1,2: an IndexError / ValueError traceback from the learners' envs."""
    monkeypatch.setattr(gym_pomdp, "BatchedLearners", lambda *a, **k: pytest.fail("learners built"))
    with pytest.raises(SystemExit) as exit_info:
        gym_pomdp.main(["--hide", hide, "--out", str(tmp_path / "never")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert f"--hide {hide}: hide" in err[-1] and message in err[-1] and not any("Traceback" in e for e in err)
    assert not (tmp_path / "never").exists()


def test_check_hide_names_the_index_and_the_size():
    from ctrnn_torchrl.envs import check_hide

    assert check_hide("CartPole-v1", [3, 1, -1]) == [3, 1]  # non-negative, each once
    with pytest.raises(ValueError, match=r"hide index 4 is out of range for CartPole-v1's observation of size 4"):
        check_hide("CartPole-v1", [1, 4])
    with pytest.raises(ValueError, match="not a registered Gymnasium id"):
        check_hide("NoSuchTask-v0", [0])
    # an observation that is not a box is seen one-hot and flattened: FrozenLake's Discrete(16) has 16 entries
    assert check_hide("FrozenLake-v1", [15]) == [15]
    with pytest.raises(ValueError, match="out of range for FrozenLake-v1's observation of size 16"):
        check_hide("FrozenLake-v1", [16])
