"""Recurrent cores for agents on POMDPs: the CTRNN, TorchRL's GRU and LSTM, built by one call with the same keys.

The PPO and SAC recipes give their actor and critic a core each; this is where
the three kinds are made alike: each reads ``in_key`` (and ``"is_init"``), writes
``out_key`` (the features a head reads) and keeps its state under
``f"{prefix}_state"`` (the LSTM: ``f"{prefix}_h"`` and ``f"{prefix}_c"``), so that a
:class:`~torchrl.envs.TensorDictPrimer` from ``core.make_tensordict_primer()``
carries it in an env.
"""
from __future__ import annotations

import ast
import math
from typing import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.modules import GRUModule, LSTMModule

from .ctrnn import CTRNNModule

__all__ = ["CORES", "CTRNN_DEFAULTS", "KINDS", "SET_HELP", "core_parameters", "init_ctrnn", "make_core", "parse_ctrnn_settings", "tau_spread"]

#: The recurrent kinds :func:`make_core` builds.
CORES = ("ctrnn", "gru", "lstm")
#: All kinds: the recurrent cores and ``"mlp"``, a memoryless layer (the fully observed reference).
KINDS = CORES + ("mlp",)

#: The CTRNN's settings as a memory (``make_core(..., ctrnn=...)`` overrides them): tau in control
#: steps (one value, or one per unit), learnt or not, the gain psi of Eq. 9, and the init gain of
#: :func:`init_ctrnn` (0: the cell's own init), and whether the features are centred
#: (``CTRNNModule(centred=True)``: the activations minus 0.5, zero after a reset).
CTRNN_DEFAULTS = {"tau": 2.0, "learn_tau": False, "psi": 4.0, "init_gain": 4.0, "centred": False}
#: The recipes' ``--set`` help: each of :data:`CTRNN_DEFAULTS` as :func:`parse_ctrnn_settings` reads it.
SET_HELP = "CTRNN settings: tau=5, tau=[...] (one per unit), learn_tau=True, psi=4, init_gain=4, centred=True"


