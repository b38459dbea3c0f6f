"""The memories of the agents, one registry: the CTRNN, TorchRL's GRU and LSTM, a memoryless MLP, and yours.

The PPO and SAC agents give their actor and critic a core each, built by
:func:`make_core` from a name in the registry. Every core reads ``in_key``
(and ``"is_init"``), writes ``out_key`` (the features a head reads) and keeps
its state under ``f"{prefix}_..."`` keys, so that a
:class:`~torchrl.envs.TensorDictPrimer` from ``core.make_tensordict_primer()``
carries it in an env. A new core is one function and one
:func:`register_core` call: the agents build it by its name, read its
settings from ``--set`` (checked against the ones it registers) and never test
a core by name.

Examples:
    >>> sorted(set(core_names()) - {"cfc"})  # and "cfc" where ncps is installed (the extra "suite")
    ['ctrnn', 'gru', 'lstm', 'mlp']
    >>> get_core("gru").recurrent, get_core("mlp").recurrent
    (True, False)
"""
from __future__ import annotations

import dataclasses
import math
from types import MappingProxyType
from typing import Any, Callable, Mapping, Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.modules import GRUModule, LSTMModule

from .ctrnn import CTRNNModule

__all__ = ["CORES", "CTRNN_DEFAULTS", "Core", "KINDS", "SET_HELP", "core_names", "core_parameters", "get_core",
           "init_ctrnn", "make_core", "parse_core_settings", "parse_ctrnn_settings", "register_core", "tau_spread",
           "units_for_budget"]


@dataclasses.dataclass(frozen=True)
class Core:
    """A registered memory: how to build it, its settings with their defaults, how to check them.

    Attributes:
        name: the name agents and ``--core`` know it by.
        build: ``build(input_size, hidden_size, *, prefix, in_key, out_key, **settings)`` -> the module.
        settings: the settings ``build`` takes, with their defaults (``--set NAME=VALUE`` changes them).
        check: ``check(settings, hidden_size)`` -> the settings checked and normalised (``ValueError``
            naming the bad one); default: only the names are checked.
        recurrent: whether it keeps a state (an MLP does not: no primer, no burn-in).
        label: how tables and titles name it (``"CTRNN"``).
        describe: ``describe(module)`` -> what a run's ``metrics.json`` records of a trained core (e.g.
            learnt time constants); default: nothing.
    """

    name: str
    build: Callable[..., TensorDictModuleBase]
    settings: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    check: Callable[[dict, int], dict] | None = None
    recurrent: bool = True
    label: str = ""
    describe: Callable[[TensorDictModuleBase], dict] | None = None


_REGISTRY: dict[str, Core] = {}


def register_core(name: str, build: Callable[..., TensorDictModuleBase], *, settings: Mapping[str, Any] | None = None,
                  check: Callable[[dict, int], dict] | None = None, recurrent: bool = True, label: str | None = None,
                  describe: Callable[[TensorDictModuleBase], dict] | None = None, replace: bool = False) -> Core:
    """Registers a core under ``name`` (see :class:`Core`); ``replace=True`` to register a name again.

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> def relu_layer(input_size, hidden_size, *, prefix, in_key, out_key, slope=0.0):
        ...     layer = torch.nn.Sequential(torch.nn.Linear(input_size, hidden_size), torch.nn.LeakyReLU(slope))
        ...     return TensorDictModule(layer, [in_key], [out_key])
        >>> _ = register_core("leaky", relu_layer, settings={"slope": 0.0}, recurrent=False)
        >>> make_core("leaky", 3, 8, prefix="actor", settings={"slope": 0.1}).out_keys
        ['actor_embed']
        >>> unregister_core("leaky")
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"a core's name is an identifier (it names folders and flags), got {name!r}.")
    if name in _REGISTRY and not replace:
        raise ValueError(f"a core named {name!r} is registered already (replace=True to register it again).")
    core = Core(name, build, MappingProxyType(dict(settings or {})), check, bool(recurrent), label or name.upper(),
                describe)
    _REGISTRY[name] = core
    return core


def unregister_core(name: str) -> None:
    """Removes a core from the registry (a no-op for a name not registered)."""
    _REGISTRY.pop(name, None)


def get_core(name: str) -> Core:
    """The registered core ``name``, or a ``ValueError`` listing the registered ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"no core named {name!r}; registered: {', '.join(core_names())}.") from None


