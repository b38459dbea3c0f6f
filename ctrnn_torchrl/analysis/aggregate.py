"""Scores over a suite of tasks as the field reports them: normalised, then the IQM with stratified-bootstrap intervals.

A run's score on a task is its final noise-free return, normalised between a
random policy's (0) and a reference's (1: the same agent fully observed, the
same frames): :func:`normalise`. Over the suite the cores are compared by the
interquartile mean of those scores (the mean of the middle half of all runs,
tasks pooled) with a 95% stratified-bootstrap interval (runs resampled within
each task), and by performance profiles (the fraction of runs above each
score), as Agarwal et al. (2021) recommend; both computed by their ``rliable``
package (the optional extra ``suite``).

Examples:
    >>> import numpy as np
    >>> scores = {"a": np.arange(8.0).reshape(4, 2)}  # 4 runs x 2 tasks
    >>> round(iqm(scores["a"]), 3)  # the middle half of 0..7: 2, 3, 4, 5
    3.5
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

__all__ = ["aggregate", "iqm", "normalise", "performance_profiles", "plot_profiles", "plot_task_bars"]


def require_rliable():
    """rliable's ``library`` and ``metrics`` modules; an ``ImportError`` saying how to install them if absent."""
    try:
        from rliable import library, metrics
    except ImportError as err:  # pragma: no cover - the extra not installed
        raise ImportError(f"the suite's aggregation needs rliable ({err}): pip install \"ctrnn-torchrl[suite]\"") from None
    return library, metrics


def normalise(returns, random: float, reference: float) -> np.ndarray:
    """``(returns - random) / (reference - random)``: 0 a random policy, 1 the reference.

    Examples:
        >>> normalise([-1000.0, -600.0, -200.0], random=-1200.0, reference=-200.0).tolist()
        [0.2, 0.6, 1.0]
    """
    span = float(reference) - float(random)
    if not span > 0:
        raise ValueError(f"the reference ({reference}) must score above the random policy ({random}).")
    return (np.asarray(returns, dtype=np.float64) - float(random)) / span


def iqm(scores) -> float:
    """The interquartile mean of all of ``scores`` (runs x tasks, pooled): rliable's ``aggregate_iqm``."""
    _, metrics = require_rliable()
    return float(metrics.aggregate_iqm(np.asarray(scores, dtype=np.float64)))


def aggregate(scores: Mapping[str, np.ndarray], *, reps: int = 2000, confidence: float = 0.95,
              seed: int = 0) -> dict[str, dict]:
    """Per core, ``{"iqm", "low", "high", "median", "mean"}``: the IQM and its stratified-bootstrap interval.

    ``scores[core]`` is ``[runs, tasks]`` (the runs of a task: its seeds). The bootstrap resamples the runs
    within each task, ``reps`` times, with NumPy's generator seeded by ``seed`` (the same table, the same
    intervals).

    Examples:
        >>> import numpy as np
        >>> out = aggregate({"flat": np.full((5, 3), 0.5)}, reps=50)
        >>> out["flat"]["iqm"], out["flat"]["low"], out["flat"]["high"]
        (0.5, 0.5, 0.5)
    """
    library, metrics = require_rliable()
    scores = {k: np.asarray(v, dtype=np.float64) for k, v in scores.items()}
    state = np.random.get_state()  # rliable's bootstrap draws from NumPy's global generator
    np.random.seed(seed)
    try:
        func = lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_median(x), metrics.aggregate_mean(x)])  # noqa: E731
        points, intervals = library.get_interval_estimates(scores, func, reps=reps, confidence_interval_size=confidence)
    finally:
        np.random.set_state(state)
    return {k: {"iqm": float(points[k][0]), "median": float(points[k][1]), "mean": float(points[k][2]),
                "low": float(intervals[k][0, 0]), "high": float(intervals[k][1, 0])} for k in scores}


def performance_profiles(scores: Mapping[str, np.ndarray], taus: Sequence[float], *, reps: int = 2000,
                         seed: int = 0) -> tuple[dict, dict]:
    """rliable's score distributions: per core the fraction of runs scoring above each ``tau``, and its intervals."""
    library, _ = require_rliable()
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        return library.create_performance_profile({k: np.asarray(v, dtype=np.float64) for k, v in scores.items()},
                                                  np.asarray(taus, dtype=np.float64), reps=reps)
    finally:
        np.random.set_state(state)


def plot_profiles(scores: Mapping[str, np.ndarray], path: str | os.PathLike, *, reps: int = 2000) -> None:
    """The performance profiles of the cores, with their 95% bands, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taus = np.linspace(-0.25, 1.5, 71)
    profiles, cis = performance_profiles(scores, taus, reps=reps)
    fig, ax = plt.subplots(figsize=(6, 4))
    for core, profile in profiles.items():
        ax.plot(taus, profile, label=core)
        ax.fill_between(taus, cis[core][0], cis[core][1], alpha=0.2)
    ax.set_xlabel("normalised score τ (0: random, 1: the agent fully observed)")
    ax.set_ylabel("fraction of runs with score > τ")
    ax.legend()
    fig.tight_layout()
    fig.savefig(Path(path), dpi=100)
    plt.close(fig)


def plot_task_bars(per_task: Mapping[str, Mapping[str, Sequence[float]]], path: str | os.PathLike) -> None:
    """Per task a group of bars, one per core: the mean normalised score over seeds, the whiskers min and max."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(per_task)
    cores = sorted({c for t in tasks for c in per_task[t]})
    width = 0.8 / max(1, len(cores))
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(tasks)), 4))
    for i, core in enumerate(cores):
        xs, means, lows, highs = [], [], [], []
        for j, task in enumerate(tasks):
            values = np.asarray(per_task[task].get(core, []), dtype=np.float64)
            if values.size:
                xs.append(j + (i - (len(cores) - 1) / 2) * width)
                means.append(values.mean())
                lows.append(values.mean() - values.min())
                highs.append(values.max() - values.mean())
        ax.bar(xs, means, width, yerr=[lows, highs], capsize=2, label=core)
    ax.set_xticks(range(len(tasks)), tasks, rotation=30, ha="right")
    ax.axhline(0, color="k", lw=0.5)
    ax.axhline(1, color="k", lw=0.5, ls=":")
    ax.set_ylabel("normalised score (mean; whiskers: min, max)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(Path(path), dpi=100)
    plt.close(fig)
