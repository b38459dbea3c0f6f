"""The trial database (Sec. 2.4) and the failure penalty (Sec. 3): hand-computed cases."""
import math
import time

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from ctrnn_torchrl.data import ConsolidationReplayBuffer, RewardThresholdWriter, apply_failure_penalty

T, F = True, False


def trial(*rewards):
    """One trial [T] with the given per-step rewards and an observation 1, 2, ..."""
    steps = len(rewards)
    return TensorDict(
        {
            "observation": torch.arange(1.0, steps + 1).unsqueeze(-1),
            ("next", "reward"): torch.tensor(rewards).unsqueeze(-1),
        },
        [steps],
    )


def offer(rb, totals):
    """Offers one 2-step trial per total, one at a time; returns the decisions."""
    decisions = []
    for total in totals:
        rb.extend(trial(total / 2, total / 2))
        decisions.append(bool(rb.last_stored))
    return decisions


def stored_index(rb):
    return rb.all_trials()["trial_index"][:, 0].tolist()


# ------------------------------------------------------------------ the rule
def test_paper_rule_first_stored_then_80_percent_of_best():
    rb = ConsolidationReplayBuffer(capacity=20, max_steps=4)
    assert rb.threshold == -math.inf
    # best 2 -> bar 1.6; best 10 -> bar 8
    assert offer(rb, [2.0, 1.0, 1.7, 10.0, 7.0, 8.5, 9.0]) == [T, F, T, T, F, T, T]
    assert len(rb) == 5 and rb.write_count == 5 and rb.trials_offered == 7
    assert rb.best_total == 10.0 and rb.threshold == pytest.approx(8.0)
    assert stored_index(rb) == [0, 2, 3, 5, 6]
    assert rb.all_trials()["total_reward"][:, 0, 0].tolist() == pytest.approx([2.0, 1.7, 10.0, 8.5, 9.0])


def test_bar_is_strict_and_ratio_one_stores_only_records():
    rb = ConsolidationReplayBuffer(capacity=20, max_steps=4)
    assert offer(rb, [10.0, 8.0, 8.5]) == [T, F, T]
    rb = ConsolidationReplayBuffer(capacity=20, ratio=1.0, max_steps=4)
    assert offer(rb, [5.0, 5.0, 4.0, 6.0]) == [T, F, F, T]


def test_window_rejected_trial_sets_the_bar():
    # window 2: 7.9 is rejected (bar 8 from 10) but, once 10 has left the
    # window, it is the best of the last two and rejects 6.0 (bar 6.32).
    rb = ConsolidationReplayBuffer(capacity=20, window=2, max_steps=4)
    assert offer(rb, [10.0, 1.0, 7.9, 6.0]) == [T, F, F, F]
    assert rb.threshold == pytest.approx(0.8 * 7.9)
    assert rb.best_total == 10.0  # all-time, for the record
    # 5.0 against 7.9 (bar 6.32) rejected; then the bar follows the window
    # down: 4.9 against 6.0 (bar 4.8), 4.7 against 5.0 (bar 4.0)
    assert offer(rb, [5.0, 4.9, 4.7]) == [F, T, T]


def test_window_lets_the_database_grow_where_the_paper_rule_stalls():
    totals = [10.0, 5.0, 5.0, 5.0, 4.5]
    assert offer(ConsolidationReplayBuffer(capacity=20, max_steps=4), totals) == [T, F, F, F, F]
    # window 1: 5 vs 10 rejected, 5 vs 5 -> bar 4 stored, 4.5 vs 5 stored
    assert offer(ConsolidationReplayBuffer(capacity=20, window=1, max_steps=4), totals) == [T, F, T, T, T]


def test_negative_totals():
    # best b < 0: stored iff total > b - 0.2 |b| = 1.2 b; best -2 -> bar -2.4
    rb = ConsolidationReplayBuffer(capacity=20, max_steps=4)
    assert offer(rb, [-2.0]) == [T]
    assert rb.threshold == pytest.approx(-2.4)
    assert offer(rb, [-2.5, -2.3, -1.0, 0.5, 0.3]) == [F, T, T, T, F]
    assert rb.threshold == pytest.approx(0.4)


