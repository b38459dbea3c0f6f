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
