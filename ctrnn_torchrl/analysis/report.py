"""What a run writes (``docs/readings.md``, "What a run writes"): per-learner records, ``metrics.json``, the figures, ``summary.md``."""
from __future__ import annotations

import dataclasses
import math
import os
import statistics
from pathlib import Path

import torch
from tensordict import TensorDictBase

from .._io import write_text_atomically
from ..lifecycle.files import write_json
from . import figures
from .metrics import is_balanced, is_hold, linear_r2, pearson, value_max

__all__ = ["LEARNER_OUTPUTS", "LearnerRecord", "write_learner_outputs", "write_summary"]

#: The files a swing-up run writes per learner at its end (beside its logs): none of them may outlive a resume that
#: trains on, or they would look current beside a newer checkpoint.
LEARNER_OUTPUTS = ("metrics.json", "policy.pt", "final_policy.pt", "swingup.gif", "learning_curve.png",
                   "phase_portraits.png", "time_course.png", "context_vs_speed.png", "best_context_unit.png")


def _finite(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _trial_scores(trial: TensorDictBase, *, last: int = 40) -> tuple[float, bool, bool]:
    """``(return, balanced, hold)`` of one recorded trial ``[T]``."""
    reward = trial.get(("next", "reward")).squeeze(-1)
    mask = trial.get("mask")
    terminated = trial.get(("next", "terminated")).squeeze(-1)
    theta = trial.get(("next", "truth", "theta")).squeeze(-1)
    balanced = bool(is_balanced(theta, mask, terminated, last=last))
    hold = bool(is_hold(reward, mask, terminated, max_steps=reward.shape[-1]))
    return float((reward * mask).sum()), balanced, hold


class LearnerRecord:
    """The history of one learner: per-trial scalars, the noise-free evaluations, and trials kept for the figures.

    Two tests of success are tracked (``docs/readings.md``, "Success"): the
    paper's *hold* of a collected (noisy) trial, and the *learned balance*: the
    first update after which the learner's own network, run noise-free from
    rest, balances the pendulum (:func:`~ctrnn_torchrl.analysis.metrics.is_balanced`).

    Trials kept (Fig. 6, 8-11 show four trials across learning): the 5th and
    30th stored trials, the best trial before the first hold, the first
    holding trial (or, without a hold, the last trial), and the first balanced
    noise-free trial. The figures and the analysis numbers are of the balanced
    trial where there is one, else of the holding trial, else of the last.

    ``best_params`` holds the learner's best noise-free network so far: the
    first that balanced, else the one with the best noise-free return.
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
        self.wall_s = self.collect_s = self.train_s = self.eval_s = 0.0
        # noise-free evaluations, one per update: (trials so far, return, balanced)
        self.evals: list[tuple[int, float, bool]] = []
        self.learned_balance_trial: int | None = None
        self.learned_balance_stored: int | None = None
        self.learned_balance_wall_s: float | None = None
        self.best_eval_return = -math.inf
        self.best_params = None
        self.best_params_trial: int | None = None
        self.eval_success = False
        self.eval_return = None
        self.kept_balance = False
        self.robust_balance: bool | None = None
        self.robust_return: float | None = None
        # with keep_robust: the trials collected when a noise-free trial was first robust (20 s)
        self.first_robust_trial: int | None = None
        # in a population: each exploit step that replaced this learner's state, (trials, source)
        self.exploits: list[tuple[int, str]] = []
        # a learner whose loss or weights turned non-finite (or beyond bound): {"trial", "cause"}; its records stop there
        self.diverged: dict | None = None

    @property
    def success(self) -> bool:
        return self.success_trial is not None

    @property
    def learned_balance(self) -> bool:
        return self.learned_balance_trial is not None

    @property
    def trials_stored(self) -> int:
        return sum(self.stored)

    def record(self, trial: int, result: dict, k: int, wall: float, *, collect_s: float, train_s: float) -> None:
        """Adds learner ``k``'s part of one :meth:`BatchedLearners.update` result.

        ``trial`` is the index of its first trial (a result holds ``K`` trials
        per learner with ``trials_per_update``, ``[N, K]``).
        """
        returns, stored, holds = (result[key][k].reshape(-1) for key in ("returns", "stored", "holds"))
        rollouts = result["rollout"][k]
        rollouts = rollouts.unsqueeze(0) if rollouts.ndim == 1 else rollouts
        for j in range(returns.shape[0]):
            self._record_one(trial + j, float(returns[j]), bool(stored[j]), bool(holds[j]), rollouts, j, wall)
        if not self.success:
            self.snapshots["last trial"] = rollouts[-1].clone()
        self.wall_s, self.collect_s, self.train_s = wall, self.collect_s + collect_s, self.train_s + train_s

    def _record_one(
        self, trial: int, ret: float, stored: bool, hold: bool, rollouts: TensorDictBase, j: int, wall: float
    ) -> None:
        self.returns.append(ret)
        self.stored.append(stored)
        n_stored = self.trials_stored
        if stored and n_stored in (5, 30):
            self.snapshots[f"stored trial {n_stored}"] = rollouts[j].clone()
        if not self.success:
            if ret > self.best_return:
                self.snapshots["best before hold"] = rollouts[j].clone()
            if hold:
                self.success_trial, self.success_trial_total = n_stored, trial + 1
                self.success_wall_s = wall
                self.snapshots["first hold"] = rollouts[j].clone()
                self.snapshots.pop("last trial", None)
        self.best_return = max(self.best_return, ret)

    def record_eval(self, trials: int, trial: TensorDictBase, params, wall: float, eval_s: float = 0.0, *,
                    robust: bool | None = None) -> bool:
        """Adds the noise-free trial ``[T]`` of the learner's network after ``trials`` trials; returns ``balanced``.

        ``params`` are that network's parameters (kept, as a copy, if it is the
        best so far: the first balanced network, else the best return);
        ``robust``, where the update ran the 20 s test, its outcome.
        """
        ret, balanced, hold = _trial_scores(trial)
        if robust and balanced and self.first_robust_trial is None:
            self.first_robust_trial = trials
        self.evals.append((trials, ret, balanced))
        self.eval_s += eval_s
        first = balanced and not self.learned_balance
        if first:
            self.learned_balance_trial, self.learned_balance_wall_s = trials, wall
            self.learned_balance_stored = self.trials_stored
            self.snapshots["balanced eval"] = trial.clone()
        if first or (not self.learned_balance and ret > self.best_eval_return):
            self.best_params, self.best_params_trial = params.detach().clone(), trials
        self.best_eval_return = max(self.best_eval_return, ret)
        self.eval_return, self.kept_balance = ret, balanced
        self.eval_success = bool(hold)
        self.snapshots["last eval"] = trial.clone()
        return balanced

    def record_exploit(self, trials: int, source: str) -> None:
        """An exploit step after ``trials`` trials: this learner took learner ``source``'s state."""
        self.exploits.append((trials, source))

    def record_robust(self, trial: TensorDictBase, *, last: int) -> None:
        """Scores a long noise-free trial of the final network (the robust balance: its last ``last`` steps)."""
        ret, balanced, _ = _trial_scores(trial, last=last)
        self.robust_return, self.robust_balance = ret, balanced

    def scalars(self) -> dict[str, float]:
        """The latest update's scalars, for a TorchRL logger."""
        k = max(1, int(self.config.trials_per_update))
        last = self.returns[-k:]
        out = {
            "return": sum(last) / len(last),
            "return_max": max(last),
            "stored": float(sum(self.stored[-k:])),
            "trials_stored": float(self.trials_stored),
            "best_return": self.best_return,
            "success": float(self.success),
        }
        if self.evals:
            out.update(eval_return=self.evals[-1][1], eval_balanced=float(self.evals[-1][2]),
                       learned_balance=float(self.learned_balance))
        return out

    def _metrics_without_trials(self) -> dict:
        """:meth:`metrics` of a learner with no trial recorded (it diverged in its first update)."""
        return {"name": self.name, "seed": self.seed, "learned_balance": False, "learned_balance_trial": None,
                "learned_balance_wall_s": None, "kept_balance": False, "robust_balance": self.robust_balance,
                "eval_return": None, "best_eval_return": None, "robust_return": None, "first_robust_trial": None,
                "exploits": [], "diverged": getattr(self, "diverged", None), "success": False, "success_trial": None,
                "success_trial_total": None, "success_wall_s": None, "trials_total": 0, "trials_stored": 0,
                "eval_success": False, "best_return": None, "returns": [], "stored": [], "eval_returns": [],
                "eval_balanced": [], "eval_trials": [], **_blank_analysis(), "wall_s": self.wall_s,
                "collect_s": self.collect_s, "train_s": self.train_s, "eval_s": self.eval_s,
                "config": dataclasses.asdict(self.config)}

    def key_trial(self) -> tuple[str, TensorDictBase]:
        """Where the context and value are analysed: the balanced noise-free trial, else the holding one, else the last."""
        for label in ("balanced eval", "first hold", "last trial"):
            if label in self.snapshots:
                return label, self.snapshots[label]
        raise RuntimeError("no trial recorded yet")

    def metrics(self) -> dict:
        """The ``metrics.json`` of ``docs/readings.md`` ("What a run writes")."""
        if not self.snapshots:  # diverged in its first update: nothing to analyse
            return self._metrics_without_trials()
        label, trial = self.key_trial()
        mask = trial.get("mask")
        n = int(mask.sum())
        vmax, step = value_max(trial.get("state_value").squeeze(-1), mask)
        theta_dot = trial.get(("next", "truth", "theta_dot")).squeeze(-1)[:n]
        theta = trial.get(("next", "truth", "theta"))[:n]
        corr, r2 = _context_numbers(trial)
        final = _context_numbers(self.snapshots["last eval"]) if "last eval" in self.snapshots else None
        return {
            "name": self.name,
            "seed": self.seed,
            "learned_balance": self.learned_balance,
            "learned_balance_trial": self.learned_balance_trial,
            "learned_balance_wall_s": self.learned_balance_wall_s,
            "kept_balance": self.kept_balance,
            "robust_balance": self.robust_balance,
            "eval_return": self.eval_return,
            "best_eval_return": _finite(self.best_eval_return),
            "robust_return": self.robust_return,
            "first_robust_trial": getattr(self, "first_robust_trial", None),
            "exploits": [{"trial": t, "source": s} for t, s in getattr(self, "exploits", [])],
            "diverged": getattr(self, "diverged", None),
            "success": self.success,
            "success_trial": self.success_trial,
            "success_trial_total": self.success_trial_total,
            "success_wall_s": self.success_wall_s,
            "trials_total": len(self.returns),
            "trials_stored": self.trials_stored,
            "eval_success": self.eval_success,
            "best_return": self.best_return,
            "returns": self.returns,
            "stored": self.stored,
            "eval_returns": [r for _, r, _ in self.evals],
            "eval_balanced": [b for _, _, b in self.evals],
            "eval_trials": [t for t, _, _ in self.evals],
            "value_max": vmax,
            "value_max_theta_deg": float(torch.rad2deg(theta[step]).squeeze()),  # step < n: value_max skips the padding
            "value_max_theta_dot_deg": float(torch.rad2deg(theta_dot[step])),
            "context_speed_corr": corr,
            # Linear least squares of the true speed on theta alone and on theta with the context units.
            "speed_r2": r2,
            # the same two numbers on the last update's noise-free trial (the network at the end)
            "final_context_speed_corr": None if final is None else final[0],
            "final_speed_r2": None if final is None else final[1]["theta_context"],
            "analysed_trial": label,
            "wall_s": self.wall_s,
            "collect_s": self.collect_s,
            "train_s": self.train_s,
            "eval_s": self.eval_s,
            "config": dataclasses.asdict(self.config),
        }


