"""The figures' layout: what the panels print does not run into the neighbouring panels."""
import math

import torch
from tensordict import TensorDict

from ctrnn_torchrl.analysis import figures


def trial(steps: int = 120, speed: float = 350.0) -> TensorDict:
    """A recorded trial as the figures read it: a swing of +-``speed`` deg/s, the value rising."""
    t = torch.linspace(0, 2 * math.pi, steps).unsqueeze(-1)
    return TensorDict({
        "mask": torch.ones(steps, dtype=torch.bool),
        ("next", "truth", "theta"): torch.sin(t) * math.pi,
        ("next", "truth", "theta_dot"): torch.deg2rad(speed * torch.cos(2 * t)),
        "state_value": torch.linspace(0, 1, steps).unsqueeze(-1),
        "action": torch.zeros(steps, 1), ("next", "reward"): torch.zeros(steps, 1),
        "ctrnn_context": torch.rand(steps, 3),
    }, [steps])


def test_each_phase_portraits_y_label_is_clear_of_the_tick_labels_beside_it(tmp_path):
    trials = [(name, trial(speed=s)) for name, s in
              [("stored trial 30", 380.0), ("best before hold", 310.0), ("first hold", 330.0), ("balanced eval", 330.0)]]
    fig = figures._phase_portraits_figure(trials)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    axes = fig.axes[: len(trials)]  # the panels (the colour bar comes last)
    for i, ax in enumerate(axes):
        label = ax.yaxis.label.get_window_extent(renderer)
        own_ticks = [t.get_window_extent(renderer) for t in ax.get_yticklabels() if t.get_text()]
        assert own_ticks and not any(label.overlaps(t) for t in own_ticks), f"panel {i + 1}: its own tick labels"
        if i:
            left = axes[i - 1]
            beside = [left.get_window_extent(renderer)] + [
                t.get_window_extent(renderer) for t in left.get_xticklabels() + left.get_yticklabels() if t.get_text()]
            assert not any(label.overlaps(b) for b in beside), f"panel {i + 1}'s y-label runs into panel {i}"
    figures.phase_portraits(trials, tmp_path / "phase_portraits.png")
    assert (tmp_path / "phase_portraits.png").stat().st_size > 10_000
