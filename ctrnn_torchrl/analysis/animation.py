"""Watch a controller: a saved CTRNN policy swinging the pendulum up, as an animated GIF.

:func:`write_swingup_gif` runs the policy once without noise from rest (as the
*balanced* test does, ``docs/readings.md``, "Success") and draws the run: the
pendulum to scale beside the traces of the angle, the torque ``U``, the value
``V`` and the context unit that tracks the hidden speed best, with a cursor
moving along them. ``recipes/play.py`` is its command line;
:class:`~ctrnn_torchrl.learners.SwingUpRun` writes one ``swingup.gif`` per
learner with it.
"""
from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential

from .._constants import CONTROL_PERIOD, TRIAL_STEPS
from .._io import WriteError, cause
from ..envs import make_swingup_env, swingup_env_kwargs
from ..envs.native import policy_rollout
from torchrl.modules.utils import get_primers_from_module
from .metrics import (
    BALANCE_STEPS, BALANCE_TOLERANCE_DEG, ROBUST_LAST, ROBUST_STEPS, is_balanced, pearson, trial_mask,
)

__all__ = ["swingup_rollout", "write_swingup_gif", "gif_bytes", "TRIAL_STEPS", "CONTROL_PERIOD"]


def gif_bytes(seconds: float, fps: float = 10.0, dpi: float = 70.0) -> float:
    """The memory :func:`write_swingup_gif` holds before it writes: one 8 x 3.6 inch palette frame a ``1 / fps`` s."""
    return math.ceil(seconds * fps) * (8 * dpi) * (3.6 * dpi)



def _env_kwargs(policy: TensorDictSequential) -> dict:
    """The env a policy was trained in, as far as its file tells: the observation (which, and its map) and the integrator."""
    config = dict(dict(getattr(policy, "metadata", {}) or {}).get("config") or {})
    module = policy[0]
    config.setdefault("full_observation", getattr(getattr(module, "cell", None), "input_size", 1) == 2)
    config.setdefault("angle_mapping", "linear")
    return swingup_env_kwargs(config)


def swingup_rollout(policy: TensorDictSequential, steps: int, **env_kwargs) -> TensorDictBase:
    """One noise-free run of ``policy`` from rest: ``steps`` control steps (fewer if the pendulum over-rotates).

    The env is :func:`~ctrnn_torchrl.envs.make_swingup_env` with ``max_steps=steps``
    and the policy module's primer; its observation (angle only, or with the
    speed for a ``full_observation`` policy; the angle's map) and integrator
    follow the policy file's ``config`` metadata
    (:func:`~ctrnn_torchrl.envs.swingup_env_kwargs`) unless ``env_kwargs`` say otherwise.

    Args:
        policy: ``TensorDictSequential(CTRNNModule, ActorCriticHead)``, as
            :func:`~ctrnn_torchrl.modules.load_policy` returns.
        steps: control steps (20 per second).

    Returns:
        the rollout ``[T]`` (``T <= steps``) with ``"action"``, ``"state_value"``,
        ``"ctrnn_context"`` and ``("next", "truth", "theta" / "theta_dot")``.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}.")
    env = make_swingup_env(max_steps=steps, **{**_env_kwargs(policy), **env_kwargs})
    primer = get_primers_from_module(policy, warn=False)  # the recurrent state's (none for a memoryless actor)
    if primer is not None:
        env.append_transform(primer)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy_rollout(env, policy, steps)  # env.rollout's trial, in one native call where it can


def _scores(rollout: TensorDictBase, steps: int) -> dict:
    """The run's return and the two balance tests on its prefixes (``None`` where the run is too short)."""
    theta = rollout.get(("next", "truth", "theta")).squeeze(-1).double()
    terminated = rollout.get(("next", "terminated")).squeeze(-1)
    reward = rollout.get(("next", "reward")).squeeze(-1)
    n = theta.shape[-1]
    mask = trial_mask(rollout.get(("next", "done")).squeeze(-1))

    def balanced(length: int, last: int) -> bool | None:
        if steps < length:
            return None
        if n < length:  # over-rotated before the end of the window
            return False
        return bool(is_balanced(theta[:length], mask[:length], terminated[:length], last=last))

    return {
        "return": float(reward.sum()),
        "balanced": balanced(TRIAL_STEPS, BALANCE_STEPS),
        "robust_balanced": balanced(ROBUST_STEPS, ROBUST_LAST),
        "over_rotated": bool(terminated.any()),
    }