def make_core(
    kind: str,
    input_size: int,
    hidden_size: int,
    *,
    prefix: str,
    in_key="observation",
    out_key=None,
    ctrnn: dict | None = None,
) -> TensorDictModuleBase:
    """One recurrent core of ``hidden_size`` units.

    ``"gru"``: :class:`~torchrl.modules.GRUModule` (``h`` of ``hidden_size``);
    ``"lstm"``: :class:`~torchrl.modules.LSTMModule` (``h`` and ``c``);
    ``"ctrnn"``: :class:`~ctrnn_torchrl.modules.CTRNNModule` with ``hidden_size``
    leaky output units, all fed back through a hidden layer of ``hidden_size``
    sigmoid units and no context units (``CTRNNModule(input_size, H, 0, H,
    feedback=range(H))``), with the settings :data:`CTRNN_DEFAULTS` updated by
    ``ctrnn``; it runs sequences in its fused BPTT (``fused=True``);
    ``"mlp"``: no memory, ``Linear(input_size, H)`` and a ReLU (no state, no primer).

    Args:
        kind: one of :data:`KINDS`.
        input_size: the size of ``in_key``'s last dim.
        hidden_size: recurrent units.

    Keyword Args:
        prefix: names the state keys and, by default, the output ``f"{prefix}_embed"``.
        in_key: the input. Defaults to ``"observation"``.
        out_key: the features written. Defaults to ``f"{prefix}_embed"``.
        ctrnn: CTRNN settings (keys of :data:`CTRNN_DEFAULTS`), for ``kind="ctrnn"`` only.

    Examples:
        >>> core = make_core("ctrnn", 2, 8, prefix="actor")
        >>> core.in_keys, core.out_keys
        (['observation', 'actor_state', 'is_init'], ['actor_embed', ('next', 'actor_state')])
        >>> make_core("lstm", 2, 8, prefix="critic").out_keys
        ['critic_embed', ('next', 'critic_h'), ('next', 'critic_c')]
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}.")
    if ctrnn and kind != "ctrnn":
        raise ValueError(f"ctrnn settings apply to kind='ctrnn' only, got kind={kind!r}.")
    out_key = f"{prefix}_embed" if out_key is None else out_key
    h = hidden_size
    if kind == "mlp":
        return TensorDictModule(torch.nn.Sequential(torch.nn.Linear(input_size, h), torch.nn.ReLU()), [in_key], [out_key])
    if kind == "gru":
        return GRUModule(input_size=input_size, hidden_size=h, in_keys=[in_key, f"{prefix}_state", "is_init"],
                         out_keys=[out_key, ("next", f"{prefix}_state")])
    if kind == "lstm":
        return LSTMModule(input_size=input_size, hidden_size=h, in_keys=[in_key, f"{prefix}_h", f"{prefix}_c", "is_init"],
                          out_keys=[out_key, ("next", f"{prefix}_h"), ("next", f"{prefix}_c")])
    unknown = set(ctrnn or {}) - set(CTRNN_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown CTRNN settings {sorted(unknown)}; known: {', '.join(CTRNN_DEFAULTS)}.")
    c = {**CTRNN_DEFAULTS, **(ctrnn or {})}
    core = CTRNNModule(input_size, h, 0, h, feedback=range(h), tau=c["tau"], learn_tau=c["learn_tau"], psi=c["psi"],
                       in_key=in_key, out_key=out_key, context_key=None, recurrent_state=f"{prefix}_state", fused=True,
                       centred=c["centred"])
    if c["init_gain"] > 0:
        init_ctrnn(core.cell, c["init_gain"])
    return core


def init_ctrnn(cell, gain: float) -> None:
    """Weights ``N(0, gain^2 / fan_in)`` and biases that centre each sigmoid layer at its inputs' midpoint.

    :class:`~ctrnn_torchrl.modules.CTRNNCell`'s own init (uniform, ``1/sqrt(fan_in)``)
    leaves every sigmoid near 0.5, so the features barely move with the input;
    sigmoid's slope is 1/4 at 0, hence a gain of about 4 for unit-slope layers.
    The recurrent inputs and the hidden units sit near 0.5, so the biases
    subtract ``0.5 * W.sum(0)`` to start each pre-activation near 0.
    """
    with torch.no_grad():
        for w in (cell.w_in, cell.w_rec, cell.w_out):
            w.normal_(0.0, gain / math.sqrt(w.shape[0]))
        cell.b_hidden.copy_(-0.5 * cell.w_rec.sum(0))
        cell.b_out.copy_(-0.5 * cell.w_out.sum(0))


def core_parameters(cores: Sequence[torch.nn.Module]) -> int:
    """The parameters of the recurrent cores alone (each core counted once)."""
    seen = {id(p): p for core in cores for p in core.parameters()}
    return sum(p.numel() for p in seen.values())


def tau_spread(hidden: int, low: float, high: float) -> list[float]:
    """One τ per unit, log-evenly from ``low`` to ``high`` control steps (to 3 decimals).

    Example:
        >>> tau_spread(4, 1.5, 12.0)
        [1.5, 3.0, 6.0, 12.0]
    """
    if hidden == 1:
        return [float(low)]
    return [float(f"{low * (high / low) ** (i / (hidden - 1)):.3f}") for i in range(hidden)]


def parse_ctrnn_settings(items: Sequence[str], hidden: int, base: dict | None = None) -> dict:
    """``["tau=5", "learn_tau=True", "tau=[1,2,...]"]`` (a recipe's ``--set``) -> ``CTRNN_DEFAULTS`` changed (ValueError on bad input).

    ``base`` (a task's own settings) changes the defaults before ``items`` do.

    Example:
        >>> parse_ctrnn_settings(["tau=5", "learn_tau=True"], 64) == {**CTRNN_DEFAULTS, "tau": 5.0, "learn_tau": True}
        True
    """
    out = {**CTRNN_DEFAULTS, **(base or {})}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in CTRNN_DEFAULTS:
            raise ValueError(f"expected NAME=VALUE with NAME one of {', '.join(CTRNN_DEFAULTS)}, got {item!r}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise ValueError(f"{name}: not a Python literal: {text!r}") from None
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if name in ("learn_tau", "centred"):
            if not isinstance(value, bool):
                raise ValueError(f"{name}: expected True or False, got {text!r}")
        elif name == "tau":
            values = list(value) if isinstance(value, (list, tuple)) else [value]
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 1
                       for v in values):
                raise ValueError(f"tau: expected numbers >= 1 (control steps), got {text!r}")
            if len(values) not in (1, hidden):
                raise ValueError(f"tau: expected one value or one per unit (--hidden {hidden}), got {len(values)}")
            value = float(values[0]) if len(values) == 1 else [float(v) for v in values]
        elif name == "psi":
            if not number or not value > 0:
                raise ValueError(f"psi: expected a number > 0, got {text!r}")
            value = float(value)
        elif not number or not value >= 0:  # init_gain
            raise ValueError(f"init_gain: expected a number >= 0, got {text!r}")
        else:
            value = float(value)
        out[name] = value
    if out["learn_tau"] and min(out["tau"] if isinstance(out["tau"], list) else [out["tau"]]) <= 1:
        raise ValueError("learn_tau=True needs every starting tau > 1 (the CTRNN's dt)")
    return out
