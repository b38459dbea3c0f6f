"""The success tests (docs/readings.md, "Success") and the analysis numbers of metrics.json ("What a run writes")."""
import math

import pytest
import torch

from ctrnn_torchrl.analysis.metrics import is_hold, linear_r2, pearson, trial_mask, value_max


def test_trial_mask_keeps_steps_up_to_the_first_done():
    done = torch.tensor([[False, False, True, False], [False] * 4])
    assert trial_mask(done).tolist() == [[True, True, True, False], [True] * 4]


def test_a_hold_needs_the_last_steps_above_the_threshold_a_full_trial_and_no_over_rotation():
    steps, last = 10, 4
    reward = torch.zeros(4, steps)
    reward[:, -last:] = 0.95
    reward[1, -2] = 0.89  # one step of the last four below 0.9
    terminated = torch.zeros(4, steps, dtype=torch.bool)
    terminated[2, -1] = True  # over-rotated on the last step
    mask = torch.ones(4, steps, dtype=torch.bool)
    mask[3, -1] = False  # one step short
    held = is_hold(reward, mask, terminated, last=last, max_steps=steps)
    assert held.tolist() == [True, False, False, False]


def test_pearson_per_column_and_nan_for_a_constant_one():
    y = torch.linspace(0, 1, 50)
    x = torch.stack([2 * y + 1, -y, torch.ones(50)], -1)
    r = pearson(x, y)
    assert r[:2].tolist() == pytest.approx([1.0, -1.0])
    assert math.isnan(r[2])


def test_linear_r2_finds_a_speed_spread_over_units():
    t = torch.linspace(0, 6, 120)
    speed = torch.sin(3 * t)
    # no one unit tracks the speed, but their sum does
    units = torch.stack([speed + torch.cos(t), -torch.cos(t)], -1)
    assert max(abs(float(r)) for r in pearson(units, speed)) < 0.8
    assert linear_r2(units, speed) == pytest.approx(1.0, abs=1e-9)
    assert linear_r2(torch.cos(t).unsqueeze(-1), speed) < 0.1


def test_value_max_ignores_steps_past_the_end():
    value = torch.tensor([0.2, 0.7, 0.5, 0.9])
    mask = torch.tensor([True, True, True, False])
    assert value_max(value, mask) == (pytest.approx(0.7), 1)


def test_linear_r2_is_the_same_to_the_bit_whatever_the_threads():
    """metrics.json's speed_r2 of identical runs was not byte-identical: lstsq's last digits follow the threads."""
    from ctrnn_torchrl.learners import BatchedLearners, LearnerConfig

    threads = torch.get_num_threads()
    learners = BatchedLearners([0, 1, 2], LearnerConfig(epochs=1, trials_per_update=2))
    learners.run_trial()
    trials = learners.evaluate()  # a network's noise-free trial: theta, its context units, the true speed
    try:
        for k in range(3):
            x = torch.cat([trials[k]["next", "truth", "theta"], trials[k]["ctrnn_context"]], -1)
            y = trials[k]["next", "truth", "theta_dot"].squeeze(-1)
            got = set()
            for n in (1, 2, 3, 4):
                torch.set_num_threads(n)
                got.add(linear_r2(x, y))
            assert len(got) == 1, (k, got)
            design = torch.cat([x.double(), torch.ones(len(y), 1, dtype=torch.float64)], -1)  # the same fit, by lstsq
            fit = design @ torch.linalg.lstsq(design, y.double().unsqueeze(-1)).solution
            assert got.pop() == pytest.approx(1 - float((y - fit.squeeze(-1)).var() / y.double().var()), abs=1e-9)
    finally:
        torch.set_num_threads(threads)


def test_linear_r2_leaves_out_columns_that_add_no_direction():
    t = torch.linspace(0, 6, 120, dtype=torch.float64)
    speed = torch.sin(3 * t) + 0.3 * torch.cos(5 * t)
    units = torch.stack([torch.sin(3 * t), torch.cos(t)], -1)
    alone = linear_r2(units, speed)
    assert 0.5 < alone < 1.0
    # a constant unit and one that is a sum of the others: no new direction
    redundant = torch.cat([units, torch.ones(120, 1, dtype=torch.float64), 2 * units[:, :1] - units[:, 1:]], -1)
    assert linear_r2(redundant, speed) == pytest.approx(alone, abs=1e-12)
    assert math.isnan(linear_r2(units, torch.ones(120)))


def test_pulse_retention_finds_a_slow_ctrnn_holding_a_cue_the_gru_and_the_mlp_lose():
    from ctrnn_torchrl.analysis.memory import pulse_retention
    from ctrnn_torchrl.modules.cores import make_core

    torch.manual_seed(0)
    slow = pulse_retention(make_core("ctrnn", 1, 16, prefix="a", settings={"tau": 50.0}), 51, scale=7.0)
    torch.manual_seed(0)
    gru = pulse_retention(make_core("gru", 1, 16, prefix="a"), 51, scale=7.0)
    mlp = pulse_retention(make_core("mlp", 1, 16, prefix="a"), 51, scale=7.0)
    assert slow.shape == gru.shape == (51,)
    assert slow[0] > 0 and gru[0] > 0 and mlp[0] > 0  # every core sees the pulse itself
    assert mlp[1:].abs().max() == 0  # no memory: nothing of it after step 0
    assert slow[50] > 0.1 * slow[0]  # tau = 50: a tenth of the trace or more still there 50 steps on
    assert gru[50] < 1e-3 * gru[0]  # a GRU at its init has lost it
    # a negative scale is the same pair of runs, swapped: the same distances
    assert torch.equal(pulse_retention(make_core("mlp", 1, 16, prefix="a"), 3, scale=-1.0)[1:], torch.zeros(2))


def test_pulse_retention_names_a_bad_length_and_a_missing_key():
    from ctrnn_torchrl.analysis.memory import pulse_retention
    from ctrnn_torchrl.modules.cores import make_core

    core = make_core("gru", 1, 4, prefix="a")
    with pytest.raises(ValueError, match="steps must be an int >= 1, got 0"):
        pulse_retention(core, 0)
    with pytest.raises(KeyError, match="the core wrote no .*b_embed"):
        pulse_retention(core, 3, out_key="b_embed")
