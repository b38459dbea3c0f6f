"""What a run writes (SPEC §4): per-learner records, ``metrics.json``, the figures, ``summary.md``."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
from pathlib import Path

import torch
from tensordict import TensorDictBase

from . import figures
from .metrics import is_hold, linear_r2, pearson, value_max

__all__ = ["LearnerRecord", "write_learner_outputs", "write_summary"]


def _finite(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


class LearnerRecord:
    """The history of one learner: per-trial scalars, the first hold, and trials kept for the figures.

    Trials kept (Fig. 6, 8-11 show four trials across learning): the 5th and
    30th stored trials, the best trial before the first hold, and the first
    holding trial (or, without a hold, the last trial).
    """

    def __init__(self, name: str, seed: int, config) -> None:
        self.name, self.seed, self.config = name, seed, config
        self.returns: list[float] = []
        self.stored: list[bool] = []
        self.success_trial: int | None = None
        self.success_trial_total: int | None = None
        self.success_wall_s: float | None = None
        self.best_return = -math.inf
        self.snapshots: dict[str, TensorDictBase] = {}
        self.wall_s = self.collect_s = self.train_s = 0.0
        self.eval_success = False
        self.eval_return = None
        self.eval_trial = None

    @property
    def success(self) -> bool:
        return self.success_trial is not None

    @property
    def trials_stored(self) -> int:
        return sum(self.stored)

    def record(self, trial: int, result: dict, k: int, wall: float, *, collect_s: float, train_s: float) -> None:
        """Adds learner ``k``'s part of one :meth:`BatchedLearners.run_trial` result.

        ``trial`` is the index of its first trial (a result holds ``K`` trials
        per learner with ``trials_per_update``, ``[N, K]``).
        """
        returns, stored, holds = (result[key][k].reshape(-1) for key in ("returns", "stored", "holds"))
        rollouts = result["rollout"][k]
        rollouts = rollouts.unsqueeze(0) if rollouts.ndim == 1 else rollouts
        for j in range(returns.shape[0]):
            self._record_one(trial + j, float(returns[j]), bool(stored[j]), bool(holds[j]), rollouts[j], wall)
        if not self.success:
            self.snapshots["last trial"] = rollouts[-1].clone()
        self.wall_s, self.collect_s, self.train_s = wall, self.collect_s + collect_s, self.train_s + train_s

    def _record_one(
        self, trial: int, ret: float, stored: bool, hold: bool, rollout: TensorDictBase, wall: float
    ) -> None:
        self.returns.append(ret)
        self.stored.append(stored)
        n_stored = self.trials_stored
        if stored and n_stored in (5, 30):
            self.snapshots[f"stored trial {n_stored}"] = rollout.clone()
        if not self.success:
            if ret > self.best_return:
                self.snapshots["best before hold"] = rollout.clone()
            if hold:
                self.success_trial, self.success_trial_total = n_stored, trial + 1
                self.success_wall_s = wall
                self.snapshots["first hold"] = rollout.clone()
                self.snapshots.pop("last trial", None)
        self.best_return = max(self.best_return, ret)

    def scalars(self) -> dict[str, float]:
        """The latest trial's scalars, for a TorchRL logger."""
        return {
            "return": self.returns[-1],
            "stored": float(self.stored[-1]),
            "trials_stored": float(self.trials_stored),
            "best_return": self.best_return,
            "success": float(self.success),
        }

    def evaluate(self, trial: TensorDictBase) -> None:
        """Scores a noise-free trial of the final network (SPEC §3 ``eval_success``)."""
        reward = trial.get(("next", "reward")).squeeze(-1)
        mask = trial.get("mask")
        self.eval_return = float((reward * mask).sum())
        self.eval_success = bool(is_hold(reward, mask, trial.get(("next", "terminated")).squeeze(-1)))
        self.eval_trial = trial.clone()

    def key_trial(self) -> tuple[str, TensorDictBase]:
        """The holding trial, else the last one: where the context and value are analysed."""
        for label in ("first hold", "last trial"):
            if label in self.snapshots:
                return label, self.snapshots[label]
        raise RuntimeError("no trial recorded yet")

    def metrics(self) -> dict:
        """The ``metrics.json`` of SPEC §4."""
        label, trial = self.key_trial()
        mask = trial.get("mask")
        n = int(mask.sum())
        vmax, step = value_max(trial.get("state_value").squeeze(-1), mask)
        theta_dot = trial.get(("next", "truth", "theta_dot")).squeeze(-1)[:n]
        context = trial.get("ctrnn_context")[:n]
        corr = pearson(context, theta_dot).tolist() if context.shape[-1] else []
        theta = trial.get(("next", "truth", "theta"))[:n]
        r2 = {"theta": linear_r2(theta, theta_dot), "theta_context": linear_r2(torch.cat([theta, context], -1), theta_dot)}
        return {
            "name": self.name,
            "seed": self.seed,
            "success": self.success,
            "success_trial": self.success_trial,
            "success_trial_total": self.success_trial_total,
            "success_wall_s": self.success_wall_s,
            "trials_total": len(self.returns),
            "trials_stored": self.trials_stored,
            "eval_success": self.eval_success,
            "eval_return": self.eval_return,
            "best_return": self.best_return,
            "returns": self.returns,
            "stored": self.stored,
            "value_max": vmax,
            "value_max_theta_deg": float(torch.rad2deg(theta[step]).squeeze()),  # step < n: value_max skips the padding
            "value_max_theta_dot_deg": float(torch.rad2deg(theta_dot[step])),
            "context_speed_corr": [_finite(c) for c in corr],
            # Linear least squares of the true speed on theta alone and on theta with the context units.
            "speed_r2": {k: _finite(v) for k, v in r2.items()},
            "analysed_trial": label,
            "wall_s": self.wall_s,
            "collect_s": self.collect_s,
            "train_s": self.train_s,
            "config": dataclasses.asdict(self.config),
        }