def core_names(*, recurrent: bool | None = None) -> tuple[str, ...]:
    """The registered cores' names (only the recurrent ones, or only the others, if ``recurrent`` is given)."""
    return tuple(n for n, c in _REGISTRY.items() if recurrent is None or c.recurrent == recurrent)


def parse_core_settings(kind: str, items: Sequence[str] | Mapping[str, Any], hidden: int,
                        base: Mapping[str, Any] | None = None) -> dict:
    """The settings of core ``kind``: its defaults, changed by ``base`` (a task's), then by ``items`` (``--set``).

    ``items`` are ``NAME=VALUE`` texts (Python literals) or a mapping. An unknown
    name, or a value the core's ``check`` refuses, is a ``ValueError`` naming it.

    Examples:
        >>> parse_core_settings("ctrnn", ["tau=5", "centred=True"], 64)["tau"]
        5.0
        >>> parse_core_settings("gru", [], 64)
        {}
    """
    from ..lifecycle.cli import parse_assignments

    core = get_core(kind)
    given = dict(items) if isinstance(items, Mapping) else parse_assignments(items)  # values: Python literals
    out = dict(core.settings)
    for source in (dict(base or {}), given):
        unknown = sorted(set(source) - set(core.settings))
        if unknown:
            known = ", ".join(core.settings) or "none"
            raise ValueError(f"the {kind} core has no setting {', '.join(unknown)} (its settings: {known})")
        out.update(source)
    return core.check(out, hidden) if core.check is not None else out


def make_core(
    kind: str,
    input_size: int,
    hidden_size: int,
    *,
    prefix: str,
    in_key="observation",
    out_key=None,
    settings: Mapping[str, Any] | None = None,
    ctrnn: Mapping[str, Any] | None = None,
) -> TensorDictModuleBase:
    """One core of the registry, ``kind``, of ``hidden_size`` units (:func:`register_core`).

    ``"gru"``: :class:`~torchrl.modules.GRUModule` (``h`` of ``hidden_size``);
    ``"lstm"``: :class:`~torchrl.modules.LSTMModule` (``h`` and ``c``);
    ``"ctrnn"``: :class:`~ctrnn_torchrl.modules.CTRNNModule` with ``hidden_size``
    leaky output units, all fed back through a hidden layer of ``hidden_size``
    sigmoid units and no context units (:meth:`CTRNNModule.gru_like
    <ctrnn_torchrl.modules.CTRNNModule.gru_like>`), with the settings :data:`CTRNN_DEFAULTS` updated by
    ``settings``; it runs sequences in its fused BPTT (``fused=True``);
    ``"mlp"``: no memory, ``Linear(input_size, H)`` and a ReLU (no state, no primer).

    Args:
        kind: a registered core's name (:func:`core_names`).
        input_size: the size of ``in_key``'s last dim.
        hidden_size: units.

    Keyword Args:
        prefix: names the state keys and, by default, the output ``f"{prefix}_embed"``.
        in_key: the input. Defaults to ``"observation"``.
        out_key: the features written. Defaults to ``f"{prefix}_embed"``.
        settings: the core's settings (:func:`parse_core_settings` checks them); ``ctrnn`` is the
            earlier name of the CTRNN's.

    Examples:
        >>> core = make_core("ctrnn", 2, 8, prefix="actor")
        >>> core.in_keys, core.out_keys
        (['observation', 'actor_state', 'is_init'], ['actor_embed', ('next', 'actor_state')])
        >>> make_core("lstm", 2, 8, prefix="critic").out_keys
        ['critic_embed', ('next', 'critic_h'), ('next', 'critic_c')]
    """
    core = get_core(kind)
    given = dict(settings if settings is not None else (ctrnn or {}))
    if given and not core.settings:
        raise ValueError(f"the {kind} core takes no settings, got {sorted(given)}.")
    checked = parse_core_settings(kind, given, hidden_size)
    out_key = f"{prefix}_embed" if out_key is None else out_key
    return core.build(input_size, hidden_size, prefix=prefix, in_key=in_key, out_key=out_key, **checked)