@pytest.mark.parametrize("window", [None, 3])
def test_batch_decides_in_order_like_single_trials(window):
    totals = torch.randn(40, generator=torch.Generator().manual_seed(0)) * 3 + 1
    one_by_one = ConsolidationReplayBuffer(capacity=50, window=window, max_steps=2)
    expected = offer(one_by_one, totals.tolist())
    batched = ConsolidationReplayBuffer(capacity=50, window=window, max_steps=2)
    decisions = []
    for chunk in totals.split([1, 5, 7, 27]):
        reward = torch.stack([chunk / 2, chunk / 2], -1).unsqueeze(-1)
        batched.extend(TensorDict({("next", "reward"): reward}, [len(chunk), 2]))
        decisions += batched.last_stored.tolist()
    assert decisions == expected and F in expected and expected.count(T) > 1
    assert stored_index(batched) == stored_index(one_by_one)
    assert batched.best_total == one_by_one.best_total and batched.threshold == one_by_one.threshold


# ------------------------------------------------------- padding and masks
def test_single_trial_is_padded_with_mask_and_keys():
    rb = ConsolidationReplayBuffer(capacity=5, max_steps=5)
    index = rb.extend(trial(0.5, 1.0, 2.0))
    assert index.shape == () and index.item() == 0
    assert rb.last_stored.shape == () and bool(rb.last_stored)
    stored = rb[:]
    assert stored.batch_size == (1, 5)
    assert stored["mask"].tolist() == [[T, T, T, F, F]]
    assert stored["next", "reward"][0, :, 0].tolist() == [0.5, 1.0, 2.0, 0.0, 0.0]
    assert stored["observation"][0, :, 0].tolist() == [1.0, 2.0, 3.0, 0.0, 0.0]
    assert stored["total_reward"].shape == (1, 5, 1)
    assert stored["total_reward"].flatten().tolist() == [3.5] * 5
    assert stored["trial_index"].tolist() == [[0] * 5]


def test_batch_extend_with_mask():
    # trial 1 ended after 2 steps and trial 2 after 3: the 100s are padding
    reward = torch.tensor(
        [[1.0, 1.0, 1.0, 2.0], [0.5, 0.5, 100.0, 100.0], [1.5, 1.5, 1.5, 100.0]]
    ).unsqueeze(-1)
    mask = torch.tensor([[T, T, T, T], [T, T, F, F], [T, T, T, F]])
    trials = TensorDict({("next", "reward"): reward, "mask": mask}, [3, 4])
    rb = ConsolidationReplayBuffer(capacity=5, max_steps=6)
    # totals 5, 1, 4.5: 1 against 5 (bar 4) rejected, 4.5 against 5 stored
    assert rb.extend(trials).tolist() == [0, -1, 1]
    assert rb.last_stored.tolist() == [T, F, T]
    assert len(rb) == 2 and rb.best_total == 5.0
    stored = rb.all_trials()
    assert stored.batch_size == (2, 6)
    assert stored["total_reward"][:, 0, 0].tolist() == [5.0, 4.5]
    assert stored["trial_index"][:, 0].tolist() == [0, 2]
    assert stored["mask"].tolist() == [[T, T, T, T, F, F], [T, T, T, F, F, F]]
    assert stored["next", "reward"][1, 4:, 0].tolist() == [0.0, 0.0]
    assert rb.sample(4).batch_size == (4, 6)


def test_writer_works_in_a_plain_tensordict_replay_buffer():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), writer=RewardThresholdWriter(0.5, max_steps=3))
    assert [rb.extend(trial(*r)).item() for r in ([2.0], [0.9], [1.1, 0.0, 0.1])] == [0, -1, 1]
    assert rb[:]["total_reward"][:, 0, 0].tolist() == pytest.approx([2.0, 1.2])


# ------------------------------------------------------------ reading back
def test_best_and_all_trials():
    rb = ConsolidationReplayBuffer(capacity=10, max_steps=4)
    assert offer(rb, [2.0, 1.7, 10.0, 8.5, 9.0]) == [T] * 5
    best = rb.best(2)
    assert best.batch_size == (2, 4)
    assert best["trial_index"][:, 0].tolist() == [2, 4]
    assert best["total_reward"][:, 0, 0].tolist() == [10.0, 9.0]
    assert rb.best(10)["trial_index"][:, 0].tolist() == [2, 4, 3, 0, 1]
    assert stored_index(rb) == [0, 1, 2, 3, 4]


