"""The report over agent runs on a POMDP (the PPO and SAC recipes, the sb3 peer): a summary table and the learning curves.

Each run is a folder ``OUT/<core>/seed<N>/`` with a ``metrics.json`` that holds
at least ``core``, ``seed``, ``task``, ``hidden``, ``frames``,
``final_eval_return``, ``evals`` (``[{"frames", "return_mean", "return_std"}]``; the recipes also keep each episode's ``"returns"``),
``steps_per_s`` and ``core_parameters`` (swing-up runs: also
``first_balance_trials``, and ``robust_balance`` where the 20 s test ran). :func:`report` reads them all, whichever command
wrote them, and writes ``OUT/summary.md`` and ``OUT/learning_curve.png``.
"""
from __future__ import annotations

import statistics
from pathlib import Path

from .._io import write_text_atomically
from ..lifecycle.files import read_json

__all__ = ["ORDER", "load_runs", "plot_curves", "report", "summary_table"]

#: Row order: the peer first, then the recipe's cores; other names follow alphabetically.
ORDER = ("sb3_lstm", "mlp", "lstm", "gru", "ctrnn")


def load_runs(out: Path) -> dict[str, list[dict]]:
    """``{core: [metrics, ...]}`` from ``out/*/seed*/metrics.json``, cores in :data:`ORDER`, seeds ascending."""
    runs: dict[str, list[dict]] = {}
    for path in sorted(Path(out).glob("*/seed*/metrics.json")):
        m = read_json(path, what="metrics file")
        if not isinstance(m, dict) or "core" not in m or "seed" not in m:
            raise ValueError(f"{path}: not a run's metrics (no core or seed)")
        runs.setdefault(m["core"], []).append(m)
    if not runs:
        raise FileNotFoundError(f"no */seed*/metrics.json under {out}")
    rank = {c: i for i, c in enumerate(ORDER)}
    return {c: sorted(runs[c], key=lambda m: m["seed"]) for c in sorted(runs, key=lambda c: (rank.get(c, len(ORDER)), c))}


def _mean_std(values) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"{statistics.fmean(values):.1f} ± {statistics.pstdev(values):.1f}"


def summary_table(runs: dict[str, list[dict]], *, title: str | None = None) -> str:
    """The markdown summary: per core, the final noise-free return (mean ± std over seeds, and per seed) and the speed."""
    first = next(iter(runs.values()))[0]
    task = "the swing-up from the angle alone" if first["task"] == "swingup" else f"{first['task']}, entries {first['hidden']} hidden"
    swingup = first["task"] == "swingup"
    frames = sorted({m["frames"] for rs in runs.values() for m in rs})
    lines = [f"# {title or 'Agents'} on {task}", "",
             f"{'/'.join(map(str, frames))} frames per run; final eval: {first.get('final_eval_episodes', '?')} "
             "noise-free episodes from the seeded starts; mean ± std (population) over seeds.", ""]
    head = "| core | seeds | final eval return | per seed | steps/s | s per 1k steps | core params |"
    sep = "|---|---|---|---|---|---|---|"
    robust = swingup and any("robust_balance" in m for rs in runs.values() for m in rs)
    if swingup:
        head += " first balance (trials), per seed |"
        sep += "---|"
    if robust:  # the saved policy's 20 s test (SAC's: the kept policy, docs/sac_pomdp.md); - where not run
        head += " robust (20 s), per seed |"
        sep += "---|"
    lines += [head, sep]
    for core, rs in runs.items():
        finals = [m["final_eval_return"] for m in rs]
        per_seed = ", ".join("diverged" if m.get("diverged") else ("-" if v is None else f"{v:.1f}")
                             for m, v in zip(rs, finals))
        row = (f"| {core} | {len(rs)} | {_mean_std(finals)} | {per_seed} | "
               f"{statistics.fmean(m['steps_per_s'] for m in rs):.0f} | "
               f"{statistics.fmean(1000 / m['steps_per_s'] for m in rs):.2f} | {rs[0]['core_parameters']} |")
        if swingup:
            row += " " + ", ".join(str(m.get("first_balance_trials")) for m in rs) + " |"
        if robust:
            marks = {True: "yes", False: "no", None: "-"}
            row += " " + ", ".join(marks[m.get("robust_balance")] for m in rs) + " |"
        lines.append(row)
    return "\n".join(lines) + "\n"


def plot_curves(runs: dict[str, list[dict]], path: Path, *, title: str | None = None) -> None:
    """The evaluation return against frames, one line per core (the mean over seeds; band: ± std)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    first = next(iter(runs.values()))[0]
    fig, ax = plt.subplots(figsize=(6, 4))
    for core, rs in runs.items():
        rs = [m for m in rs if not m.get("diverged") and m["evals"]]
        if not rs:
            continue
        n = min(len(m["evals"]) for m in rs)
        frames = [e["frames"] for e in rs[0]["evals"][:n]]
        values = torch.tensor([[e["return_mean"] for e in m["evals"][:n]] for m in rs], dtype=torch.float64)
        mean, std = values.mean(0), values.std(0, unbiased=False)
        ax.plot(frames, mean, label=f"{core} ({len(rs)})")
        ax.fill_between(frames, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"noise-free return ({first.get('final_eval_episodes', '?')} episodes)")
    hidden = f", hidden {first['hidden']}" if first.get("hidden") else ""
    ax.set_title(f"{title or 'Agents'}, {first['task']}{hidden}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def report(out: Path, *, title: str | None = None) -> str:
    """Writes ``out/summary.md`` and ``out/learning_curve.png`` from the runs under ``out``; returns the summary."""
    out = Path(out)
    runs = load_runs(out)
    text = summary_table(runs, title=title)
    diverged = [f"{c} seed {m['seed']} at {m['diverged'].get('frames')} frames ({m['diverged'].get('cause')})"
                for c, rs in runs.items() for m in rs if m.get("diverged")]
    if diverged:
        text += "\nDiverged (no policy.pt; out of the means): " + "; ".join(diverged) + ".\n"
    write_text_atomically(out / "summary.md", text)
    plot_curves(runs, out / "learning_curve.png", title=title)
    return text