def write_learner_outputs(record: LearnerRecord, out: str | os.PathLike) -> dict:
    """Writes ``metrics.json`` and the four figures of SPEC §4 into ``out``; returns the metrics."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics = record.metrics()
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    figures.learning_curve(record.returns, record.stored, out / "learning_curve.png", hold_at=record.success_trial)
    order = ["stored trial 5", "stored trial 30", "best before hold", "first hold", "last trial"]
    trials = [(label, record.snapshots[label]) for label in order if label in record.snapshots][-4:]
    figures.phase_portraits(trials, out / "phase_portraits.png")
    label, key = record.key_trial()
    figures.time_course(key, out / "time_course.png", label=f"({label})")
    figures.context_vs_speed(trials, out / "context_vs_speed.png")
    return metrics


def write_summary(records: list[LearnerRecord], path: str | os.PathLike, *, config=None) -> str:
    """``summary.md``: one row per learner and the success rate."""
    rows = [
        "| learner | success | success_trial (stored) | trials to hold | trials in all | eval hold | best return "
        "| max abs context r | speed R2, theta / theta + context | V_max | wall s to hold | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[str, list[tuple[LearnerRecord, float]]] = {}
    for rec in records:
        m = rec.metrics()
        corr = _max_abs_corr(m)
        groups.setdefault(_setting(rec), []).append((rec, corr))
        rows.append(
            f"| {rec.name} | {'yes' if rec.success else 'no'} | {m['success_trial'] or '-'} "
            f"| {m['success_trial_total'] or '-'} | {m['trials_total']} | {'yes' if m['eval_success'] else 'no'} "
            f"| {m['best_return']:.1f} | {corr:.2f} | {_num(m['speed_r2']['theta'], 2)} / {_num(m['speed_r2']['theta_context'], 2)} "
            f"| {m['value_max']:.2f} "
            f"| {_num(m['success_wall_s'], 0)} | {m['wall_s']:.0f} |"
        )
    n_ok = sum(r.success for r in records)
    text = "\n".join(rows) + f"\n\nSuccess: {n_ok} of {len(records)} learners held the pendulum upright.\n"
    if len(groups) > 1:
        text += "\n" + _by_setting(groups)
    if config is not None:
        text += f"\nConfig: `{dataclasses.asdict(config)}`\n"
    Path(path).write_text(text)
    return text


def _setting(record: LearnerRecord) -> str:
    """A learner's name without its seed: ``seed3_phi50.0`` -> ``phi50.0``."""
    prefix = f"seed{record.seed}"
    rest = record.name[len(prefix):].lstrip("_") if record.name.startswith(prefix) else record.name
    return rest or "-"


def _num(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _median(values: list[float]) -> str:
    return f"{statistics.median(values):.0f}" if values else "-"


def _max_abs_corr(metrics: dict) -> float:
    """The largest |r| of a context unit with the true speed (NaN without context)."""
    corr = [abs(c) for c in metrics["context_speed_corr"] if c is not None]
    return max(corr) if corr else float("nan")


def _by_setting(groups: dict[str, list[tuple[LearnerRecord, float]]]) -> str:
    """One row per setting of a sweep, over its seeds (each learner with its :func:`_max_abs_corr`)."""
    rows = [
        "| setting | held | success_trial (stored), median | trials to hold, median | best return, median "
        "| max abs context r on holds, median |",
        "|---|---|---|---|---|---|",
    ]
    for name, pairs in groups.items():
        held = [r for r, _ in pairs if r.success]
        best = statistics.median(r.best_return for r, _ in pairs)
        corr = [c for r, c in pairs if r.success and not math.isnan(c)]
        rows.append(
            f"| {name} | {len(held)}/{len(pairs)} | {_median([r.success_trial for r in held])} "
            f"| {_median([r.success_trial_total for r in held])} | {best:.1f} "
            f"| {f'{statistics.median(corr):.2f}' if corr else '-'} |"
        )
    return "\n".join(rows) + "\n"
