"""The POMDP suite's pieces: its tasks and transforms (through check_env_specs), the cue task's reward, the one-hot and
flattened observations, the CfC core, and the aggregation on a hand-made score table."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from ctrnn_torchrl.envs import make_task_env
from ctrnn_torchrl.envs.memory import CueMemoryEnv
from ctrnn_torchrl.envs.transforms import ObservationNoise
from tests.helpers import benchmark

torch.set_num_threads(1)


@pytest.mark.parametrize("task, kwargs, size", [
    ("cue10", {}, 1), ("cue50", {"action": "box"}, 1), ("cue10", {"full_observation": True}, 1),
    ("Acrobot-v1", {"hide": [4, 5]}, 4), ("LunarLanderContinuous-v3", {"hide": [2, 3, 5]}, 5),
    ("Pendulum-v1", {"hide": [2], "noise": 0.1}, 2), ("CartPole-v1", {"hide": [1, 3], "noise": 0.1}, 2),
    ("FrozenLake-v1", {}, 16), ("Blackjack-v1", {}, 45), ("swingup", {"noise": 0.05}, 1),
])
def test_every_task_passes_torchrls_spec_check(task, kwargs, size):
    if task.startswith("LunarLander"):
        pytest.importorskip("Box2D")
    env = make_task_env(task, 2, seed=0, **kwargs)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (2, size)
    assert env.observation_spec["observation"].dtype == torch.float32


def test_the_cue_task_pays_for_the_cue_said_at_the_end_only():
    env = CueMemoryEnv(3, batch_size=2, seed=5)
    td = env.reset()
    cue = td["observation"].squeeze(-1).clone()
    rewards = []
    for t in range(4):
        right = (cue > 0).long()
        action = torch.stack([right[0], 1 - right[1]]) if t == 3 else torch.zeros(2, dtype=torch.long)
        step = env.step(td.set("action", action))["next"]
        assert (step["observation"] == 0).all()  # the cue only at the first step
        rewards.append(step["reward"].squeeze(-1))
        td = step
    assert torch.equal(torch.stack(rewards), torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [1.0, -1.0]]))
    assert td["done"].all()
    seen = CueMemoryEnv(3, batch_size=2, seed=5, full_observation=True).rollout(4)["observation"].squeeze(-1)
    assert torch.equal(seen, cue.unsqueeze(-1).expand(2, 4))  # fully observed: the cue throughout
    box = CueMemoryEnv(3, batch_size=1, action="box", seed=5)
    td = box.reset()
    c = td["observation"].item()
    for t in range(4):
        td = box.step(td.set("action", torch.full((1, 1), 0.5 * c)))["next"]
    assert td["reward"].item() == pytest.approx(0.5)  # cue * action


def test_observations_that_are_not_boxes_are_one_hot_and_flattened():
    import gymnasium

    lake = make_task_env("FrozenLake-v1", 1, seed=3)
    obs = lake.reset()["observation"][0]
    start = gymnasium.make("FrozenLake-v1").reset(seed=3)[0]
    assert obs.sum() == 1 and int(obs.argmax()) == start  # the state, one-hot
    jack = make_task_env("Blackjack-v1", 1)
    flat = jack.reset(seed=[3])["observation"][0]
    hand = gymnasium.make("Blackjack-v1").reset(seed=3)[0]
    expected = torch.cat([torch.nn.functional.one_hot(torch.tensor(v), n).float() for v, n in zip(hand, (32, 11, 2))])
    assert torch.equal(flat, expected)  # each entry one-hot, concatenated (gymnasium's FlattenObservation)


def test_observation_noise_is_seeded_and_resumes_from_its_state():
    a, b = ObservationNoise(0.3, seed=1), ObservationNoise(0.3, seed=1)
    x = torch.zeros(4, 2)
    assert torch.equal(a._apply_transform(x), b._apply_transform(x))
    state = a.state_dict()
    first = a._apply_transform(x)
    b.load_state_dict(state)
    assert torch.equal(b._apply_transform(x), first)  # the same noise on from a saved state
    assert 0.1 < float(first.std()) < 0.6
    with pytest.raises(ValueError):
        ObservationNoise(-1.0)


def test_the_evaluation_of_a_noisy_task_sees_the_same_noise_each_time():
    from ctrnn_torchrl.analysis.evaluation import evaluate_policy

    seen = []

    def watch(td):  # a policy that keeps what it sees
        seen.append(td["observation"].clone())
        return td.set("action", torch.zeros(td.batch_size + (1,)))

    a = evaluate_policy("Pendulum-v1", watch, hide=[2], noise=0.2, episodes=2)
    noisy, seen[:] = list(seen), []
    b = evaluate_policy("Pendulum-v1", watch, hide=[2], noise=0.2, episodes=2)
    again, seen[:] = list(seen), []
    evaluate_policy("Pendulum-v1", watch, hide=[2], episodes=2)
    clean = list(seen)
    assert a == b and all(torch.equal(x, y) for x, y in zip(noisy, again))  # the same noise each time
    assert not torch.equal(noisy[0], clean[0])  # and noise it is: the evaluation sees what training saw
    assert 0.05 < float((noisy[5] - clean[5]).std()) < 0.5


def test_the_cfc_core_steps_as_it_runs_a_sequence():
    pytest.importorskip("ncps")
    from tensordict import TensorDict
    from torchrl.modules import set_recurrent_mode

    from ctrnn_torchrl.modules.cores import make_core

    core = make_core("cfc", 2, 6, prefix="actor", settings={"backbone_units": 8})
    x = torch.rand(3, 5, 2)
    init = torch.zeros(3, 5, 1, dtype=torch.bool)
    init[:, 0] = init[1, 3] = True  # a reset inside the second sequence
    seq = TensorDict({"observation": x, "actor_state": torch.zeros(3, 5, 6), "is_init": init}, [3, 5])
    with torch.no_grad(), set_recurrent_mode(True):
        whole = core(seq.clone())["actor_embed"]
    h = torch.zeros(3, 6)
    for t in range(5):
        step = TensorDict({"observation": x[:, t], "actor_state": h, "is_init": init[:, t]}, [3])
        with torch.no_grad():
            h = core(step)["actor_embed"]
        torch.testing.assert_close(h, whole[:, t])


def test_the_aggregate_of_a_hand_made_table():
    pytest.importorskip("rliable")
    from ctrnn_torchrl.analysis.aggregate import aggregate, iqm, normalise

    table = np.arange(8.0).reshape(4, 2)  # 4 seeds x 2 tasks: 0..7
    assert iqm(table) == pytest.approx(3.5)  # the middle half: 2, 3, 4, 5
    out = aggregate({"a": table, "flat": np.full((4, 2), 0.25)}, reps=300, seed=1)
    assert out["a"]["iqm"] == pytest.approx(3.5) and out["a"]["mean"] == pytest.approx(3.5)
    assert out["a"]["low"] < 3.5 < out["a"]["high"] and 1.5 <= out["a"]["low"] and out["a"]["high"] <= 5.5
    assert (out["flat"]["low"], out["flat"]["high"]) == (0.25, 0.25)  # no spread, no interval
    assert aggregate({"a": table}, reps=300, seed=1) == {"a": out["a"]}  # the same seed, the same interval
    assert normalise([5.0], random=0.0, reference=10.0).tolist() == [0.5]
    with pytest.raises(ValueError):
        normalise([1.0], random=2.0, reference=1.0)


def test_the_ctrnns_levers_are_core_settings():
    """A spread of time constants, context units, learnt tau, the gain: settings of the registry's ctrnn core (the
    paper's defaults stay CTRNNModule's own)."""
    from ctrnn_torchrl.modules.cores import make_core, parse_core_settings

    spread = make_core("ctrnn", 2, 8, prefix="a", settings={"tau_spread": [1.5, 12.0]})
    taus = spread.cell.tau.tolist()
    assert taus[0] == pytest.approx(1.5) and taus[-1] == pytest.approx(12.0) and taus == sorted(taus)
    context = make_core("ctrnn", 2, 8, prefix="a", settings={"context": 3})
    assert context.cell.context_size == 3 and context.make_tensordict_primer().primers["a_state"].shape == (11,)
    from tensordict import TensorDict

    step = TensorDict({"observation": torch.rand(4, 2), "a_state": torch.zeros(4, 11),
                       "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
    assert context(step)["a_embed"].shape == (4, 8)  # the features are the outputs; the context is state
    learnt = make_core("ctrnn", 2, 8, prefix="a", settings={"learn_tau": True, "tau": 3.0, "psi": 8.0})
    assert learnt.cell.learn_tau and float(learnt.cell.psi[0]) == 8.0
    for bad in (["tau_spread=[10,2]"], ["context=-1"], ["tau_spread=[0.5,4]"]):
        with pytest.raises(ValueError):
            parse_core_settings("ctrnn", bad, 8)


def test_a_random_policys_returns_are_the_same_in_every_process_and_leave_torchs_generator_alone():
    from ctrnn_torchrl.agents import Task

    task = Task("cue10")
    torch.manual_seed(123)
    first = task.random_returns(20)
    after = torch.rand(1)
    torch.manual_seed(7)  # another state of the caller's generator: the same returns
    assert task.random_returns(20) == first
    torch.manual_seed(123)
    task.random_returns(20)
    assert torch.equal(torch.rand(1), after)
    assert len(set(first)) == 2  # right and wrong answers both drawn: the actions are random


def test_the_suite_runs_its_cells_as_processes_at_once_and_one_suite_a_folder(tmp_path, capsys):
    """Two cells at once, their records merged; a changed setting refused by the cells; a second suite refused."""
    pytest.importorskip("rliable")
    from ctrnn_torchrl.lifecycle import FolderLock

    pomdp_suite = benchmark("pomdp_suite")
    tiny = ["--num-envs", "2", "--steps", "100", "--batch-size", "100", "--seq-len", "50", "--epochs", "1",
            "--evals", "1", "--eval-episodes", "2", "--head", "8"]
    argv = ["--tasks", "cue10", "--cores", "ctrnn", "mlp", "--seeds", "0", "--frames", "200", "--units", "4",
            "--reps", "20", "--jobs", "2", "--out", str(tmp_path)]
    assert pomdp_suite.main([*argv, "--extra", *tiny]) == 0
    record = json.loads((tmp_path / "suite.json").read_text())
    assert sorted(record["runs"]) == ["cue10/ctrnn/0", "cue10/mlp/0", "cue10/reference/0"]
    assert all(r["frames"] == 200 for r in record["runs"].values())
    out = capsys.readouterr().out
    assert "[cue10/ctrnn]" in out and "| cue10 |" in (tmp_path / "suite.md").read_text()
    # the same suite with another setting: the cells refuse to mix it into their runs
    assert pomdp_suite.main([*argv, "--extra", *tiny[:-1], "16"]) == 2
    with FolderLock(tmp_path, "suite.lock"):
        assert pomdp_suite.main([*argv, "--extra", *tiny]) == 2
    assert "in use by another process" in capsys.readouterr().err


def test_the_suite_without_rliable_stops_before_any_cell_runs(tmp_path, monkeypatch, capsys):
    """The report's aggregation needs the extra: said at once, exit 2, nothing run or written."""
    import sys

    pomdp_suite = benchmark("pomdp_suite")
    monkeypatch.setitem(sys.modules, "rliable", None)  # import rliable now raises ImportError
    out = tmp_path / "suite"
    tiny = ["--num-envs", "2", "--steps", "100", "--batch-size", "100", "--seq-len", "50", "--epochs", "1",
            "--evals", "1", "--eval-episodes", "2", "--head", "8"]
    assert pomdp_suite.main(["--tasks", "cue10", "--cores", "mlp", "--seeds", "0", "--frames", "200",
                             "--out", str(out), "--extra", *tiny]) == 2
    assert 'pip install "ctrnn-torchrl[suite]"' in capsys.readouterr().err
    assert not out.exists()