def _mlp(input_size: int, hidden_size: int, *, prefix: str, in_key, out_key) -> TensorDictModuleBase:
    return TensorDictModule(torch.nn.Sequential(torch.nn.Linear(input_size, hidden_size), torch.nn.ReLU()),
                            [in_key], [out_key])


def _gru(input_size: int, hidden_size: int, *, prefix: str, in_key, out_key) -> TensorDictModuleBase:
    return GRUModule(input_size=input_size, hidden_size=hidden_size, in_keys=[in_key, f"{prefix}_state", "is_init"],
                     out_keys=[out_key, ("next", f"{prefix}_state")])


def _lstm(input_size: int, hidden_size: int, *, prefix: str, in_key, out_key) -> TensorDictModuleBase:
    return LSTMModule(input_size=input_size, hidden_size=hidden_size,
                      in_keys=[in_key, f"{prefix}_h", f"{prefix}_c", "is_init"],
                      out_keys=[out_key, ("next", f"{prefix}_h"), ("next", f"{prefix}_c")])


def _ctrnn(input_size: int, hidden_size: int, *, prefix: str, in_key, out_key, tau, learn_tau, psi, init_gain,
           centred, tau_spread=None, context=0) -> TensorDictModuleBase:
    if context:  # one time constant for the outputs and the context units alike, or the outputs' then the context's
        tau = tau if not isinstance(tau, list) else tau + [tau[-1]] * context
    return CTRNNModule.gru_like(input_size, hidden_size, tau=tau, learn_tau=learn_tau, psi=psi, init_gain=init_gain,
                                centred=centred, in_key=in_key, out_key=out_key, recurrent_state=f"{prefix}_state",
                                context_size=context)


#: The CTRNN's settings as a memory (``make_core(..., settings=...)`` overrides them): tau in control
#: steps (one value, or one per unit), learnt or not, the gain psi of Eq. 9, and the init gain of
#: :func:`init_ctrnn` (0: the cell's own init), and whether the features are centred
#: (``CTRNNModule(centred=True)``: the activations minus 0.5, zero after a reset); ``tau_spread=[low, high]``
#: puts one tau per unit log-evenly from fast to slow in place of ``tau``; ``context`` adds that many context
#: units to the state (recurrent, not among the features).
CTRNN_DEFAULTS = {"tau": 2.0, "learn_tau": False, "psi": 4.0, "init_gain": 4.0, "centred": False,
                  "tau_spread": None, "context": 0}
#: The agents' ``--set`` help: the registered cores' settings.
SET_HELP = ("the core's settings, e.g. for the CTRNN tau=5, tau=[...] (one per unit), tau_spread=[1.5,10] (one per "
            "unit, fast to slow), learn_tau=True, psi=4, init_gain=4, centred=True, context=3")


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


def units_for_budget(kind: str, input_size: int, budget: int, *, settings: Mapping[str, Any] | None = None,
                     most: int = 1024) -> int:
    """The units at which core ``kind`` (one core, its ``settings``) has the parameters nearest ``budget``.

    For comparing cores at one parameter budget, e.g. a GRU's of 64 units.

    Examples:
        >>> gru = core_parameters([make_core("gru", 2, 64, prefix="a")])
        >>> units_for_budget("gru", 2, gru), units_for_budget("ctrnn", 2, gru)
        (64, 80)
    """
    def size(units: int) -> int:
        return core_parameters([make_core(kind, input_size, units, prefix="budget", settings=settings)])

    lo, hi = 1, most
    while lo < hi:  # the smallest units at or above the budget (parameters grow with the units)
        mid = (lo + hi) // 2
        if size(mid) < budget:
            lo = mid + 1
        else:
            hi = mid
    return min((u for u in (lo - 1, lo) if u >= 1), key=lambda u: abs(size(u) - budget))