def test_full_buffer_overwrites_oldest_and_keeps_offered_order():
    rb = ConsolidationReplayBuffer(capacity=3, max_steps=4)
    assert offer(rb, [5.0, 5.0, 1.0, 5.0, 5.0]) == [T, T, F, T, T]
    assert len(rb) == 3 and rb.write_count == 4
    assert stored_index(rb) == [1, 3, 4]  # trial 4 went into slot 0
    assert rb.best(2)["trial_index"][:, 0].tolist() == [1, 3]  # ties: offered first


def test_empty_buffer_and_bad_k():
    rb = ConsolidationReplayBuffer(capacity=3, max_steps=4)
    with pytest.raises(RuntimeError, match="no trial"):
        rb.best(1)
    rb.extend(trial(1.0))
    with pytest.raises(ValueError, match="k must be"):
        rb.best(0)


# -------------------------------------------------------------- persistence
def part(totals):
    reward = torch.tensor(totals).reshape(-1, 1, 1)
    return TensorDict({("next", "reward"): reward}, [len(totals), 1])


@pytest.mark.parametrize(
    "window, expected",
    [
        (None, [F, T, F, F]),  # best 5, bar 4
        (3, [F, T, F, T]),  # bars 3.6 (best of 1, 4.5, 3), 3.6, 3.28 (4.1), 3.28
    ],
)
@pytest.mark.parametrize("how", ["state_dict", "dumps"])
def test_round_trip_gives_the_same_decisions(tmp_path, how, window, expected):
    def make():
        return ConsolidationReplayBuffer(capacity=10, window=window, max_steps=3)

    original = make()
    original.extend(part([5.0, 1.0, 4.5, 3.0]))
    assert original.last_stored.tolist() == [T, F, T, F]
    loaded = make()
    if how == "state_dict":
        loaded.load_state_dict(original.state_dict())
    else:
        original.dumps(tmp_path / "rb")
        loaded.loads(tmp_path / "rb")
    assert (len(loaded), loaded.trials_offered, loaded.write_count) == (2, 4, 2)
    assert (loaded.best_total, loaded.threshold) == (original.best_total, original.threshold)

    following = [3.5, 4.1, 2.0, 3.4]
    decisions = {original: [], loaded: []}
    for rb, taken in decisions.items():
        for total in following:
            rb.extend(part([total]))
            taken += rb.last_stored.tolist()
    assert decisions[original] == decisions[loaded] == expected
    assert (original.all_trials() == loaded.all_trials()).all()
    fresh = make()
    fresh.extend(part(following))
    assert fresh.last_stored[0]  # the state is what rejects 3.5


def test_loading_into_a_different_config_raises():
    rb = ConsolidationReplayBuffer(capacity=10, window=3, max_steps=3)
    rb.extend(part([1.0]))
    with pytest.raises(ValueError, match="window"):
        ConsolidationReplayBuffer(capacity=10, window=4, max_steps=3).load_state_dict(rb.state_dict())


# ------------------------------------------------------------------- errors
@pytest.mark.parametrize("ratio", [0.0, -0.1, 1.5, float("nan")])
def test_bad_ratio_raises(ratio):
    with pytest.raises(ValueError, match="ratio"):
        ConsolidationReplayBuffer(ratio=ratio)


def test_bad_window_or_storage_raises():
    with pytest.raises(ValueError, match="window"):
        RewardThresholdWriter(window=0)
    with pytest.raises(ValueError, match="ndim=1"):
        TensorDictReplayBuffer(storage=LazyTensorStorage(10, ndim=2), writer=RewardThresholdWriter())


def test_missing_reward_key_raises():
    rb = ConsolidationReplayBuffer(capacity=3, max_steps=4, reward_key=("next", "r"))
    with pytest.raises(KeyError, match="next', 'r'"):
        rb.extend(trial(1.0))


@pytest.mark.parametrize(
    "mask, match",
    [
        (torch.ones(2, 3, 1, dtype=torch.bool), "shape"),
        (torch.ones(2, 3), "bool"),
        (torch.tensor([[T, F, T], [T, T, T]]), "prefix"),
        (torch.tensor([[F, F, F], [T, T, T]]), "first step"),
    ],
)
def test_bad_mask_raises(mask, match):
    trials = TensorDict({("next", "reward"): torch.ones(2, 3, 1)}, [2, 3])
    trials.set("mask", mask)
    rb = ConsolidationReplayBuffer(capacity=3, max_steps=4)
    with pytest.raises(ValueError, match=match):
        rb.extend(trials)
    assert rb.trials_offered == 0


