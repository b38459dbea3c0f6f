"""The sb3 peer (benchmarks/peers.py): the same starts as the recipe's evaluation, and the fields the report reads."""
import json

import pytest
import torch

from ctrnn_torchrl.analysis.agents import load_runs
from ctrnn_torchrl.analysis.evaluation import evaluate_policy
from ctrnn_torchrl.envs.pomdp import make_task_env
from ctrnn_torchrl.recipes import ppo_pomdp as ppo
from tests.helpers import benchmark

peers = benchmark("peers")


@pytest.mark.parametrize("task", ["Pendulum-v1", "CartPole-v1", "MountainCarContinuous-v0"])
def test_the_peer_and_the_recipe_evaluate_from_identical_starts(task):
    hide = peers.HIDDEN[task]
    # the recipe's evaluation, through a policy that records what it observes first
    zero = make_task_env(task, 3, hide=hide).action_spec.zero()
    seen = []

    def policy(td):
        seen.append(td["observation"].clone())
        return td.set("action", zero.clone())

    evaluate_policy(task, policy, hide=hide, episodes=3)
    recipe = seen[0]
    peer = torch.stack([torch.as_tensor(peers.make_eval_env(task, hide, j)[1]) for j in range(3)]).to(recipe.dtype)
    assert peer.shape == recipe.shape == (3, {"Pendulum-v1": 2, "CartPole-v1": 2, "MountainCarContinuous-v0": 1}[task])
    torch.testing.assert_close(peer, recipe, rtol=0, atol=0)
    assert not torch.equal(recipe[0], recipe[1])  # the episodes start apart


def test_without_sb3_the_peer_says_how_to_install_it(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(__import__("sys").modules, "sb3_contrib", None)
    assert peers.main(["--out", str(tmp_path / "p")]) == 0
    assert capsys.readouterr().err.strip() == peers.HINT
    assert not (tmp_path / "p").exists()


def test_the_peer_writes_the_fields_the_report_reads_beside_the_recipe(tmp_path):
    pytest.importorskip("sb3_contrib")
    # one rl-zoo batch of CartPole (8 envs x 32 steps, 20 epochs), evaluated on 2 episodes
    assert peers.main(["--env-id", "CartPole-v1", "--seeds", "0", "--frames", "256", "--evals", "1",
                       "--eval-episodes", "2", "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / peers.CORE / "seed0" / "metrics.json").read_text())
    assert m["core"] == peers.CORE and m["task"] == "CartPole-v1" and m["hidden"] == [1, 3] and m["frames"] == 256
    assert m["final_eval_return"] == m["evals"][-1]["return_mean"] and m["final_eval_episodes"] == 2
    assert len(m["evals"][-1]["returns"]) == 2  # each episode's, as the recipe's
    assert 1 <= m["final_eval_return"] <= 500 and m["steps_per_s"] > 0 and m["core_parameters"] > 0
    assert ppo.main(["--env-id", "CartPole-v1", "--core", "gru", "--num-envs", "2", "--steps", "64", "--batch-size", "64",
                     "--seq-len", "32", "--frames", "128", "--epochs", "1", "--evals", "1", "--eval-episodes", "2",
                     "--hidden", "8", "--head", "8", "--out", str(tmp_path)]) == 0
    assert list(load_runs(tmp_path)) == [peers.CORE, "gru"]
    summary = (tmp_path / "summary.md").read_text()
    assert f"| {peers.CORE} | 1 |" in summary and "| gru | 1 |" in summary


def test_bad_flags_exit_2():
    for argv in (["--env-id", "Acrobot-v1"], ["--env-id", "NoSuch-v0"], ["--seeds", "1,1"], ["--frames", "0"]):
        with pytest.raises(SystemExit) as exc:
            peers.parse_args(argv)
        assert exc.value.code == 2


sac_peer = benchmark("sac_peer")


def test_the_sac_peer_writes_the_recipes_fields_and_is_scored_by_the_recipes_protocol(tmp_path):
    pytest.importorskip("stable_baselines3")
    # two trials (sb3 starts updating after 100 steps), an evaluation after each
    assert sac_peer.main(["--frames", "240", "--eval-every", "120", "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / sac_peer.CORE / "seed0" / "metrics.json").read_text())
    assert m["core"] == sac_peer.CORE and m["task"] == "swingup" and m["frames"] == 240 and m["full_observation"]
    assert [e["frames"] for e in m["evals"]] == [120, 240] and m["final_eval_return"] == m["evals"][-1]["return_mean"]
    assert [c["frames"] for c in m["balance_checks"]] == [120, 240] and isinstance(m["robust_balance"], bool)
    assert m["steps_per_s"] > 0 and m["settings"]["radians"] is True
    assert f"| {sac_peer.CORE} | 1 |" in (tmp_path / "summary.md").read_text()
    # the recipe's evaluation of an sb3 model is sb3's own deterministic rollout in the Gymnasium twin of the env
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", sac_peer.gym_swingup(True, True), seed=1, device="cpu", learning_starts=10**9)
    env = sac_peer.gym_swingup(True, True)
    obs, _ = env.reset()
    total, done = 0.0, False
    while not done:
        obs, reward, terminated, truncated, _ = env.step(model.predict(obs, deterministic=True)[0])
        total, done = total + reward, terminated or truncated
    ev = evaluate_policy("swingup", sac_peer.as_policy(model), episodes=2, full_observation=True, radians=True)
    assert ev["returns"] == pytest.approx([total, total], abs=1e-5) and ev["lengths"] == [120, 120]
