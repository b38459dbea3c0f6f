"""Batched learners: learner k of a batch is the single learner of the same seed; runs resume after SIGKILL."""
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from ctrnn_torchrl.analysis.report import LearnerRecord, write_summary
from ctrnn_torchrl.envs import make_swingup_env
from ctrnn_torchrl.learners import BatchedLearners, LearnerConfig

ROOT = Path(__file__).resolve().parents[1]
SMALL = LearnerConfig(epochs=3, train_trials=4, sigma_decay_trials=5)


def _returns(learners, trials):
    return torch.stack([learners.update()["returns"] for _ in range(trials)], -1)


@pytest.mark.usefixtures("paths")  # and on the torch paths
def test_learner_k_of_a_batch_equals_a_single_run():
    settings = [{"phi": 20.0}, {"phi": 80.0, "sigma_start": 0.3, "tau": [5, 1, 1, 5, 5, 5], "train_trials": 2,
                                   "sigma_decay_trials": 3},
                {"phi": 50.0}]
    batched = _returns(BatchedLearners([0, 1, 2], SMALL, settings), 10)
    single = _returns(BatchedLearners([1], SMALL, settings[1:2]), 10)
    torch.testing.assert_close(batched[1], single[0], atol=1e-4, rtol=0)
    # the learners really are different: other seeds and settings give other returns
    assert (batched[0] - batched[1]).abs().max() > 1e-2


def test_learning_changes_the_policy_and_the_database_fills():
    learners = BatchedLearners([3], SMALL)
    first = learners.params.clone()
    result = None
    for _ in range(4):
        result = learners.update()
    assert len(learners.buffers[0]) >= 1
    assert (learners.params["w_out"] - first["w_out"]).abs().max() > 1e-3
    assert result["rollout"].shape == (1, 120)
    assert learners.buffers[0].trials_offered == 4
    assert BatchedLearners.run_trial is BatchedLearners.update  # the earlier name stays


def test_learning_rate_decays_to_lr_end_then_stays():
    learners = BatchedLearners([0], SMALL.replace(lr=0.01, lr_end=0.002, lr_decay_trials=4))
    lrs = []
    for _ in range(6):
        learners.update()
        lrs.append(learners.optimizer.param_groups[0]["lr"])
    assert lrs == pytest.approx([0.008, 0.006, 0.004, 0.002, 0.002, 0.002])
    constant = BatchedLearners([0], SMALL)
    constant.update()
    assert constant.optimizer.param_groups[0]["lr"] == pytest.approx(SMALL.lr)


def test_policy_of_one_learner_replays_its_noise_free_trial():
    learners = BatchedLearners([0, 1], SMALL)
    for _ in range(3):
        learners.update()
    expected = learners.evaluate()[1].get(("next", "reward"))
    policy = learners.policy_of(1)
    env = make_swingup_env()
    env.append_transform(policy[0].make_tensordict_primer())
    rollout = env.rollout(120, policy, break_when_any_done=False)
    torch.testing.assert_close(rollout.get(("next", "reward")), expected, atol=1e-4, rtol=0)
    learners.update()  # a copy: further training leaves it alone
    torch.testing.assert_close(env.rollout(120, policy, break_when_any_done=False).get(("next", "reward")), expected,
                               atol=1e-4, rtol=0)
    with pytest.raises(IndexError, match="learner index 2"):
        learners.policy_of(2)


@pytest.mark.usefixtures("paths")  # and on the torch paths
def test_trials_per_update_runs_k_trials_per_learner_then_trains_once():
    learners = BatchedLearners([0, 1], SMALL.replace(trials_per_update=3, lr_end=0.004, lr_decay_trials=6))
    first = learners.params.clone()
    result = learners.update()
    assert learners.trial == 3
    assert result["returns"].shape == result["stored"].shape == result["holds"].shape == (2, 3)
    assert result["rollout"].shape == (2, 3, 120)
    actions = result["rollout"].get("action")
    assert (actions[:, 0] - actions[:, 1]).abs().max() > 1e-3  # independent noise
    for k, buf in enumerate(learners.buffers):
        assert buf.trials_offered == 3
        assert len(buf) == int(result["stored"][k].sum()) >= 1
    assert (learners.params["w_out"] - first["w_out"]).abs().max() > 1e-3
    # the schedules count trials: 3 of the 6 from lr 0.01 to 0.004
    assert learners.optimizer.param_groups[0]["lr"] == pytest.approx(0.007)
    # the same network in all K: noise-free, they are one trial
    noise_free = learners.collect(0.0).get(("next", "reward"))
    torch.testing.assert_close(noise_free[:, 1], noise_free[:, 0])
    assert learners.evaluate().shape == (2, 120)
    record = LearnerRecord("seed1", 1, learners.configs[1])
    holds = torch.zeros(2, 3, dtype=torch.bool)
    holds[1, 2] = True  # as if learner 1's third trial had held
    record.record(0, {**result, "holds": holds}, 1, 12.5, collect_s=0.1, train_s=0.1)
    assert record.returns == pytest.approx(result["returns"][1].tolist())
    assert record.stored == result["stored"][1].tolist()
    assert (record.success_trial_total, record.success_wall_s) == (3, 12.5)
    assert record.success_trial == sum(record.stored)