def _best_context(rollout: TensorDictBase, key="ctrnn_context") -> tuple[int | None, float | None]:
    """The unit of ``key`` (the context; an agent's memory features) with the largest ``|Pearson r|`` against the true speed, and its r."""
    context = rollout.get(key, None)
    if context is None or context.shape[-1] == 0 or context.shape[0] < 3:
        return None, None
    r = pearson(context.double(), rollout.get(("next", "truth", "theta_dot")).squeeze(-1).double())
    if not bool(torch.isfinite(r).any()):
        return None, None
    k = int(torch.nan_to_num(r.abs(), nan=-1.0).argmax())
    return k, float(r[k])


class _BlitPillowWriter:
    """Frames grabbed from the Agg buffer after a blit, written by matplotlib's ``PillowWriter``.

    ``PillowWriter.grab_frame`` re-renders the whole figure (``savefig``) for
    every frame; here the static figure is drawn once and each frame only
    redraws the moving artists over a copy of it. Every frame is mapped onto
    the first frame's palette (no dithering), which is both fast and free of
    palette flicker.
    """

    def __init__(self, fig, path: Path, fps: float, dpi: float, colors=()) -> None:
        from matplotlib.animation import PillowWriter

        self.writer = PillowWriter(fps=fps)
        self.fig, self.path, self.dpi = fig, path, dpi
        self.colors = [tuple(int(round(255 * c)) for c in rgb) for rgb in colors]
        self.palette = None

    def __enter__(self):
        self.writer.setup(self.fig, str(self.path), dpi=self.dpi)
        return self

    def grab(self, canvas) -> None:
        from PIL import Image

        rgba = np.asarray(canvas.buffer_rgba())
        im = Image.fromarray(rgba[..., :3].copy(), "RGB")
        if self.palette is None:  # the first frame's colours and those of the moving artists
            swatch = np.repeat(np.array(self.colors or [(0, 0, 0)], dtype=np.uint8), 8, axis=0)
            rows = np.broadcast_to(swatch[None], (8, *swatch.shape))
            both = np.zeros((rgba.shape[0] + 8, max(rgba.shape[1], swatch.shape[0]), 3), dtype=np.uint8) + 255
            both[: rgba.shape[0], : rgba.shape[1]] = rgba[..., :3]
            both[rgba.shape[0]:, : swatch.shape[0]] = rows
            self.palette = Image.fromarray(both, "RGB").quantize(
                colors=96, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        self.writer._frames.append(im.quantize(palette=self.palette, dither=Image.Dither.NONE))

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            tmp = self.path.with_name(self.path.name + ".tmp.gif")
            try:
                self.writer.outfile = str(tmp)
                self.writer.finish()
                os.replace(tmp, self.path)
            except Exception as err:  # a folder in the way, a full disk: no .tmp.gif left, one line
                tmp.unlink(missing_ok=True)
                self.writer._frames = []
                raise WriteError(f"{self.path}: cannot write the GIF ({cause(err)})") from err
        self.writer._frames = []
        return False


def write_swingup_gif(
    policy: TensorDictSequential,
    path: str | os.PathLike,
    *,
    seconds: float = 20.0,
    fps: float = 10.0,
    dpi: float = 70.0,
    title: str | None = None,
    **env_kwargs,
) -> dict:
    """Renders a noise-free run of ``policy`` from rest as an animated GIF; returns its scores.

    The run is :func:`swingup_rollout` over ``seconds`` (20 control steps a
    second; it ends early if the pendulum over-rotates). The GIF (matplotlib's
    ``PillowWriter``, plays in real time at ``fps`` frames a second) shows the
    pendulum drawn to scale (the rod of the env's length, 1.4 m, from the pivot;
    ``theta = 0`` hangs down; the rod turns green within 10 degrees of upright,
    the shaded wedge) with a clock and a bar for the torque, and beside it the
    traces of the true angle, the torque ``U``, the value ``V`` and the context
    unit most correlated with the hidden true speed (its number, 1-based, and
    Pearson r in the legend), with a cursor at the current time. Traces are
    plotted at ``t = (k + 1) * 50 ms`` for step ``k``, as the paper's figures
    (``analysis.figures``) plot them.

    Cost: the static figure is drawn once and each frame redraws only the
    moving artists (blitting) into matplotlib's ``PillowWriter``; every frame
    shares one 96-colour palette. A 20 s GIF at the defaults (200 frames of
    560 x 252 px, about 0.27 MB) costs 1.3-1.8 s of CPU time on this
    project's 2-core machine, about 0.5 s of it the 400-step TorchRL
    rollout: its wall time with a core to itself (measured 1.3-1.4 s), and
    1.9-2.2 s with the two cores shared among five busy processes.

    Args:
        policy: ``TensorDictSequential(CTRNNModule, ActorCriticHead)``, as
            :func:`~ctrnn_torchrl.modules.load_policy` returns (any policy
            writing ``"action"``, ``"state_value"`` and ``"ctrnn_context"``).
        path: the GIF file (written atomically).

    Keyword Args:
        seconds: the run's length (default 20 s, 400 control steps).
        fps: frames per second of run time, at most 20 (one frame a control
            step; default 10: every other step).
        dpi: the pixel density of the 8 x 3.6 inch figure (default 70).
        title: the figure's title (default: from the policy file's metadata).
        **env_kwargs: passed to :func:`swingup_rollout`.

    Returns:
        a dict with

        * ``"return"``: the total reward of the whole run;
        * ``"balanced"``: the product's balance test on the run's first 120
          steps (a 6 s trial): the last 40 of them (2 s) all within 10 degrees
          of upright, no over-rotation (``None`` for a run shorter than 6 s);
        * ``"robust_balanced"``: the robust test on the first 400 steps (20 s):
          the last 300 of them (15 s) within 10 degrees, no over-rotation
          (``None`` for a run shorter than 20 s). The run is deterministic and
          starts from rest, so these are ``SwingUpRun``'s balance tests of the
          same network (its native rollout may differ by float rounding);
        * ``"frames"``: frames in the GIF;
        * ``"steps"``, ``"over_rotated"``, ``"context_unit"`` (0-based, or
          ``None`` without context units), ``"context_r"``, ``"render_s"``
          (the wall time of this call).

    Examples:
        >>> import tempfile, os
        >>> from ctrnn_torchrl.learners import BatchedLearners, LearnerConfig
        >>> policy = BatchedLearners([0], LearnerConfig(epochs=1)).policy_of(0)
        >>> path = os.path.join(tempfile.mkdtemp(), "swingup.gif")
        >>> out = write_swingup_gif(policy, path, seconds=1.0)
        >>> out["frames"], out["steps"], out["balanced"]  # 1 s: 10 frames, shorter than a trial
        (10, 20, None)
        >>> open(path, "rb").read(6)
        b'GIF89a'
    """
    t_start = time.perf_counter()
    seconds, fps = float(seconds), float(fps)
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be a finite number > 0, got {seconds}.")
    steps = int(round(seconds / CONTROL_PERIOD))
    if steps < 1 or abs(steps * CONTROL_PERIOD - seconds) > 1e-6:
        raise ValueError(f"seconds must be a positive multiple of the {CONTROL_PERIOD * 1000:.0f} ms control "
                         f"period, got {seconds}.")
    if not (math.isfinite(fps) and 0 < fps <= 1 / CONTROL_PERIOD + 1e-9):
        raise ValueError(f"fps must lie in (0, {1 / CONTROL_PERIOD:.0f}] (one frame a control step at most), "
                         f"got {fps}.")
    if not (math.isfinite(float(dpi)) and dpi > 0):
        raise ValueError(f"dpi must be a finite number > 0, got {dpi}.")
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path}: the folder {path.parent} does not exist.")

    rollout = swingup_rollout(policy, steps, **env_kwargs)
    scores = _scores(rollout, steps)
    memory_key = dict(getattr(policy, "metadata", {}) or {}).get("memory_key", "ctrnn_context")
    unit, r = _best_context(rollout, memory_key)
    length = float(env_kwargs.get("length", 1.4))  # the rod, as SwingUpPendulumEnv has it (Sec. 3: 1.4 m)

    n = rollout.shape[0]
    t = (np.arange(n) + 1) * CONTROL_PERIOD
    theta = rollout.get(("next", "truth", "theta")).squeeze(-1).double().numpy()
    torque = rollout.get("action").squeeze(-1).double().numpy()
    value = rollout.get("state_value", None)  # an agent's actor has no value output
    value = value.squeeze(-1).double().numpy() if value is not None else None
    context = rollout.get(memory_key)[:, unit].double().numpy() if unit is not None else None
    # Frame j shows time j / fps: the state after step round(j / (fps dt)) - 1.
    n_frames = int(math.floor(n * CONTROL_PERIOD * fps + 1e-9))
    frame_steps = [min(n - 1, int(round(j / (fps * CONTROL_PERIOD))) - 1) for j in range(1, n_frames + 1)]
    frame_steps = frame_steps or [n - 1]

    if title is None:
        meta = dict(getattr(policy, "metadata", {}) or {})
        parts = [str(meta["name"])] if meta.get("name") else []
        if meta.get("trials") is not None:
            parts.append(f"after {meta['trials']:,} trials")
        title = f"{meta.get('agent', 'CTRNN')} swing-up, noise-free from rest" + (f" ({', '.join(parts)})" if parts else "")

    fig, artists = _figure(t, theta, torque, value, context, unit, r, length, title, dpi, scores, seconds)
    canvas = fig.canvas
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    rod, tip, bar, clock, cursors = artists
    from matplotlib.colors import to_rgb

    colors = [to_rgb(c) for c in ("tab:blue", "tab:green", "tab:red", "tab:orange", "black")]
    with _BlitPillowWriter(fig, path, fps, dpi, colors) as writer:
        for k in frame_steps:
            th = float(theta[k])
            x, y = length * math.sin(th), -length * math.cos(th)
            up = 180.0 - abs(math.degrees(math.remainder(th, 2 * math.pi))) <= BALANCE_TOLERANCE_DEG
            rod.set_data([0.0, x], [0.0, y])
            rod.set_color("tab:green" if up else "tab:blue")
            tip.set_data([x], [y])
            bar.set_width(float(torque[k]) / 2.0 * 1.2)
            clock.set_text(f"t = {t[k]:4.1f} s")
            for c in cursors:
                c.set_xdata([t[k], t[k]])
            canvas.restore_region(background)
            for a in (rod, tip, bar, clock, *cursors):
                a.axes.draw_artist(a)
            writer.grab(canvas)
    return {**scores, "frames": len(frame_steps), "steps": n, "context_unit": unit, "context_r": r,
            "render_s": time.perf_counter() - t_start}


