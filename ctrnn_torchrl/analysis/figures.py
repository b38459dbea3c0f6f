"""The paper's figures (Figs. 5-11) from recorded trials, as PNG files."""
from __future__ import annotations

import os
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

__all__ = ["learning_curve", "phase_portraits", "time_course", "context_vs_speed", "best_context_unit"]

DT = 0.05  # seconds per control step (Sec. 3)


def _series(trial: TensorDictBase):
    """Valid steps of one recorded trial as numpy arrays (angles in degrees)."""
    mask = trial.get("mask")
    n = int(mask.sum())

    def get(key):
        return trial.get(key)[:n].squeeze(-1).numpy()

    theta = torch.rad2deg(trial.get(("next", "truth", "theta"))[:n].squeeze(-1)).numpy()
    theta_dot = torch.rad2deg(trial.get(("next", "truth", "theta_dot"))[:n].squeeze(-1)).numpy()
    return {
        "t": torch.arange(1, n + 1).numpy() * DT,
        "theta": theta,
        "theta_dot": theta_dot,
        "value": get("state_value"),
        "action": get("action"),
        "reward": get(("next", "reward")),
        "context": trial.get("ctrnn_context")[:n].numpy(),
    }


def _save(fig, path: str | os.PathLike) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def learning_curve(
    returns: Sequence[float], stored: Sequence[bool], path: str | os.PathLike, *, hold_at: int | None = None,
    balance_at: int | None = None,
) -> None:
    """Fig. 5: total reward of the stored trials, against their count; the first noisy hold and the learned balance marked."""
    kept = [r for r, s in zip(returns, stored) if s]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(range(1, len(kept) + 1), kept, lw=1, label="stored trials")
    if hold_at is not None:
        ax.axvline(hold_at, color="tab:red", ls="--", lw=1, label=f"first noisy hold (stored trial {hold_at})")
    if balance_at is not None:
        ax.axvline(balance_at, color="tab:green", ls="-", lw=1, label=f"learned balance (stored trial {balance_at})")
    if hold_at is not None or balance_at is not None:
        ax.legend(fontsize=8)
    ax.set(xlabel="stored trial", ylabel="total reward", title="Fig. 5. Learning curve")
    _save(fig, path)


def phase_portraits(trials: Sequence[tuple[str, TensorDictBase]], path: str | os.PathLike) -> None:
    """Fig. 6: theta-theta_dot trajectories coloured by the predicted value, one panel a trial."""
    fig = _phase_portraits_figure(trials)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _phase_portraits_figure(trials: Sequence[tuple[str, TensorDictBase]]):
    # The constrained layout spaces the panels by their labels: each panel's y-label clear of
    # its own tick labels and of the panel to its left, the colour bar beside the last.
    fig, axes = plt.subplots(1, len(trials), figsize=(4 * len(trials), 4), squeeze=False, layout="constrained")
    for ax, (label, trial) in zip(axes[0], trials):
        s = _series(trial)
        sc = ax.scatter(s["theta"], s["theta_dot"], c=s["value"], cmap="jet", vmin=0, vmax=1, s=8)
        ax.set(xlabel="θ [deg]", ylabel="θ̇ [deg/s]", title=label, xlim=(-360, 360))
    fig.colorbar(sc, ax=axes[0].tolist(), label="predicted V", pad=0.01)
    fig.suptitle("Fig. 6. Trajectory of pendulum and predicted value function")
    return fig


def time_course(trial: TensorDictBase, path: str | os.PathLike, *, label: str = "") -> None:
    """Fig. 7: theta, theta_dot, torque, value and reward over one trial."""
    s = _series(trial)
    fig, axes = plt.subplots(5, 1, figsize=(6, 8), sharex=True)
    for ax, key, ylabel in zip(
        axes,
        ("theta", "theta_dot", "action", "value", "reward"),
        ("θ [deg]", "θ̇ [deg/s]", "U [N·m]", "V", "r"),
    ):
        ax.plot(s["t"], s[key], lw=1)
        ax.set_ylabel(ylabel)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(f"Fig. 7. Time course of system dynamics {label}".strip())
    _save(fig, path)


def context_vs_speed(trials: Sequence[tuple[str, TensorDictBase]], path: str | os.PathLike) -> None:
    """Figs. 8-11: context activations and the (hidden) rotational speed over time, one panel a trial."""
    fig, axes = plt.subplots(len(trials), 1, figsize=(7, 2.6 * len(trials)), squeeze=False)
    for ax, (label, trial) in zip(axes[:, 0], trials):
        s = _series(trial)
        for i in range(s["context"].shape[-1]):
            ax.plot(s["t"], s["context"][:, i], lw=1, label=f"context {i + 1}")
        ax.set(ylim=(0, 1), ylabel="activation", title=f"Context activation and rotational speed, {label}")
        speed = ax.twinx()
        speed.plot(s["t"], s["theta_dot"], "k--", lw=1, label="θ̇")
        speed.set_ylabel("θ̇ [deg/s]")
        ax.legend(loc="upper left", fontsize=7)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle("Figs. 8-11. Time course of context activation and rotational speed")
    _save(fig, path)


def best_context_unit(trials: Sequence[tuple[str, TensorDictBase]], path: str | os.PathLike, *, columns: int = 4) -> None:
    """The context unit most correlated with the hidden speed, against it: one panel a trial (Sec. 4's claim).

    Each panel plots that unit's activation against the true θ̇ over the trial's
    valid steps, coloured by time, with its Pearson r and the linear R² of θ̇ on
    θ and all the context units (``metrics.json``'s ``context_speed_corr`` and
    ``speed_r2``).
    """
    from .metrics import linear_r2, pearson

    rows = -(-len(trials) // columns)
    width = min(columns, len(trials))
    fig, axes = plt.subplots(rows, width, figsize=(3.2 * width, 3.0 * rows), squeeze=False, layout="constrained")
    for ax in axes.flat[len(trials):]:
        ax.set_visible(False)
    sc = None
    for ax, (label, trial) in zip(axes.flat, trials):
        n = int(trial.get("mask").sum())
        context = trial.get("ctrnn_context")[:n]
        theta = trial.get(("next", "truth", "theta"))[:n]
        speed = trial.get(("next", "truth", "theta_dot"))[:n].squeeze(-1)
        corr = pearson(context, speed)
        best = int(corr.abs().nan_to_num(0.0).argmax())
        r2 = linear_r2(torch.cat([theta, context], -1), speed)
        s = _series(trial)
        sc = ax.scatter(s["theta_dot"], s["context"][:, best], c=s["t"], cmap="viridis", s=6)
        ax.set(xlabel="θ̇ [deg/s]", ylabel=f"context {best + 1}", ylim=(0, 1),
               title=f"{label}\nr = {float(corr[best]):.2f}, R² (θ + context) = {r2:.2f}")
        ax.title.set_fontsize(8)
    if sc is not None:
        fig.colorbar(sc, ax=axes.ravel().tolist(), label="time [s]", pad=0.01)
    fig.suptitle("The context unit most correlated with θ̇", fontsize=9 if width == 1 else 11)
    fig.savefig(path, dpi=100)
    plt.close(fig)
