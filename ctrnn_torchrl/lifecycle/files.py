"""The files a run reads and writes: loaded without running code, JSON that other tools read, no non-finite weights.

:func:`load_file` reads every ``.pt`` file of the package (policies,
checkpoints, a sweep's records) with ``torch.load(weights_only=True)``: tensors,
containers and plain values, plus the few classes of this package a caller
names (``allow``). A file that needs anything else (a pickle that would import
or call something) is refused in one line naming it, before anything in it
runs. :func:`write_json` writes strict JSON (``null`` for a non-finite number,
never a bare ``NaN``), atomically. :func:`non_finite` names the tensors of a
module or a state that hold a NaN or an infinity.
"""
from __future__ import annotations

import json
import math
import os
import pickle
from pathlib import Path
from typing import Iterable, Mapping

import torch

from .._io import WriteError, write_text_atomically

__all__ = ["UnsafeFile", "WriteError", "finite_json", "load_file", "non_finite", "read_json", "write_json"]


def _tensordict_globals() -> list:
    """What tensordict >= 0.15 allowlists for ``weights_only`` itself (the rebuilding of a pickled TensorDict, which
    imports nothing and runs no code of the file), for the tensordict 0.14 this package also supports."""
    from tensordict import LazyStackedTensorDict, TensorDict, _reductions

    names = ("_make_td", "_rebuild_tensordict_files_consolidated")
    return [TensorDict, LazyStackedTensorDict, *(getattr(_reductions, n) for n in names if hasattr(_reductions, n))]


class UnsafeFile(ValueError):
    """A file whose loading would run code (or need a type this package does not allow): refused, nothing of it run."""


def load_file(path: str | os.PathLike, *, what: str = "file", allow: Iterable[type] = (),
              advice: str = "") -> object:
    """``torch.load(path, weights_only=True)`` with this package's ``allow`` types; one-line errors naming the file.

    Raises:
        UnsafeFile: the file holds something ``weights_only`` refuses (a global
            to import, a callable to run): nothing of it ran.
        ValueError: the file cannot be read at all (missing, truncated, not a torch file).

    Examples:
        >>> import os, tempfile, torch
        >>> path = os.path.join(tempfile.mkdtemp(), "x.pt")
        >>> torch.save({"w": torch.ones(2)}, path)
        >>> load_file(path)["w"]
        tensor([1., 1.])
        >>> class Boom:
        ...     def __reduce__(self):
        ...         return (print, ("this ran",))
        >>> torch.save({"x": Boom()}, path)
        >>> try:
        ...     load_file(path, what="policy file")
        ... except UnsafeFile as err:
        ...     print(str(err).split(": ", 1)[1])
        refused: it holds print, which loading would import and run (only tensors, plain values and this package's own types are loaded)
    """
    path = Path(path)
    tail = f"; {advice}" if advice else ""
    try:
        with torch.serialization.safe_globals([*allow, *_tensordict_globals()]):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - whatever the file holds, the answer is one line
        text = str(err)
        if isinstance(err, pickle.UnpicklingError) and "GLOBAL " in text:  # a global to import: code
            raise UnsafeFile(f"{path}: refused: it holds {_culprit(text)}, which loading would import and run (only "
                             f"tensors, plain values and this package's own types are loaded){tail}") from None
        lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
        detail = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("WeightsUnpickler error")),
                      lines[0] if lines else type(err).__name__)
        raise ValueError(f"{path}: not a readable {what} ({type(err).__name__}: {detail[:160]}){tail}") from None


def _culprit(text: str) -> str:
    """The global ``weights_only`` named in its refusal (``GLOBAL os.system``), else "code"."""
    at = text.find("GLOBAL ")
    if at >= 0 and text[at + 7:].split():
        return text[at + 7:].split()[0].rstrip(".,")
    return "code"


def non_finite(tensors: Mapping[str, torch.Tensor] | torch.nn.Module | Iterable) -> list[str]:
    """The names of the tensors (a module's parameters and buffers, or a mapping) holding a NaN or an infinity.

    Examples:
        >>> non_finite({"w": torch.ones(2), "b": torch.tensor([1.0, float("nan")])})
        ['b']
        >>> non_finite(torch.nn.Linear(2, 1))
        []
    """
    if isinstance(tensors, torch.nn.Module):
        items = list(tensors.named_parameters()) + list(tensors.named_buffers())
    elif isinstance(tensors, Mapping):
        items = list(tensors.items())
    else:
        items = list(tensors)
    return [name for name, t in items
            if isinstance(t, torch.Tensor) and t.is_floating_point() and not bool(torch.isfinite(t).all())]


def finite_json(obj):
    """``obj`` with every non-finite float replaced by ``None`` (strict JSON has no NaN or Infinity).

    Examples:
        >>> finite_json({"a": float("nan"), "b": [1.0, float("inf")], "c": (2, "x")})
        {'a': None, 'b': [1.0, None], 'c': [2, 'x']}
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    return obj


def write_json(path: str | os.PathLike, obj, *, what: str = "file", indent: int = 1) -> None:
    """Writes ``obj`` as strict JSON (:func:`finite_json`: ``null`` for NaN and infinities), atomically.

    Raises :class:`~ctrnn_torchrl._io.WriteError` naming the file if it cannot be written.
    """
    text = json.dumps(finite_json(obj), indent=indent, allow_nan=False)
    write_text_atomically(path, text, what=what)


def read_json(path: str | os.PathLike, *, what: str = "file") -> object:
    """A JSON file, or a one-line ``ValueError`` naming it (missing, unreadable or not JSON)."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        detail = getattr(err, "strerror", None) or str(err).splitlines()[0]
        raise ValueError(f"{path}: not a readable {what} ({type(err).__name__}: {detail[:160]})") from None