def tau_spread(hidden: int, low: float, high: float) -> list[float]:
    """One τ per unit, log-evenly from ``low`` to ``high`` control steps (to 3 decimals).

    Example:
        >>> tau_spread(4, 1.5, 12.0)
        [1.5, 3.0, 6.0, 12.0]
    """
    if hidden == 1:
        return [float(low)]
    return [float(f"{low * (high / low) ** (i / (hidden - 1)):.3f}") for i in range(hidden)]


def _check_ctrnn(settings: dict, hidden: int) -> dict:
    """The CTRNN's settings checked and normalised (floats, one tau or one per unit); ``ValueError`` naming the bad one."""
    out = dict(settings)
    for name in ("learn_tau", "centred"):
        if not isinstance(out[name], bool):
            raise ValueError(f"{name}: expected True or False, got {out[name]!r}")
    spread = out.get("tau_spread")
    if spread is not None:
        if not (isinstance(spread, (list, tuple)) and len(spread) == 2
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in spread)
                and 1 <= spread[0] <= spread[1]):
            raise ValueError(f"tau_spread: expected [low, high] control steps with 1 <= low <= high, got {spread!r}")
        out["tau"], out["tau_spread"] = tau_spread(hidden, float(spread[0]), float(spread[1])), None
    context = out.get("context", 0)
    if not isinstance(context, int) or isinstance(context, bool) or context < 0:
        raise ValueError(f"context: expected an int >= 0 (context units), got {context!r}")
    values = list(out["tau"]) if isinstance(out["tau"], (list, tuple)) else [out["tau"]]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 1 for v in values):
        raise ValueError(f"tau: expected numbers >= 1 (control steps), got {out['tau']!r}")
    if len(values) not in (1, hidden):
        raise ValueError(f"tau: expected one value or one per unit ({hidden} units), got {len(values)}")
    out["tau"] = float(values[0]) if len(values) == 1 else [float(v) for v in values]
    for name, low, strict in (("psi", 0.0, True), ("init_gain", 0.0, False)):
        v = out[name]
        number = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if not number or not (v > low if strict else v >= low) or v > 1e3:
            raise ValueError(f"{name}: expected a finite number {'>' if strict else '>='} {low:g} and <= 1000, got {v!r}")
        out[name] = float(v)
    if out["learn_tau"] and min(values) <= 1:
        raise ValueError("learn_tau=True needs every starting tau > 1 (the CTRNN's dt)")
    return out


def parse_ctrnn_settings(items: Sequence[str], hidden: int, base: dict | None = None) -> dict:
    """``["tau=5", "learn_tau=True"]`` (``--set``) -> ``CTRNN_DEFAULTS`` changed: :func:`parse_core_settings` of ``"ctrnn"``.

    Example:
        >>> parse_ctrnn_settings(["tau=5", "learn_tau=True"], 64) == {**CTRNN_DEFAULTS, "tau": 5.0, "learn_tau": True}
        True
    """
    return parse_core_settings("ctrnn", items, hidden, base)


register_core("ctrnn", _ctrnn, settings=CTRNN_DEFAULTS, check=_check_ctrnn, label="CTRNN",
              describe=lambda core: {"tau": core.cell.tau.detach().tolist()})
register_core("gru", _gru, label="GRU")
register_core("lstm", _lstm, label="LSTM")
register_core("mlp", _mlp, recurrent=False, label="MLP")

from . import cfc as _cfc  # noqa: E402 - "cfc" where the optional ncps is installed

_cfc.register()

#: The recurrent cores registered with the package (:func:`core_names` lists the registry as it is now).
CORES = ("ctrnn", "gru", "lstm")
#: The package's cores: the recurrent ones and ``"mlp"``, a memoryless layer (the fully observed reference).
KINDS = CORES + ("mlp",)