def test_bad_trial_shape_raises():
    rb = ConsolidationReplayBuffer(capacity=3, max_steps=4)
    with pytest.raises(ValueError, match="max_steps=4"):
        rb.extend(trial(*[1.0] * 5))
    with pytest.raises(ValueError, match=r"\[n, T\]"):
        rb.extend(TensorDict({("next", "reward"): torch.ones(2, 2, 3, 1)}, [2, 2, 3]))


def test_single_trial_extend_is_cheap():
    rb = ConsolidationReplayBuffer(capacity=300)
    trials = [trial(*torch.rand(120).tolist()) for _ in range(60)]
    rb.extend(trials[0])
    start = time.perf_counter()
    for t in trials[1:]:
        rb.extend(t)
    assert (time.perf_counter() - start) / 59 < 0.02


# ------------------------------------------------------------------ penalty
def failed_trial(rewards, terminated_at):
    steps = len(rewards)
    terminated = torch.zeros(steps, 1, dtype=torch.bool)
    if terminated_at is not None:
        terminated[terminated_at] = True
    return TensorDict(
        {"next": {"reward": torch.tensor(rewards).unsqueeze(-1), "terminated": terminated}}, [steps]
    )


def test_penalty_on_a_single_trial():
    rewards = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, -1.0]
    td = failed_trial(rewards, terminated_at=7)
    out = apply_failure_penalty(td)
    assert out["next", "reward"][:, 0].tolist() == pytest.approx([0.1, 0.2, 0.3, -1, -1, -1, -1, -1])
    assert td["next", "reward"][:, 0].tolist() == pytest.approx(rewards)  # input untouched
    two = apply_failure_penalty(td, steps=2, penalty=-3.0)
    assert two["next", "reward"][:, 0].tolist() == pytest.approx(rewards[:6] + [-3, -3])
    ok = apply_failure_penalty(failed_trial(rewards[:7], terminated_at=None))
    assert ok["next", "reward"][:, 0].tolist() == pytest.approx(rewards[:7])
    short = apply_failure_penalty(failed_trial([0.1, 0.2, -1.0], terminated_at=2))
    assert short["next", "reward"][:, 0].tolist() == [-1.0, -1.0, -1.0]


def test_penalty_on_a_batch_with_mask():
    # trial 0: 8 steps, failed; trial 1: 6 steps, not failed (a stray
    # terminated flag on its padding); trial 2: 3 steps, failed; 7 = padding
    reward = torch.tensor(
        [
            [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, -1.0],
            [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 7.0, 7.0],
            [0.1, 0.2, -1.0, 7.0, 7.0, 7.0, 7.0, 7.0],
        ]
    )
    terminated = torch.zeros(3, 8, dtype=torch.bool)
    terminated[0, 7] = terminated[1, 6] = terminated[2, 2] = True
    mask = torch.arange(8) < torch.tensor([[8], [6], [3]])
    trials = TensorDict(
        {"next": {"reward": reward.unsqueeze(-1), "terminated": terminated.unsqueeze(-1)}, "mask": mask}, [3, 8]
    )
    expected = torch.tensor(
        [
            [0.1, 0.2, 0.3, -1, -1, -1, -1, -1],
            [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 7.0, 7.0],
            [-1, -1, -1, 7.0, 7.0, 7.0, 7.0, 7.0],
        ]
    )
    assert torch.equal(apply_failure_penalty(trials)["next", "reward"], expected.unsqueeze(-1))
    flat = trials.copy()
    flat.set(("next", "reward"), reward)  # a reward of shape [n, T] works too
    assert torch.equal(apply_failure_penalty(flat)["next", "reward"], expected)


def test_penalty_errors():
    td = failed_trial([0.1, -1.0], terminated_at=1)
    with pytest.raises(KeyError, match="next', 'done"):
        apply_failure_penalty(td, terminated_key=("next", "done"))
    td.set("mask", torch.ones(2, 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask"):
        apply_failure_penalty(td)


@pytest.mark.parametrize("capacity", [0, -3, 2.5])
def test_a_buffer_without_room_is_refused(capacity):
    from ctrnn_torchrl.data import ConsolidationReplayBuffer

    with pytest.raises(ValueError, match="capacity must be an int >= 1"):
        ConsolidationReplayBuffer(capacity=capacity)