def _figure(t, theta, torque, value, context, unit, r, length, title, dpi, scores, seconds):
    """The static figure and its moving artists ``(rod, tip, torque bar, clock, cursors)``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Rectangle, Wedge

    fig = Figure(figsize=(8.0, 3.6), dpi=dpi)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(3, 2, width_ratios=[1.0, 1.75], left=0.02, right=0.985, top=0.88, bottom=0.13,
                            wspace=0.12, hspace=0.18)
    small = 7
    fig.suptitle(title, fontsize=8)

    ax = fig.add_subplot(grid[:, 0])
    lim = length * 1.18
    ax.set(xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal", xticks=[], yticks=[])
    for side in ax.spines.values():
        side.set_visible(False)
    tol = BALANCE_TOLERANCE_DEG
    ax.add_patch(Wedge((0, 0), length * 1.1, 90 - tol, 90 + tol, color="tab:green", alpha=0.15, lw=0))
    ax.add_patch(Circle((0, 0), length, fill=False, ls=":", lw=0.6, color="0.6"))
    ax.plot([0], [0], "ko", ms=3)
    ax.text(0.0, -lim * 0.98, "torque U", fontsize=small - 1, ha="center", va="bottom", color="0.3")
    ax.plot([-1.2, 1.2], [-lim * 0.88] * 2, color="0.7", lw=0.6)
    ax.plot([0, 0], [-lim * 0.93, -lim * 0.83], color="0.5", lw=0.6)
    ax.text(-lim * 0.98, lim * 0.98, f"rod {length:g} m", fontsize=small - 1, va="top", color="0.3")
    rod, = ax.plot([0, 0], [0, -length], color="tab:blue", lw=2.5, solid_capstyle="round", animated=True)
    tip, = ax.plot([0], [-length], "o", color="tab:red", ms=5, animated=True)
    bar = Rectangle((0.0, -lim * 0.91), 0.0, lim * 0.06, color="tab:orange", animated=True)
    ax.add_patch(bar)
    clock = ax.text(lim * 0.98, lim * 0.98, "", fontsize=small + 1, ha="right", va="top", family="monospace",
                    animated=True)

    def verdict(name, value):
        return f"{name} {'yes' if value else 'no'}" if value is not None else None

    words = [f"return {scores['return']:.1f} over {seconds:g} s"]
    words += [w for w in (verdict("balanced (6 s)", scores["balanced"]),
                          verdict("robust (20 s)", scores["robust_balanced"])) if w]
    if scores["over_rotated"]:
        words.append("over-rotated")
    ax.text(0.5, 0.005, "; ".join(words), transform=fig.transFigure, fontsize=small - 1, ha="center",
            va="bottom", color="0.25")

    axes = [fig.add_subplot(grid[i, 1]) for i in range(3)]
    a0, a1, a2 = axes
    a0.plot(t, np.degrees(theta), lw=1, color="tab:blue", label="θ")
    for s in (-1, 1):
        a0.axhspan(s * 180 - tol, s * 180 + tol, color="tab:green", alpha=0.15, lw=0)
    a0.set_ylabel("θ (deg)", fontsize=small)
    a0.set_yticks([-360, -180, 0, 180, 360])
    a0.set_ylim(min(-200, np.degrees(theta).min() - 20), max(200, np.degrees(theta).max() + 20))
    a1.step(t, torque, where="pre", lw=1, color="tab:orange")
    a1.set(ylim=(-2.3, 2.3), yticks=[-2, 0, 2])
    a1.set_ylabel("U (N·m)", fontsize=small)
    if value is not None:
        a2.plot(t, value, lw=1, color="tab:purple", label="V")
    if context is not None:
        name = "context unit" if value is not None else "memory unit"
        a2.plot(t, context, lw=1, color="tab:brown", label=f"{name} {unit + 1} (r = {r:+.2f} with true θ̇)")
    if value is not None:  # V and the context units lie in [0, 1]; an agent's memory unit may not
        a2.set(ylim=(-0.05, 1.05), yticks=[0, 0.5, 1])
    if value is not None or context is not None:
        a2.legend(fontsize=small - 1, loc="best", ncol=2, frameon=False, handlelength=1.2)
    a2.set_xlabel("t (s)", fontsize=small)
    cursors = []
    for a in axes:
        a.set_xlim(0, t[-1] if len(t) else 1.0)
        a.tick_params(labelsize=small - 1, length=2, pad=1)
        a.grid(alpha=0.25, lw=0.5)
        cursors.append(a.axvline(t[0], color="k", lw=0.8, animated=True))
    for a in axes[:-1]:
        a.tick_params(labelbottom=False)
    return fig, (rod, tip, bar, clock, cursors)