def test_quick_fills_in_what_is_not_given_and_a_given_flag_wins():
    """``--quick``: its tasks, seeds, frames, the four built-in cores and two cells at once; any flag given wins."""
    pomdp_suite = benchmark("pomdp_suite")
    quick = pomdp_suite.parse_args(["--quick"])
    assert (quick.tasks, quick.seeds, quick.frames) == (["cartpole", "pendulum-noisy", "cue10"], "0-1", 30_000)
    assert quick.cores == ["ctrnn", "gru", "lstm", "mlp"] and quick.jobs == min(2, os.cpu_count() or 1)
    mine = pomdp_suite.parse_args(["--quick", "--cores", "ctrnn", "--frames", "1000", "--jobs", "1"])
    assert (mine.cores, mine.frames, mine.jobs, mine.tasks) == (["ctrnn"], 1000, 1, quick.tasks)
    full = pomdp_suite.parse_args([])
    assert (full.tasks, full.seeds, full.frames, full.jobs) == (list(pomdp_suite.TASKS), "0-4", 100_000, 1)
    with pytest.raises(SystemExit):
        pomdp_suite.parse_args(["--jobs", "0"])


def test_the_report_says_what_it_leaves_out_and_times_every_task(tmp_path):
    """A task unscored (its reference at the random policy's level) and one a core lacks are said, not dropped
    silently: the aggregate over the tasks every core has; the time per step of every task run."""
    pytest.importorskip("rliable")
    pomdp_suite = benchmark("pomdp_suite")
    runs = {}
    for task, cores, value in (("a", ("reference", "ctrnn", "gru"), 1.0), ("b", ("reference", "ctrnn"), 1.0),
                               ("c", ("reference", "ctrnn", "gru"), -1.0)):
        for core in cores:
            for seed in range(2):
                runs[f"{task}/{core}/{seed}"] = {"task": task, "core": core, "seed": seed, "return": value,
                                                 "s_per_1k_steps": 2.0 if core == "gru" else 1.0}
    record = {"random": {"a": 0.0, "b": 0.0, "c": 0.0}, "runs": runs}
    text = pomdp_suite.report(tmp_path, record, ["a", "b", "c"], ["ctrnn", "gru"], reps=20)
    assert "Not scored (the reference at or below the random policy: no scale): c (reference -1, random 0)" in text
    assert "Left out of the aggregate (a core without runs there): b (gru)." in text
    assert "Over 1 tasks x 2 seeds" in text
    assert "| a | 1.00 (1.00-1.00) | 1.00 (1.00-1.00) |" in text and "| b | 1.00 (1.00-1.00) | - |" in text
    speed = text.split("Seconds per 1k steps")[1]
    assert "| a | 1.00 | 2.00 |" in speed and "| b | 1.00 | - |" in speed and "| c | 1.00 | 2.00 |" in speed