def _blank_analysis() -> dict:
    return {"value_max": None, "value_max_theta_deg": None, "value_max_theta_dot_deg": None, "context_speed_corr": [],
            "speed_r2": {"theta": None, "theta_context": None}, "final_context_speed_corr": None,
            "final_speed_r2": None, "analysed_trial": None}


def _context_numbers(trial: TensorDictBase) -> tuple[list, dict]:
    """``(context_speed_corr, speed_r2)`` of one noise-free trial ``[T]``: each context unit's r with the true
    speed, and the linear R² of the speed on theta alone (``"theta"``) and on theta with the context units."""
    n = int(trial.get("mask").sum())
    theta_dot = trial.get(("next", "truth", "theta_dot")).squeeze(-1)[:n]
    context = trial.get("ctrnn_context")[:n]
    theta = trial.get(("next", "truth", "theta"))[:n]
    corr = pearson(context, theta_dot).tolist() if context.shape[-1] else []
    r2 = {"theta": linear_r2(theta, theta_dot), "theta_context": linear_r2(torch.cat([theta, context], -1), theta_dot)}
    return [_finite(c) for c in corr], {k: _finite(v) for k, v in r2.items()}


def write_learner_outputs(record: LearnerRecord, out: str | os.PathLike, *, figures_too: bool = True) -> dict:
    """Writes ``metrics.json`` and the four figures into ``out``; returns the metrics."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics = record.metrics()
    write_json(out / "metrics.json", metrics, what="metrics")
    if not figures_too:
        return metrics
    figures.learning_curve(
        record.returns, record.stored, out / "learning_curve.png", hold_at=record.success_trial,
        balance_at=record.learned_balance_stored,
    )
    order = ["stored trial 5", "stored trial 30", "best before hold", "first hold", "last trial", "balanced eval"]
    trials = [(label, record.snapshots[label]) for label in order if label in record.snapshots][-4:]
    figures.phase_portraits(trials, out / "phase_portraits.png")
    label, key = record.key_trial()
    figures.time_course(key, out / "time_course.png", label=f"({label})")
    figures.context_vs_speed(trials, out / "context_vs_speed.png")
    figures.best_context_unit([(label, key)], out / "best_context_unit.png", columns=1)
    return metrics


def _write_text(path: Path, text: str) -> None:
    """Writes a text file atomically (a kill or a full disk leaves the old file or the new one, never half of one)."""
    write_text_atomically(path, text)


def quantile(values: list[float], q: float) -> float | None:
    """The ``q`` quantile of ``values`` (linear interpolation, as ``statistics.quantiles(..., method='inclusive')``)."""
    if not values:
        return None
    v = sorted(values)
    pos = q * (len(v) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


def write_summary(records: list[LearnerRecord], path: str | os.PathLike, *, config=None) -> str:
    """``summary.md``: one row per learner, the counts over learners, and a row per setting of a sweep."""
    rows = [
        "| learner | learned balance (trial) | wall s to balance | kept | robust | eval return | noisy hold "
        "(stored / all trials) | best return | max abs context r | speed R2, theta / theta + context | V_max | wall s "
        "| policy.pt |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[str, list[tuple[LearnerRecord, dict, float]]] = {}
    for rec in records:
        m = rec.metrics()
        corr = _max_abs_corr(m)
        groups.setdefault(_setting(rec), []).append((rec, m, corr))
        hold = f"{m['success_trial']} / {m['success_trial_total']}" if rec.success else "-"
        rows.append(
            f"| {rec.name} | {m['learned_balance_trial'] or '-'} | {_num(m['learned_balance_wall_s'], 0)} "
            f"| {_yes(m['kept_balance'])} | {_yes(m['robust_balance'])} | {_num(m['eval_return'], 1)} | {hold} "
            f"| {_num(m['best_return'], 1)} | {corr:.2f} "
            f"| {_num(m['speed_r2']['theta'], 2)} / {_num(m['speed_r2']['theta_context'], 2)} "
            f"| {_num(m['value_max'], 2)} | {m['wall_s']:.0f} "
            f"| {_kept_policy(rec)} |"
        )
    n = len(records)
    text = "\n".join(rows) + "\n\n" + _counts(records) + "\n"
    text += ("\n`policy.pt`: a learner's first balanced network, or, for one that never balanced, its best noise-free "
             "network (its file's `metadata[\"balanced\"]` says which); `final_policy.pt`: the network at the end.\n")
    text += "\n" + _by_setting(groups)
    size = getattr(config, "population_size", 1) if config is not None else 1
    if size > 1 and len(records) > 1:
        text += "\n" + _by_population(records, size)
    if config is not None:
        text += f"\nConfig: `{dataclasses.asdict(config)}`\n"
    del n
    _write_text(Path(path), text)
    return text


def _counts(records: list[LearnerRecord]) -> str:
    learned = [r for r in records if r.learned_balance]
    trials = [r.learned_balance_trial for r in learned]
    walls = [r.learned_balance_wall_s for r in learned]
    n = len(records)
    text = (
        f"Learned balance: {len(learned)} of {n} learners (the network, run noise-free from rest, balanced within "
        f"10 degrees of upright over the last 2 s)"
    )
    if learned:
        text += (
            f", after a median of {_num(statistics.median(trials), 0)} trials (90th percentile "
            f"{_num(quantile(trials, 0.9), 0)}) and {_num(statistics.median(walls), 0)} s of the run "
            f"(90th percentile {_num(quantile(walls, 0.9), 0)} s)"
        )
    kept = sum(r.kept_balance for r in records)
    robust = [r.robust_balance for r in records if r.robust_balance is not None]
    text += f". Kept to the end: {kept} of {n}."
    if robust:
        text += f" Robust (20 s noise-free, the last 15 s balanced): {sum(robust)} of {len(robust)}."
    text += f" Noisy hold (the paper's test): {sum(r.success for r in records)} of {n}."
    diverged = [r for r in records if getattr(r, "diverged", None)]
    if diverged:
        text += (f" Diverged (a loss or weight non-finite or beyond bound; their records stop there): {len(diverged)} "
                 f"of {n}: " + ", ".join(f"{r.name} at trial {r.diverged['trial']}" for r in diverged) + ".")
    return text


def _kept_policy(rec: LearnerRecord) -> str:
    """The summary's ``policy.pt`` cell: which network the file holds, or why there is none."""
    diverged = getattr(rec, "diverged", None)
    kept = (f"{'balanced' if rec.learned_balance else 'not balanced: the best return'} (trial {rec.best_params_trial})"
            if rec.best_params is not None else "none")
    if diverged:
        return f"diverged at trial {diverged['trial']} ({diverged['cause']}); kept: {kept}"
    return kept