def test_tau_feedback_sets_the_value_and_action_units_alone():
    config = LearnerConfig(tau=5.0, tau_feedback=1.0)
    assert config.unit_tau(1) == [5.0, 1.0, 1.0, 5.0, 5.0, 5.0]
    assert config.unit_tau(2) == [5.0, 5.0, 1.0, 1.0, 5.0, 5.0, 5.0]
    assert LearnerConfig(tau=[5, 1, 1, 5, 5, 5], tau_feedback=None).unit_tau(1) == [5, 1, 1, 5, 5, 5]
    learners = BatchedLearners([0], SMALL.replace(tau_feedback=1.0))
    torch.testing.assert_close(learners.params["log_tau"][0].exp(), torch.tensor([5.0, 1.0, 1.0, 5.0, 5.0, 5.0]))


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="only"):
        BatchedLearners([0], SMALL, [{"lr": 0.1}])
    with pytest.raises(ValueError, match="one override"):
        BatchedLearners([0, 1], SMALL, [{}])
    with pytest.raises(ValueError, match="threshold_ratio"):
        LearnerConfig(threshold_ratio=1.5)
    with pytest.raises(ValueError, match="tau_feedback"):
        LearnerConfig(tau=[5.0] * 6, tau_feedback=1.0)
    with pytest.raises(ValueError, match="lr_end"):
        LearnerConfig(lr=0.01, lr_end=0.1)
    with pytest.raises(ValueError, match="unknown"):
        SMALL.replace(nonsense=1)


def test_summary_has_a_row_per_setting_of_a_sweep(tmp_path):
    seeds, settings = [0, 1], [{"phi": 20.0}, {"phi": 80.0}]
    learners = BatchedLearners(seeds * 2, SMALL, [o for o in settings for _ in seeds])
    records = [LearnerRecord(f"seed{s}_phi{o['phi']}", s, c) for s, o, c in
               zip(seeds * 2, [o for o in settings for _ in seeds], learners.configs)]
    for trial in range(2):
        result = learners.update()
        evaluation = learners.evaluate()
        for k, rec in enumerate(records):
            rec.record(trial, result, k, 1.0, collect_s=0.1, train_s=0.1)
            rec.record_eval(trial + 1, evaluation[k], learners.params[k], 1.0)
    records[1].learned_balance_trial, records[1].learned_balance_wall_s = 2, 1.5  # as if seed 1 at phi 20 had balanced
    records[1].success_trial, records[1].success_trial_total = 2, 2  # and held
    text = write_summary(records, tmp_path / "summary.md")
    assert "| phi20.0 | 2 | 1/2 | 2 (2) | 2 (2) | 0/2 | - | 1/2 |" in text
    assert "| phi80.0 | 2 | 0/2 | - (-) | - (-) | 0/2 | - | 0/2 |" in text
    assert "Learned balance: 1 of 4 learners" in text
    assert (tmp_path / "summary.md").read_text() == text


def test_config_is_frozen_and_checks_every_field():
    import dataclasses

    from ctrnn_torchrl.learners import PRESETS

    with pytest.raises(dataclasses.FrozenInstanceError):
        PRESETS["default"].phi = 20.0
    with pytest.raises(TypeError):
        PRESETS["default"] = LearnerConfig()  # the presets are read-only
    assert PRESETS["default"].replace(phi=20.0).phi == 20.0 and PRESETS["default"].phi == 50.0
    assert dataclasses.replace(SMALL, epochs=4).epochs == 4
    for bad, match in [({"epochs": 2.5}, "epochs must be an int >= 1"), ({"phi": float("inf")}, "phi must be a finite"),
                       ({"sigma_end": float("nan")}, "sigma_end"), ({"sigma_start": -1.0}, "sigma_start"),
                       ({"train_on": "worst"}, "train_on must be one of"), ({"learn_tau": 1}, "learn_tau must be True"),
                       ({"tau": [5.0, -1.0]}, "tau must be"), ({"threshold_window": 0}, "threshold_window"),
                       ({"train_on": "best_recent"}, "train_on must be one of")]:
        with pytest.raises(ValueError, match=match):
            LearnerConfig(**bad)
        with pytest.raises(ValueError, match=match):
            SMALL.replace(**bad)  # a changed copy is checked too


def test_learner_k_of_a_batch_computes_bit_for_bit_what_it_computes_alone():
    """Batch invariance: native rollouts and BPTT compute each learner alone (torch.equal, not allclose)."""
    config = LearnerConfig(epochs=3, train_trials=4, trials_per_update=3, sigma_decay_trials=9, lr_end=0.004,
                           lr_decay_trials=12)
    settings = [{"phi": 20.0}, {"phi": 80.0, "sigma_start": 0.3, "tau": [5, 1, 1, 5, 5, 5], "train_trials": 2},
                {"phi": 50.0, "tau_value": 5.0, "sigma_end": 0.01}]
    batched = BatchedLearners([0, 1, 2], config, settings)
    alone = BatchedLearners([1], config, settings[1:2])
    assert batched.native and alone.native
    for _ in range(6):
        a, b = batched.update(), alone.update()
        assert torch.equal(a["returns"][1], b["returns"][0])
        assert torch.equal(a["rollout"][1].get("action"), b["rollout"][0].get("action"))
    for key, value in batched.params.items(True, True):
        assert torch.equal(value[1], alone.params.get(key)[0]), key
    assert torch.equal(batched.evaluate()[1].get("action"), alone.evaluate()[0].get("action"))


def test_the_balance_test_needs_an_env_with_the_true_angle():
    from ctrnn_torchrl.envs import make_gym_env

    def factory(batch):
        return make_gym_env("Pendulum-v1", batch, hide=[2], seeds=0)

    with pytest.raises(ValueError, match=r"keep_balance.*\('truth', 'theta'\)"):
        BatchedLearners([0], LearnerConfig(max_steps=200, keep_balance=True), env_factory=factory)
    BatchedLearners([0], LearnerConfig(max_steps=200), env_factory=factory)  # without them it runs


def _trained(config, seeds, updates=2):
    learners = BatchedLearners(seeds, config)
    for _ in range(updates):
        learners.update()
    return learners


def test_exploit_copies_the_best_learners_state_all_but_its_noise_stream():
    config = SMALL.replace(population_size=4, exploit_fraction=0.25, trials_per_update=2)
    settings = [{"phi": 20.0}, {"phi": 30.0, "train_trials": 2}, {"phi": 80.0, "sigma_start": 0.3}, {"phi": 40.0}]
    learners = BatchedLearners([0, 1, 2, 3], config, settings)
    for _ in range(2):
        learners.update()
    before = learners.params.clone()
    adam = {id(p): {k: v.clone() for k, v in s.items()} for p, s in learners.optimizer.state.items()}
    noise = [g.get_state() for g in learners.generators]
    # hand-made scores: learner 2 is the best, learner 1 the worst, none at the level left alone
    score, level = torch.tensor([5.0, 1.0, 9.0, 3.0], dtype=torch.float64), torch.zeros(4, dtype=torch.int64)
    events = learners._exploit(score, level, done=1)
    assert [(target, source) for _, target, source in events] == [(1, 2)] and learners.exploits == events
    for key, value in learners.params.items(True, True):
        assert torch.equal(value[1], before.get(key)[2]), key  # the worst now holds the best's weights
        for k in (0, 2, 3):
            assert torch.equal(value[k], before.get(key)[k]), key  # the others are untouched
    for p, s in learners.optimizer.state.items():
        for name, v in s.items():
            if v.dim():
                assert torch.equal(v[1], adam[id(p)][name][2]) and torch.equal(v[0], adam[id(p)][name][0])
    assert torch.equal(learners.buffers[1].all_trials()["total_reward"], learners.buffers[2].all_trials()["total_reward"])
    assert learners.buffers[1].best_total == learners.buffers[2].best_total
    # its per-learner settings are the source's (in the loss too), the others' their own
    assert learners.schedules.phi.tolist() == [20.0, 80.0, 80.0, 40.0] and learners.loss.phi.flatten()[1] == 80.0
    assert learners.configs[1] == learners.configs[2] and learners.configs[1].train_trials == 4  # not 2
    for name in ("tau_value", "sigma_start", "sigma_end", "sigma_decay_trials"):
        assert torch.equal(getattr(learners.schedules, name)[1], getattr(learners.schedules, name)[2])
    # its own noise stream: the copy explores on its own
    assert all(torch.equal(g.get_state(), s) for g, s in zip(learners.generators, noise))
    # a learner at the level left alone is not replaced, nor one no worse than the best
    assert learners._exploit(score, torch.ones(4, dtype=torch.int64), done=1) == []
    assert learners._exploit(torch.ones(4, dtype=torch.float64), level, done=1) == []