def _by_population(records: list[LearnerRecord], size: int) -> str:
    """One row per population (``size`` consecutive learners): its successes and what each cost."""
    rows = [
        "| population | learned balance | first balance (trial) | robust | copies | trials per robust learner "
        "| trials per learned balance |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in range(0, len(records), size):
        group = records[p : p + size]
        learned = [r.learned_balance_trial for r in group if r.learned_balance]
        robust = sum(bool(r.robust_balance) for r in group)
        trials = sum(len(r.returns) for r in group)
        rows.append(
            f"| {group[0].name}-{group[-1].name} | {len(learned)}/{len(group)} | {min(learned) if learned else '-'} "
            f"| {robust}/{len(group)} | {sum(len(getattr(r, 'exploits', [])) for r in group)} "
            f"| {trials / robust if robust else '-':{'.0f' if robust else ''}} "
            f"| {trials / len(learned) if learned else '-':{'.0f' if learned else ''}} |"
        )
    return "\n".join(rows) + "\n"


def _yes(value) -> str:
    return "-" if value is None else ("yes" if value else "no")


def _setting(record: LearnerRecord) -> str:
    """A learner's name without its seed: ``seed3_phi50.0`` -> ``phi50.0``."""
    prefix = f"seed{record.seed}"
    rest = record.name[len(prefix):].lstrip("_") if record.name.startswith(prefix) else record.name
    return rest or "-"


def _num(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _median(values: list[float], digits: int = 0) -> str:
    return f"{statistics.median(values):.{digits}f}" if values else "-"


def _max_abs_corr(metrics: dict) -> float:
    """The largest |r| of a context unit with the true speed (NaN without context)."""
    corr = [abs(c) for c in metrics["context_speed_corr"] if c is not None]
    return max(corr) if corr else float("nan")


def _by_setting(groups: dict[str, list[tuple[LearnerRecord, dict, float]]]) -> str:
    """One row per setting, over its seeds: counts, medians and 90th percentiles."""
    rows = [
        "| setting | learners | learned balance | trials to balance, median (p90) | wall s to balance, median (p90) "
        "| kept | robust | noisy hold | best eval return, median | V_max on balance, median "
        "| max abs context r on balance, median (range) | speed R2 theta + context, median |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, triples in groups.items():
        recs = [r for r, _, _ in triples]
        learned = [(r, m, c) for r, m, c in triples if r.learned_balance]
        trials = [r.learned_balance_trial for r, _, _ in learned]
        walls = [r.learned_balance_wall_s for r, _, _ in learned]
        robust = [r.robust_balance for r in recs if r.robust_balance is not None]
        corr = [c for _, _, c in learned if not math.isnan(c)]
        r2 = [m["speed_r2"]["theta_context"] for _, m, _ in learned if m["speed_r2"]["theta_context"] is not None]
        best_eval = [r.best_eval_return for r in recs if math.isfinite(r.best_eval_return)]
        rows.append(
            f"| {name} | {len(recs)} | {len(learned)}/{len(recs)} "
            f"| {_median(trials)} ({_num(quantile(trials, 0.9), 0)}) | {_median(walls)} ({_num(quantile(walls, 0.9), 0)}) "
            f"| {sum(r.kept_balance for r in recs)}/{len(recs)} | {f'{sum(robust)}/{len(robust)}' if robust else '-'} "
            f"| {sum(r.success for r in recs)}/{len(recs)} | {_median(best_eval, 1)} "
            f"| {_median([m['value_max'] for _, m, _ in learned], 2)} "
            f"| {_median(corr, 2)} ({f'{min(corr):.2f}-{max(corr):.2f}' if corr else '-'}) | {_median(r2, 2)} |"
        )
    return "\n".join(rows) + "\n"