def test_a_population_computes_bit_for_bit_what_it_computes_alone():
    """Populations of a batch are independent: learners 2-3 of a batch of two populations are the population alone."""
    config = SMALL.replace(population_size=2, exploit_every=4, trials_per_update=2)
    batched, alone = BatchedLearners([0, 1, 2, 3], config), BatchedLearners([2, 3], config)
    copies = 0
    for _ in range(6):
        a, b = batched.update(), alone.update()
        assert torch.equal(a["returns"][2:], b["returns"])
        copies += len(b["exploits"])
        assert [(t, s) for _, t, s in a["exploits"] if t >= 2] == [(t + 2, s + 2) for _, t, s in b["exploits"]]
    assert copies >= 1
    for key, value in batched.params.items(True, True):
        assert torch.equal(value[2:], alone.params.get(key)), key
    torch.testing.assert_close(batched.schedules.phi[2:], alone.schedules.phi, rtol=0, atol=0)
    # a resumed population goes on as the uninterrupted one
    resumed = BatchedLearners([2, 3], config)
    resumed.load_state_dict(alone.state_dict())
    assert torch.equal(resumed.update()["returns"], alone.update()["returns"])
    # what is left over is the last population; a population of one is a learner alone
    assert BatchedLearners([0, 1, 2], config).populations == [[0, 1], [2]]
    single, plain = BatchedLearners([5], config), BatchedLearners([5], config.replace(population_size=1))
    for _ in range(3):
        assert torch.equal(single.update()["returns"], plain.update()["returns"])


def test_keep_robust_undoes_an_update_that_loses_the_20_s_balance():
    learners = _trained(SMALL.replace(keep_balance=True, keep_robust=True), [0, 1], updates=1)
    evaluation = learners.evaluate()
    yes = torch.tensor([True, True])
    learners._kept = None
    _, balanced, robust = learners._keep_balance(evaluation, yes, yes)  # both robust: kept at level 2
    kept = learners.params.clone()
    with torch.no_grad():
        learners.params["w_out"].add_(0.5)  # an update
    _, balanced, robust = learners._keep_balance(evaluation, yes, torch.tensor([False, True]))
    assert balanced.tolist() == [True, True] and robust.tolist() == [True, True]
    assert torch.equal(learners.params["w_out"][0], kept["w_out"][0])  # learner 0 lost its 20 s balance: undone
    assert not torch.equal(learners.params["w_out"][1], kept["w_out"][1])  # learner 1 kept its new network
    # keep_balance alone judges by the 6 s test: the same update is kept
    plain = _trained(SMALL.replace(keep_balance=True), [0], updates=1)
    plain._kept = None
    plain._keep_balance(evaluation[:1], yes[:1])
    with torch.no_grad():
        plain.params["w_out"].add_(0.5)
    after = plain.params["w_out"].clone()
    plain._keep_balance(evaluation[:1], yes[:1])
    assert torch.equal(plain.params["w_out"], after)
    # the update's results: the 6 s trial and whether the 20 s one is robust
    result = learners.update()
    assert result["evaluation"].shape == (2, 120) and result["robust"].shape == (2,)
    with pytest.raises(ValueError, match="keep_robust"):
        LearnerConfig(keep_robust=True)
